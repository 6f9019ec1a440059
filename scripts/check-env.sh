#!/usr/bin/env bash
# Checks the build prerequisites: a stable Rust toolchain with rustfmt and clippy, a C
# compiler (mimalloc and criterion's alloca compile C sources) and the shared reference
# data (../shared beside the workspace, or $DKSPOSE_SHARED).
set -euo pipefail
for tool in cargo rustc rustfmt cargo-clippy; do
  if ! command -v "$tool" >/dev/null 2>&1; then
    echo "check-env: '$tool' not found; install a Rust toolchain with rustfmt and clippy (rustup component add rustfmt clippy)" >&2
    exit 1
  fi
done
cc="${CC:-cc}"
if ! command -v "$cc" >/dev/null 2>&1; then
  echo "check-env: no C compiler ('$cc' not found; set CC or install gcc/clang): mimalloc and criterion's alloca compile C" >&2
  exit 1
fi
shared="${DKSPOSE_SHARED:-$(cd "$(dirname "$0")/.." && pwd)/../shared}"
if [ ! -d "$shared" ]; then
  echo "check-env: $shared is missing; the tests read the project's shared reference data from ../shared (or \$DKSPOSE_SHARED)" >&2
  exit 1
fi
echo "check-env: $(cargo --version), $(rustc --version), $("$cc" --version | head -1); shared data at $(cd "$shared" && pwd)"
