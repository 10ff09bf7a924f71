#!/usr/bin/env bash
# Issue 14, after the third cycle: a fourth triangular2 cycle (iterations 6000-8000, an eighth of the
# first cycle's amplitude: peak 8e-5 at 7000) on the third cycle's data. Why: at 6000 the model still
# underfits its own training frames (docs/shipped_model.md: the camera and the laptop are bound by their
# tilt, the visible-handle mug's median error fell 26.5 -> 16.7 deg in the third cycle and is still
# falling), so the lever left is fitting, at a lower learning rate.
#
#   scripts/train_fourth_cycle.sh                   models/tiny_c4.pt          from models/tiny_c3.pt
#   MEMORY=0 scripts/train_fourth_cycle.sh          models/tiny_c4_nomem.pt    from models/tiny_c3_nomem.pt
#   SEED=1 ... / MEMORY=0 SEED=1 ...                as train_next_model.sh
#
# The third cycle is finished first where it is not (train_third_cycle.sh, same variables), then copied
# once to the fourth cycle's file, which --resume continues with its optimizer, scheduler and RNG state
# (the saved scheduler goes on into its fourth cycle). The source checkpoint is never written by this
# script. Run it again after an interruption: it goes on from the last save (every 50 iterations).
set -euo pipefail
cd "$(dirname "$0")/.."
source scripts/next_model_run.sh
SOURCE=$OUT_DIR/tiny_c3$RUN_SUFFIX.pt
NAME=tiny_c4$RUN_SUFFIX
iterations() {  # the iteration count a checkpoint holds (0 when there is none yet)
  [ -f "$1" ] || { echo 0; return; }
  "$BIN/python" -c "import sys; from mempose.model.checkpoint import read_checkpoint
print(int(read_checkpoint(sys.argv[1])['train_meta']['iterations']))" "$1"
}
if [ ! -f "$OUT_DIR/$NAME.pt" ]; then
  if [ "$(iterations "$SOURCE")" -lt 6000 ]; then
    # ITERS here is the fourth cycle's end, not the source's
    ITERS=6000 SEED=$SEED MEMORY=$MEMORY THREADS=$THREADS OUT_DIR=$OUT_DIR scripts/train_third_cycle.sh
  fi
  held=$(iterations "$SOURCE")
  if [ "$held" != 6000 ]; then  # e.g. a source trained past 6000 with ITERS: another schedule position
    echo "train_fourth_cycle.sh: $SOURCE holds $held iterations; the fourth cycle starts from 6000" >&2
    exit 2
  fi
  cp "$SOURCE" "$OUT_DIR/$NAME.pt.partial"  # a copy cut short never passes for the start of the cycle
  mv "$OUT_DIR/$NAME.pt.partial" "$OUT_DIR/$NAME.pt"
fi
scripts/next_model_data.sh train heldout wide
# no --schedule-iters: the saved scheduler goes on into its fourth cycle
recipe_train "$NAME" --data "$D/train_a" --data "$D/train_b" --data "$D/train_c" --iters "${ITERS:-8000}"
"$BIN/python" scripts/plot_learning_curve.py "$OUT_DIR/$NAME.train.log.jsonl" models/tiny_700.train.log.jsonl \
    -o "$OUT_DIR/$NAME.curve.png" --overwrite --title "tiny: $NAME (fourth cycle on 256 instances per class)"
