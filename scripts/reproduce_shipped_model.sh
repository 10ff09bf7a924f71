#!/usr/bin/env bash
# Rebuilds the shipped tiny model and the README's accuracy table from scratch on a CPU machine, under
# out/ (models/ is not touched): the training data (1200 synthetic frames, seeds 1 and 2) and the
# held-out test set (60 frames of instances never used in training, seed 100), the recipe of
# LOSS_WEIGHTS="nocs=6" scripts/train_fifth_cycle.sh (train_next_model.sh to 4000, the third cycle to
# 6000 on the added 1200 frames of 256 instances per class, the fourth cycle to 8000 with the NOCS
# loss weight 6, then the fifth, half as high, to 10000; each script finishes the one before) run
# twice side by side (with memory: models/tiny.pt; without memory: the buffer-length-0 baseline), then
# export and evaluation (frozen and updating memory, and none; each with the paper's regressed pose and
# with the shipped umeyama pose solver). About 10000 x 1.5-4 s = 4-11 hours on 2 cores (each training
# gets one).
# Interrupted, run it again: the trainings continue from their last save (every 50 iterations) and
# the rest is redone.
# Bit-identical weights need the same CPU and thread count; models/tiny.pt itself was trained across
# several sessions on two machines, with 2 threads for iterations 0-150 and 2600-2800 (models/README.md).
set -euo pipefail
cd "$(dirname "$0")/.."
BIN=.venv/bin
T=out/train
mkdir -p "$T"
scripts/next_model_data.sh train heldout wide  # before the trainings, so that they do not both write it
OUT_DIR=$T LOSS_WEIGHTS="nocs=6" scripts/train_fifth_cycle.sh > "$T/tiny_c5_nocs6.out" 2>&1 &
a=$!
OUT_DIR=$T MEMORY=0 LOSS_WEIGHTS="nocs=6" scripts/train_fifth_cycle.sh > "$T/tiny_c5_nomem_nocs6.out" 2>&1 &
b=$!
for pid in "$a" "$b"; do
  wait "$pid" || { echo "a training failed: see $T/tiny_c*.out" >&2; exit 1; }
done
for name in tiny_c5_nocs6 tiny_c5_nomem_nocs6; do
  EVAL_DIR=$T/eval scripts/evaluate_next_model.sh "$T/$name.pt"
done
E=$T/eval
for solver in "" _umeyama; do  # the paper's regressed pose, then the shipped pose solver
  echo "pose solver: ${solver:-_regression}" | tr -d _
  "$BIN/python" scripts/ablation_table.py "none=$E/tiny_c5_nomem_nocs6/none$solver.metrics.json" \
      "frozen=$E/tiny_c5_nocs6/frozen$solver.metrics.json" "updating=$E/tiny_c5_nocs6/update$solver.metrics.json"
done
