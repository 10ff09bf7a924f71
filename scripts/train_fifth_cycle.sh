#!/usr/bin/env bash
# Issue 14, after the shipped fourth cycle: a fifth triangular2 cycle (iterations 8000-10000, half the
# fourth's amplitude: peak 5e-5 at 9000) on the same data, to test the hidden-handle label rule against
# more of the same training. Why: on its own training frames (out/data/train_a60) the shipped model's
# visible-handle mugs are as far off as held-out ones (median 39.4 deg, 19 % within 10 deg of yaw): the
# mug underfits. A mug whose handle is hidden is scored as y-symmetric, but AG-Pose's labels keep its
# yaw, which nothing in the input shows: the network is asked for a yaw and for NOCS it cannot see.
#
#   LOSS_WEIGHTS="nocs=6" scripts/train_fifth_cycle.sh                         models/tiny_c5_nocs6.pt        (the control)
#   LOSS_WEIGHTS="nocs=6" HIDDEN_HANDLE=symmetric scripts/train_fifth_cycle.sh  models/tiny_c5_nocs6_hhsym.pt  (the rule)
#   LOSS_WEIGHTS="nocs=6" INSTANCE_WEIGHTS="mug=3" scripts/train_fifth_cycle.sh  models/tiny_c5_nocs6_iwmug3.pt  (a frame's mug drawn 3x as often)
#   MEMORY=0 / SEED=1 ...                                                      as train_next_model.sh
#
# Each starts from the fourth cycle's file with the same LOSS_WEIGHTS (models/tiny_c4_nocs6.pt, shipped
# as models/tiny.pt on the morning of 2026-12-24; the control's 10000 is models/tiny.pt since), finished first where it is not (train_fourth_cycle.sh), copied once
# at 8000 and continued by --resume with its optimizer, scheduler and RNG state; the weights are those
# the checkpoint carries. HIDDEN_HANDLE applies from 8000 on (mempose-train --symmetric-hidden-handle,
# recorded in the history). Run it again after an interruption: it goes on from the last save.
set -euo pipefail
cd "$(dirname "$0")/.."
source scripts/next_model_run.sh
NAME=tiny_c5$RUN_SUFFIX$WEIGHTS_SUFFIX$HANDLE_SUFFIX$INSTANCE_SUFFIX
PREVIOUS_LOSS_WEIGHTS=$LOSS_WEIGHTS
start_cycle train_fifth_cycle.sh fifth "$OUT_DIR/tiny_c4$RUN_SUFFIX$WEIGHTS_SUFFIX.pt" 8000 scripts/train_fourth_cycle.sh "$NAME"
train_cycle "$NAME" "${ITERS:-10000}" \
  "tiny: $NAME (fifth cycle${HIDDEN_HANDLE:+, hidden handle $HIDDEN_HANDLE}${INSTANCE_WEIGHTS:+, instance weights $INSTANCE_WEIGHTS})"
