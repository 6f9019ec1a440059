#!/usr/bin/env bash
# CI's check of the CUDA build on a machine without a GPU: the toolchain of
# scripts/cuda-toolchain.sh (PyPI wheels), `--features nccl` (which includes `cuda`)
# compiled and linked, then the binary run against the driver stub: the CPU path of a
# CUDA build gives a pose, and `--device cuda` fails with a clear "no usable CUDA
# device". Shares target/ with the test build, so only candle, its CUDA kernels
# (≈ 20 min of nvcc on 2 cores, most of it candle's quantized-matmul kernels) and the
# crates above rebuild.
set -euo pipefail
root="$(cd "$(dirname "$0")/.." && pwd)"
cd "$root"
if ! bash scripts/cuda-toolchain.sh true; then
  # no package index reachable: say so loudly rather than fail the whole CI
  echo "cuda-build-check: the CUDA toolchain could not be installed; CUDA BUILD NOT CHECKED" >&2
  exit 0
fi
start=$(date +%s)
export CARGO_TARGET_DIR="${CARGO_TARGET_DIR:-$root/target}"
bash scripts/cuda-toolchain.sh cargo build -p dkspose-app --features nccl
bin="$CARGO_TARGET_DIR/debug/dkspose"
echo "cuda-build-check: --features nccl built in $(( $(date +%s) - start )) s"
# Not linted here: `cargo clippy --features nccl` reruns candle's kernel build (+13 min);
# lint the CUDA-only code locally with
# `bash scripts/cuda-toolchain.sh cargo clippy --release -p fusion-net -p dkspose-app --features nccl --all-targets -- -D warnings`.
shared="${DKSPOSE_SHARED:-$root/../shared}"
frame=(--rgb "$shared/data/ycbv/data/0000/000001-color.png" --depth "$shared/data/ycbv/data/0000/000001-depth.png"
       --camera data/cameras/ycbv-camera1.json)
tmp="$(mktemp -d)"
DKSPOSE_CUDA_STUB=1 bash scripts/cuda-toolchain.sh "$bin" predict --model ycbv-synth --device cpu \
  "${frame[@]}" --out "$tmp/cpu.csv"
[ "$(wc -l <"$tmp/cpu.csv")" -gt 1 ] || { echo "cuda-build-check: no pose from the CPU path" >&2; exit 1; }
if DKSPOSE_CUDA_STUB=1 bash scripts/cuda-toolchain.sh "$bin" device-check --device cuda \
     --parity "$shared/parity" --no-train --out "$tmp/check" 2>"$tmp/err"; then
  echo "cuda-build-check: device-check passed on the driver stub?" >&2; exit 1
fi
grep -q "no usable CUDA device" "$tmp/err" || { cat "$tmp/err" >&2; exit 1; }
rm -rf "$tmp"
# the next cargo test relinks the CPU-only binary (features differ)
echo "cuda-build-check: ok in $(( $(date +%s) - start )) s"
