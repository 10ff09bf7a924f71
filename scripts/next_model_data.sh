#!/usr/bin/env bash
# The data of the shipped model's recipe, written where missing (mempose-synth is deterministic for a
# seed, so a rewrite is byte for byte the same): 1200 training frames (out/data/train_a, train_b:
# seeds 1 and 2, the same 32 instances per class) and the 60 held-out frames of unseen instances
# (out/data/heldout, seed 100). Used by train_next_model.sh, evaluate_next_model.sh and
# reproduce_shipped_model.sh. "wide" is the third cycle's extra data (train_third_cycle.sh): 1200
# frames (out/data/train_c, seed 3) drawn from 256 training instances per class instead of 32 (the
# first 32 are train_a's and train_b's; training instances never overlap the held-out ones). "val" is
# what the umeyama pose solver's residual limit was chosen on (scripts/choose_pose_solver.py), so that
# the held-out set is only scored: 60 frames of held-out instances from another scene seed
# (out/data/val200, seed 200) and the first 60 frames of train_a again (out/data/train_a60).
# A folder counts as written when its dataset.json exists (mempose-synth writes it last). A folder
# without one is an interrupted mempose-synth, which refuses to write there (remove the folder, then
# run again) rather than leave part of the frames to train or evaluate on.
#
#   scripts/next_model_data.sh [train] [heldout] [wide] [val]    (train and heldout when none is named)
set -euo pipefail
cd "$(dirname "$0")/.."
BIN=.venv/bin
D=out/data
WANT=("$@")
[ ${#WANT[@]} -gt 0 ] || WANT=(train heldout)
for part in "${WANT[@]}"; do  # every name is checked before anything is written
  case $part in
    train | heldout | wide | val) ;;
    *) echo "next_model_data.sh: unknown part '$part' (train, heldout, wide or val)" >&2; exit 2 ;;
  esac
done
synth() {  # DIR FRAMES SEED SPLIT [mempose-synth flags]
  [ -f "$D/$1/dataset.json" ] || "$BIN/mempose-synth" --out "$D/$1" --frames "$2" --seed "$3" --split "$4" \
      --no-progress -q "${@:5}"
}
for part in "${WANT[@]}"; do
  case $part in
    train)  # the two halves on the two cores, each waited for by its pid (a plain `wait` hides a failure)
      synth train_a 600 1 train & a=$!
      synth train_b 600 2 train & b=$!
      wait "$a"; wait "$b" ;;
    heldout) synth heldout 60 100 test ;;
    wide) synth train_c 1200 3 train --instances-per-category 256 ;;
    val) synth val200 60 200 test; synth train_a60 60 1 train ;;
  esac
done
