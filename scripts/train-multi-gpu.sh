#!/usr/bin/env bash
# Data-parallel FFB6D training: one `dkspose train-ffb6d` process per GPU, gradients
# averaged by NCCL every step (a build with `--features nccl`, see
# scripts/cuda-toolchain.sh). Every flag after the GPU count goes to each process; the
# batch is per GPU, so the effective batch is GPUs × --batch.
#
#   bash scripts/train-multi-gpu.sh 4 --dataset DATA --objects OBJ --preset paper \
#       --batch 6 --steps 200000 --out runs/ycbv-paper
#
# Several machines: run it on each with NNODES (machines), NODE_RANK (0..NNODES-1) and
# DIST_INIT, a fresh path on a file system all of them see (rank 0 writes NCCL's id
# there); the ranks are NODE_RANK·GPUs + local GPU, and NCCL finds the network itself
# (NCCL_SOCKET_IFNAME and friends tune it). Rank 0 prints progress and writes the run;
# the other ranks log to dkspose-rank<R>.log in the current directory. If any rank
# fails, the others on this machine are stopped (a rank left alone would wait forever).
set -euo pipefail
root="$(cd "$(dirname "$0")/.." && pwd)"
[ $# -ge 1 ] && [[ "$1" =~ ^[1-9][0-9]*$ ]] || { echo "usage: scripts/train-multi-gpu.sh GPUS train-ffb6d-flags..." >&2; exit 2; }
gpus="$1"; shift
bin="${DKSPOSE_BIN:-$root/target/cuda/release/dkspose}"
[ -x "$bin" ] || { echo "train-multi-gpu: $bin not built (bash scripts/cuda-toolchain.sh cargo build --release -p dkspose-app --features nccl)" >&2; exit 1; }
nodes="${NNODES:-1}"
node="${NODE_RANK:-0}"
if [ "$nodes" -gt 1 ] && [ -z "${DIST_INIT:-}" ]; then
  echo "train-multi-gpu: NNODES=$nodes needs DIST_INIT, a path every machine sees" >&2; exit 2
fi
init="${DIST_INIT:-$(mktemp -u "${TMPDIR:-/tmp}/dkspose-nccl-XXXXXX")}"
rm -f "$init"
world=$((gpus * nodes))
pids=()
for ((l = 0; l < gpus; l++)); do
  rank=$((node * gpus + l))
  args=(train-ffb6d "$@" --device "cuda:$l" --world-size "$world" --rank "$rank" --dist-init "$init")
  if [ "$rank" -eq 0 ]; then
    "$bin" "${args[@]}" &
  else
    "$bin" "${args[@]}" --quiet >"dkspose-rank$rank.log" 2>&1 &
  fi
  pids+=($!)
done
status=0
for _ in "${pids[@]}"; do
  if ! wait -n; then
    status=1
    echo "train-multi-gpu: a rank failed; stopping the others" >&2
    kill "${pids[@]}" 2>/dev/null || true
    break
  fi
done
wait || true
[ "$node" -ne 0 ] || rm -f "$init"
exit "$status"
