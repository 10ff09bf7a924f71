#!/usr/bin/env bash
# The first stage (0-4000) of the shipped models/tiny.pt (issue 14: leave the mean-yaw plateau; the
# later stages are scripts/train_{third,fourth,fifth}_cycle.sh) and of its memory ablation: the tiny preset on the
# 1200 synthetic frames of the 700-iteration model
# shipped before, laid over 4000 iterations with two triangular2 learning-rate cycles (peaks at 1000 and
# 3000), batch 12, one CPU thread (THREADS=2 when nothing else runs), held-out metrics every 200 iterations.
#
#   scripts/train_next_model.sh                    models/tiny_next.pt          (memory, seed 0)
#   MEMORY=0 scripts/train_next_model.sh           models/tiny_next_nomem.pt    (buffer length 0, seed 0)
#   SEED=1 scripts/train_next_model.sh             models/tiny_next_s1.pt       (memory, seed 1)
#   MEMORY=0 SEED=1 scripts/train_next_model.sh    models/tiny_next_nomem_s1.pt
#
# OUT_DIR=DIR writes the run's checkpoint, log and curve there instead of models/ (what
# scripts/reproduce_shipped_model.sh does). models/tiny_next.pt at 4000 was the shipped model of
# 2026-12-22; models/tiny.pt is now models/tiny_c5_nocs6.pt (its fifth cycle) at 10000.
# Each run continues its checkpoint when it exists (--resume) and appends to its log; the checkpoint
# file is overwritten at every save (one file per run, not one per milestone). The frozen and updating
# rows of the ablation are two inference modes of the same memory model (mempose-run with and
# without --update-memory); the "none" row is the MEMORY=0 model.
# tiny_next.pt used --threads 2 for iterations 0-150 and 2600-2800, 1 thread otherwise; --resume is
# bit-exact for the same code, CPU and thread count (the point-branch rewrite after iteration 2000
# computes the same function to float rounding, and a different CPU rounds differently, so a
# continuation is not bit-identical to what the old code or machine would have done).
# Ctrl-C or a kill loses at most the 50 iterations since the last save; run the script again to go on.
set -euo pipefail
cd "$(dirname "$0")/.."
source scripts/next_model_run.sh
if [ -n "$LOSS_WEIGHTS" ]; then
  echo "train_next_model.sh: LOSS_WEIGHTS changes a later cycle (train_third_cycle.sh, train_fourth_cycle.sh)" >&2
  exit 2
fi
NAME=tiny_next$RUN_SUFFIX
mkdir -p "$OUT_DIR"
scripts/next_model_data.sh
recipe_train "$NAME" --data "$D/train_a" --data "$D/train_b" --iters "${ITERS:-4000}" --schedule-iters 4000
"$BIN/python" scripts/plot_learning_curve.py "$OUT_DIR/$NAME.train.log.jsonl" models/tiny_700.train.log.jsonl \
    -o "$OUT_DIR/$NAME.curve.png" --overwrite --title "tiny: $NAME (4000-iteration recipe) vs the 700-iteration model shipped before"
