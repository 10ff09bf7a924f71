#!/usr/bin/env bash
# Issue 14's next lever, measured on the shipped recipe's own runs: a third triangular2 cycle
# (iterations 4000-6000, a quarter of the first cycle's amplitude: peak 1.4e-4 at 5000) on the
# recipe's 1200 frames plus 1200 frames from 256 training instances per class instead of 32
# (out/data/train_c, the "wide" part of next_model_data.sh). Why: at 4000 the camera and the laptop
# underfit their own training frames, and the mug underfits and generalises badly from 32 instances
# (docs/shipped_model.md). models/tiny.pt is a byte copy of models/tiny_c3.pt at 6000 (2026-12-23).
#
#   scripts/train_third_cycle.sh                    models/tiny_c3.pt          from models/tiny_next.pt
#   MEMORY=0 scripts/train_third_cycle.sh           models/tiny_c3_nomem.pt    from models/tiny_next_nomem.pt
#   SEED=1 ... / MEMORY=0 SEED=1 ...                as train_next_model.sh
#
# The 4000-iteration run is finished first where it is not (train_next_model.sh, same variables), then
# copied once to the third cycle's file, which --resume continues from there with its optimizer,
# scheduler and RNG state (no --schedule-iters: the saved scheduler goes on into its third cycle). The
# source checkpoint is never written by this script. Like train_next_model.sh, run it again after an
# interruption: it goes on from the last save (every 50 iterations).
set -euo pipefail
cd "$(dirname "$0")/.."
source scripts/next_model_run.sh
SOURCE=$OUT_DIR/tiny_next$RUN_SUFFIX.pt
NAME=tiny_c3$RUN_SUFFIX
iterations() {  # the iteration count a checkpoint holds (0 when there is none yet)
  [ -f "$1" ] || { echo 0; return; }
  "$BIN/python" -c "import sys; from mempose.model.checkpoint import read_checkpoint
print(int(read_checkpoint(sys.argv[1])['train_meta']['iterations']))" "$1"
}
if [ ! -f "$OUT_DIR/$NAME.pt" ]; then
  if [ "$(iterations "$SOURCE")" -lt 4000 ]; then  # (at 4000 it would only redraw the source's curve)
    # ITERS here is the third cycle's end, not the source's
    ITERS=4000 SEED=$SEED MEMORY=$MEMORY THREADS=$THREADS OUT_DIR=$OUT_DIR scripts/train_next_model.sh
  fi
  held=$(iterations "$SOURCE")
  if [ "$held" != 4000 ]; then  # e.g. a source trained past 4000 with ITERS: another schedule position
    echo "train_third_cycle.sh: $SOURCE holds $held iterations; the third cycle starts from 4000" >&2
    exit 2
  fi
  cp "$SOURCE" "$OUT_DIR/$NAME.pt.partial"  # a copy cut short never passes for the start of the cycle
  mv "$OUT_DIR/$NAME.pt.partial" "$OUT_DIR/$NAME.pt"
fi
scripts/next_model_data.sh train heldout wide
# no --schedule-iters: the saved scheduler goes on into its third cycle
recipe_train "$NAME" --data "$D/train_a" --data "$D/train_b" --data "$D/train_c" --iters "${ITERS:-6000}"
"$BIN/python" scripts/plot_learning_curve.py "$OUT_DIR/$NAME.train.log.jsonl" models/tiny_700.train.log.jsonl \
    -o "$OUT_DIR/$NAME.curve.png" --overwrite --title "tiny: $NAME (third cycle on 256 instances per class)"
