#!/usr/bin/env bash
# What each randomisation of the ycbv-synth recipe buys, at a reduced budget: one
# training per variant with one thing switched off (or, for depth-only, colour input;
# for the last three rows, one thing added: mixed table patterns, `--augment wide`,
# both), all with the same seed and the same
# number of steps, each evaluated (with --icp) on the recipe's held-out renders and on
# the real YCB-Video frames of ../shared (test only: nothing is chosen on them).
#
#   bash scripts/sim-to-real-ablation.sh [STEPS] [OUT]     # default 1500 runs/ablate-s2r
#
# Resumable: finished variants (a .done marker) are skipped, interrupted trainings
# resume from their last checkpoint. Results: OUT/<variant>/eval-{held,real}/eval.json.
set -euo pipefail
cd "$(dirname "$0")/.."
steps=${1:-1500}
out=${2:-runs/ablate-s2r}
ycb=../shared/data/ycbv
[ -d "$ycb/models" ] || { echo "sim-to-real-ablation: $ycb/models is missing" >&2; exit 1; }
cargo build --release -q -p dkspose-app --bin dkspose
bin=target/release/dkspose
models=$ycb/models
classes=$ycb/image_sets/classes.txt
mkdir -p "$out"
objects=$out/objects
[ -f "$objects/objects.json" ] || $bin objects --obj-models "$models" --classes "$classes" \
    --symmetric 061_foam_brick --out "$objects"
synth() { # name split scenes views seed extra...
    local ds=$out/ds-$1 split=$2 scenes=$3 views=$4 seed=$5
    shift 5
    [ -f "$ds/$split/.done" ] && return
    $bin synth --obj-models "$models" --classes "$classes" --width 320 --height 240 \
        --min-objects 3 --max-objects 7 --scenes "$scenes" --views "$views" --seed "$seed" \
        --split "$split" --out "$ds" "$@"
    touch "$ds/$split/.done"
}
# The first rows were rendered before the mixed table patterns existed: checkers.
synth ycbv train 600 5 1 --preset ycbv --table-patterns checker
synth ycbv test 40 2 999 --preset ycbv --table-patterns checker
synth nosensor train 600 5 1 --preset ycbv --table-patterns checker --sensor off
synth plainscene train 600 5 1 --preset plain --sensor structured-light
synth nodistract train 600 5 1 --preset ycbv --table-patterns checker --distractors 0
synth noroll train 600 5 1 --preset ycbv --table-patterns checker --cam-roll 0
synth mixed train 600 5 1 --preset ycbv --table-patterns mixed
printf '0000/000001\n0000/000002\n' > "$out/real-list.txt"
# variant  dataset  augmentation  [extra train flag]
variants="full:ycbv:strong no-sensor-model:nosensor:strong basic-augment:ycbv:basic plain-scenes:plainscene:strong depth-only:ycbv:strong:--depth-only no-distractors:nodistract:strong no-camera-roll:noroll:strong mixed-tables-wide:mixed:wide wide-augment:ycbv:wide mixed-tables:mixed:strong"
for v in $variants; do
    IFS=: read -r name data aug extra <<< "$v"
    run=$out/$name
    [ -f "$run/.done" ] && continue
    # shellcheck disable=SC2086 # $extra is one optional flag
    $bin train --dataset "$out/ds-$data" --objects "$objects" --out "$run/run" --steps "$steps" \
        --batch 4 --augment "$aug" --net base --ckpt-every 250 --seed 1 --resume --quiet $extra
    ck=$run/run/model.safetensors
    $bin eval --dataset "$out/ds-ycbv" --objects "$objects" --checkpoint "$ck" --icp \
        --out "$run/eval-held" --quiet
    $bin eval --dataset "$ycb" --ycb-keypoints "$ycb/keypoints" --split data \
        --list "$PWD/$out/real-list.txt" --checkpoint "$ck" --icp --meshes "$models" \
        --out "$run/eval-real" --quiet
    touch "$run/.done"
done
echo "sim-to-real-ablation: done ($out)"
