#!/usr/bin/env bash
# Checks the build prerequisites. dkspose is pure Rust (no C libraries, no system
# packages): a stable toolchain with rustfmt and clippy is all it needs.
set -euo pipefail
for tool in cargo rustc rustfmt cargo-clippy; do
  if ! command -v "$tool" >/dev/null 2>&1; then
    echo "check-env: '$tool' not found; install a Rust toolchain with rustfmt and clippy (rustup component add rustfmt clippy)" >&2
    exit 1
  fi
done
shared="$(cd "$(dirname "$0")/.." && pwd)/../shared"
if [ ! -d "$shared" ]; then
  echo "check-env: $shared is missing; the tests read the project's shared reference data from ../shared" >&2
  exit 1
fi
echo "check-env: $(cargo --version), $(rustc --version); shared data at $(cd "$shared" && pwd)"
