#!/usr/bin/env bash
# Issue 14's next lever, measured on the shipped recipe's own runs: a third triangular2 cycle
# (iterations 4000-6000, a quarter of the first cycle's amplitude: peak 1.4e-4 at 5000) on the
# recipe's 1200 frames plus 1200 frames from 256 training instances per class instead of 32
# (out/data/train_c, the "wide" part of next_model_data.sh). Why: at 4000 the camera and the laptop
# underfit their own training frames, and the mug underfits and generalises badly from 32 instances
# (docs/shipped_model.md). models/tiny.pt was a byte copy of models/tiny_c3.pt at 6000 on 2026-12-23.
#
#   scripts/train_third_cycle.sh                    models/tiny_c3.pt          from models/tiny_next.pt
#   MEMORY=0 scripts/train_third_cycle.sh           models/tiny_c3_nomem.pt    from models/tiny_next_nomem.pt
#   SEED=1 ... / MEMORY=0 SEED=1 ...                as train_next_model.sh
#   LOSS_WEIGHTS="nocs=6" scripts/train_third_cycle.sh   models/tiny_c3_nocs6.pt    from models/tiny_next.pt, nocs weight 6 from 4000 on
#
# The 4000-iteration run is finished first where it is not (train_next_model.sh, same variables), then
# copied once to the third cycle's file, which --resume continues from there with its optimizer,
# scheduler and RNG state (no --schedule-iters: the saved scheduler goes on into its third cycle). The
# source checkpoint is never written by this script. Like train_next_model.sh, run it again after an
# interruption: it goes on from the last save (every 50 iterations).
set -euo pipefail
cd "$(dirname "$0")/.."
source scripts/next_model_run.sh
NAME=tiny_c3$RUN_SUFFIX$WEIGHTS_SUFFIX
start_cycle train_third_cycle.sh third "$OUT_DIR/tiny_next$RUN_SUFFIX.pt" 4000 scripts/train_next_model.sh "$NAME"
train_cycle "$NAME" "${ITERS:-6000}" "tiny: $NAME (third cycle on 256 instances per class)"
