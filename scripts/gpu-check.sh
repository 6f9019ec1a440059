#!/usr/bin/env bash
# The GPU check of the CUDA build (≤ 10 minutes on one H100/H200), for a machine that
# has an NVIDIA driver and the CUDA 13 libraries (cuBLAS, cuRAND, NVRTC, NCCL: a CUDA
# toolkit, or PyTorch's cu13 wheels) but need not have Rust:
#
#   here:  bash scripts/cuda-toolchain.sh cargo build --release -p dkspose-app --features nccl
#          bash scripts/gpu-check.sh --prepare        # binary (stripped, xz) and inputs
#                                                     # into .gpucheck/ (≈ 35 MB)
#   there: bash scripts/gpu-check.sh [OUT_DIR]        # with .gpucheck/ carried along
#
# It runs, writing everything under OUT_DIR (default $OUT, else gpu-check-out):
# 1. `dkspose device-check --device cuda`: f32 and f64 parity of the CUDA forward,
#    train-mode outputs, loss and gradients with PyTorch FFB6D's references (the
#    parity fixture; tolerances of its README), and forward / training-step times at
#    the fixture's size and at the paper's (480×640, 12,800 points; FBP on and off).
# 2. A 200-step `train-ffb6d --device cuda` on a fresh `dkspose synth` dataset, as a
#    data-parallel run of world size 1 through NCCL.
# 3. `dkspose predict --device cuda` with that checkpoint on a real YCB-Video frame.
#
# For a dry run of the script itself on a CPU build: GPU_CHECK_DEVICE=cpu (no NCCL),
# GPU_CHECK_STEPS, GPU_CHECK_TIME ("B,H,W,N;…"), GPU_CHECK_NO_TRAIN=1 (eval parity only)
# and DKSPOSE_BIN=target/release/dkspose.
set -euo pipefail
root="$(cd "$(dirname "$0")/.." && pwd)"
stage="$root/.gpucheck"

if [ "${1:-}" = "--prepare" ]; then
  shared="${DKSPOSE_SHARED:-$root/../shared}"
  [ -d "$shared/parity" ] || { echo "gpu-check: $shared/parity missing" >&2; exit 1; }
  rm -rf "$stage"
  mkdir -p "$stage/frame"
  cp "$shared/parity/ffb6d_small.safetensors" "$shared/parity/ffb6d_small.json" "$stage/"
  cp "$shared/data/ycbv/data/0000/000001-color.png" "$shared/data/ycbv/data/0000/000001-depth.png" "$stage/frame/"
  cp "$root/data/cameras/ycbv-camera1.json" "$stage/frame/camera.json"
  built="$root/target/cuda/release/dkspose"
  [ -x "$built" ] || { echo "gpu-check: build $built first (see above)" >&2; exit 1; }
  # the release binary is ≈ 180 MB with line tables, ≈ 63 MB stripped, ≈ 1/4 of that in xz
  strip -o "$stage/dkspose" "$built"
  xz -T0 -6 -f "$stage/dkspose"
  # .gpucheck/ is ignored by git; it travels with the device call's `carry`
  du -sh "$stage"/* "$stage"
  exit 0
fi

out="${1:-${OUT:-gpu-check-out}}"
mkdir -p "$out"
[ -f "$stage/ffb6d_small.safetensors" ] || { echo "gpu-check: run --prepare first (no $stage)" >&2; exit 1; }
bin="${DKSPOSE_BIN:-$root/target/cuda/release/dkspose}"
if [ ! -x "$bin" ] && [ -f "$stage/dkspose.xz" ]; then
  bin="${TMPDIR:-/tmp}/dkspose-gpu-check"
  xz -dc "$stage/dkspose.xz" >"$bin"
  chmod +x "$bin"
fi
[ -x "$bin" ] || { echo "gpu-check: no CUDA build at $bin" >&2; exit 1; }
log="$out/gpu-check.log"
exec > >(tee "$log") 2>&1
t_all=$(date +%s)
nvidia-smi --query-gpu=name,driver_version,memory.total --format=csv,noheader || true

# The CUDA 13 libraries: the toolkit's, else those of an installed PyTorch's wheels.
libdirs=()
for d in /usr/local/cuda/lib64 /usr/local/cuda/targets/x86_64-linux/lib; do [ -d "$d" ] && libdirs+=("$d"); done
for py in python3 python; do
  if command -v "$py" >/dev/null; then
    while IFS= read -r d; do libdirs+=("$d"); done < <("$py" - <<'PY' 2>/dev/null || true
import glob, os, site
roots = site.getsitepackages() + [site.getusersitepackages()]
seen = set()
for r in roots:
    for so in glob.glob(os.path.join(r, "nvidia", "**", "lib*.so*"), recursive=True):
        d = os.path.dirname(so)
        if d not in seen:
            seen.add(d)
            print(d)
PY
)
    break
  fi
done
export LD_LIBRARY_PATH="$(IFS=:; echo "${libdirs[*]}")${LD_LIBRARY_PATH:+:$LD_LIBRARY_PATH}"
if ldd "$bin" | grep -q "not found"; then
  echo "gpu-check: libraries not found:"; ldd "$bin" | grep "not found"; exit 1
fi
ldd "$bin" | grep -E "cuda|cublas|curand|nvrtc|nccl" || true

step() { echo; echo "== $1 ($(( $(date +%s) - t_all )) s)"; }
dev="${GPU_CHECK_DEVICE:-cuda}"
steps="${GPU_CHECK_STEPS:-200}"
sizes="${GPU_CHECK_TIME:-2,120,160,1536;1,480,640,12800}"
parity_flags=()
[ "${GPU_CHECK_NO_TRAIN:-0}" = 1 ] && parity_flags=(--no-train)

step "1. parity and timing"
"$bin" device-check --device "$dev" --parity "$stage" --time "$sizes" --reps 10 \
  ${parity_flags[@]+"${parity_flags[@]}"} --out "$out/check"

work="$(mktemp -d)"
dist=()
[ "$dev" = cpu ] || dist=(--world-size 1 --rank 0 --dist-init "$work/nccl-id")
step "2. $steps training steps${dist[0]+ (data-parallel, world size 1, NCCL)}"
"$bin" objects --out "$work/objects"
"$bin" synth --objects "$work/objects" --out "$work/ds" --split train --scenes 30 --views 4 --seed 1
t0=$(date +%s)
"$bin" train-ffb6d --dataset "$work/ds" --objects "$work/objects" --preset ffb6d-tiny \
  --steps "$steps" --batch 4 --val-every 100 --device "$dev" ${dist[@]+"${dist[@]}"} \
  --quiet --out "$work/run"
echo "train-ffb6d: $(( $(date +%s) - t0 )) s for $steps steps"
cp "$work/run/log.jsonl" "$work/run/loss.png" "$work/run/summary.json" "$out/" 2>/dev/null || true

step "3. predict on a real YCB-Video frame"
ck="$(ls "$work"/run/checkpoints/ckpt-*.safetensors | sort | tail -1)"
for d in $(printf '%s\n' "$dev" cpu | sort -u); do
  t0=$(date +%s%N)
  "$bin" predict --checkpoint "$ck" --objects "$work/objects" --device "$d" \
    --rgb "$stage/frame/000001-color.png" --depth "$stage/frame/000001-depth.png" \
    --camera "$stage/frame/camera.json" --out "$out/predict-$d.csv"
  echo "predict --device $d: $(( ($(date +%s%N) - t0) / 1000000 )) ms (whole process, model load included)"
done
rm -rf "$work"
echo; echo "gpu-check: done in $(( $(date +%s) - t_all )) s; report in $out/check/report.md"
