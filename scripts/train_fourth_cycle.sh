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
#   LOSS_WEIGHTS="nocs=6" scripts/train_fourth_cycle.sh   models/tiny_c4_nocs6.pt    from models/tiny_c3.pt, nocs weight 6 from 6000 on
#
# The third cycle is finished first where it is not (train_third_cycle.sh, same variables), then copied
# once to the fourth cycle's file, which --resume continues with its optimizer, scheduler and RNG state
# (the saved scheduler goes on into its fourth cycle). The source checkpoint is never written by this
# script. Run it again after an interruption: it goes on from the last save (every 50 iterations).
set -euo pipefail
cd "$(dirname "$0")/.."
source scripts/next_model_run.sh
NAME=tiny_c4$RUN_SUFFIX$WEIGHTS_SUFFIX
start_cycle train_fourth_cycle.sh fourth "$OUT_DIR/tiny_c3$RUN_SUFFIX.pt" 6000 scripts/train_third_cycle.sh "$NAME"
train_cycle "$NAME" "${ITERS:-8000}" "tiny: $NAME (fourth cycle on 256 instances per class)"
