# Sourced by train_next_model.sh and the later cycles' scripts (train_third_cycle.sh ...
# train_fifth_cycle.sh): the settings, run names and mempose-train flags their runs share, in one place.
# SEED, MEMORY (0: buffer length 0), THREADS and OUT_DIR come from the environment; RUN_SUFFIX names the
# run (_nomem, _s<seed>) in every stage. LOSS_WEIGHTS ("nocs=6 pose=0.5": mempose-train --loss-weight)
# changes the loss balance of a later cycle only, from its first iteration on; WEIGHTS_SUFFIX names that
# cycle's file (_nocs6_pose0.5). HIDDEN_HANDLE=symmetric (mempose-train --symmetric-hidden-handle: a
# hidden-handle mug labelled yaw-free) likewise, from a later cycle's first iteration on; suffix _hhsym.
# INSTANCE_WEIGHTS ("mug=3": mempose-train --instance-weight, a frame's mug drawn 3 times as often) too;
# suffix _iwmug3. HIDDEN_HANDLE and INSTANCE_WEIGHTS change the fifth cycle only.
BIN=.venv/bin
D=out/data
SEED=${SEED:-0}
MEMORY=${MEMORY:-1}
THREADS=${THREADS:-1}  # 2 when nothing else runs on a 2-core machine; 1 each for two runs side by side
OUT_DIR=${OUT_DIR:-models}
RUN_SUFFIX=
MEMORY_ARGS=()
if [ "$MEMORY" = 0 ]; then RUN_SUFFIX+=_nomem; MEMORY_ARGS=(--memory-length 0); fi
if [ "$SEED" != 0 ]; then RUN_SUFFIX+=_s$SEED; fi
LOSS_WEIGHTS=${LOSS_WEIGHTS:-}
WEIGHTS_SUFFIX=
WEIGHT_ARGS=()
for weight in $LOSS_WEIGHTS; do
  if ! [[ $weight =~ ^[a-z]+=[0-9]+(\.[0-9]+)?$ ]]; then  # before any copy: it names a file
    echo "$(basename "$0"): LOSS_WEIGHTS item '$weight' is not NAME=NUMBER (e.g. nocs=6)" >&2
    exit 2
  fi
  WEIGHTS_SUFFIX+=_${weight/=/}
  WEIGHT_ARGS+=(--loss-weight "$weight")
done
HIDDEN_HANDLE=${HIDDEN_HANDLE:-}
HANDLE_SUFFIX=
HANDLE_ARGS=()
case $HIDDEN_HANDLE in
  "") ;;
  symmetric) HANDLE_SUFFIX=_hhsym; HANDLE_ARGS=(--symmetric-hidden-handle) ;;
  *) echo "$(basename "$0"): HIDDEN_HANDLE is '$HIDDEN_HANDLE'; the only rule is 'symmetric'" >&2; exit 2 ;;
esac
INSTANCE_WEIGHTS=${INSTANCE_WEIGHTS:-}
INSTANCE_SUFFIX=
INSTANCE_ARGS=()
for weight in $INSTANCE_WEIGHTS; do
  if ! [[ $weight =~ ^[a-z_]+=[0-9]+(\.[0-9]+)?$ ]]; then  # before any copy: it names a file
    echo "$(basename "$0"): INSTANCE_WEIGHTS item '$weight' is not CLASS=NUMBER (e.g. mug=3)" >&2
    exit 2
  fi
  INSTANCE_SUFFIX+=_iw${weight/=/}
  INSTANCE_ARGS+=(--instance-weight "$weight")
done
for variable in HIDDEN_HANDLE INSTANCE_WEIGHTS; do  # earlier files have no suffix for them
  if [ -n "${!variable}" ] && [ "$(basename "$0")" != train_fifth_cycle.sh ]; then
    echo "$(basename "$0"): $variable changes the fifth cycle (train_fifth_cycle.sh)" >&2
    exit 2
  fi
done

recipe_train() {  # NAME [mempose-train flags: --data, --iters, ...]: resume (or start) OUT_DIR/NAME.pt
  local name=$1
  shift
  OMP_NUM_THREADS=$THREADS "$BIN/mempose-train" --preset tiny --cycles 2 --batch 12 --seed "$SEED" \
      "${MEMORY_ARGS[@]}" --save-every 50 --log-every 10 --threads "$THREADS" \
      --val-data "$D/heldout" --val-every 200 --out "$OUT_DIR/$name.pt" --log "$OUT_DIR/$name.train.log.jsonl" \
      --no-progress --resume "$@"
}

checkpoint_iterations() {  # PATH: the iteration count a checkpoint holds (0 when there is none yet)
  [ -f "$1" ] || { echo 0; return; }
  "$BIN/python" -c "import sys; from mempose.model.checkpoint import read_checkpoint
print(int(read_checkpoint(sys.argv[1])['train_meta']['iterations']))" "$1"
}

start_cycle() {  # PROG ORDINAL SOURCE START PREVIOUS_STAGE NAME: a later triangular2 cycle's first file
  # OUT_DIR/NAME.pt, copied once from SOURCE at exactly START iterations. Where SOURCE is short of START,
  # PREVIOUS_STAGE (a script, same variables, ITERS=START, LOSS_WEIGHTS=PREVIOUS_LOSS_WEIGHTS, no
  # HIDDEN_HANDLE or INSTANCE_WEIGHTS) finishes it first; a SOURCE elsewhere in the schedule is refused (exit 2). SOURCE
  # itself is never written here.
  local prog=$1 ordinal=$2 source=$3 start=$4 previous=$5 name=$6 held
  [ ! -f "$OUT_DIR/$name.pt" ] || return 0
  if [ "$(checkpoint_iterations "$source")" -lt "$start" ]; then
    ITERS=$start SEED=$SEED MEMORY=$MEMORY THREADS=$THREADS OUT_DIR=$OUT_DIR \
        LOSS_WEIGHTS=${PREVIOUS_LOSS_WEIGHTS:-} HIDDEN_HANDLE= INSTANCE_WEIGHTS= "$previous"
  fi
  held=$(checkpoint_iterations "$source")
  if [ "$held" != "$start" ]; then  # e.g. a source trained past START with ITERS: another schedule position
    echo "$prog: $source holds $held iterations; the $ordinal cycle starts from $start" >&2
    exit 2
  fi
  cp "$source" "$OUT_DIR/$name.pt.partial"  # a copy cut short never passes for the start of the cycle
  mv "$OUT_DIR/$name.pt.partial" "$OUT_DIR/$name.pt"
}

train_cycle() {  # NAME END TITLE: --resume OUT_DIR/NAME.pt to END on the wide data (no --schedule-iters:
  # the saved scheduler goes on into its next cycle), with LOSS_WEIGHTS, HIDDEN_HANDLE and INSTANCE_WEIGHTS, then draw its
  # learning curve
  local name=$1 end=$2 title=$3
  scripts/next_model_data.sh train heldout wide
  recipe_train "$name" --data "$D/train_a" --data "$D/train_b" --data "$D/train_c" --iters "$end" \
      "${WEIGHT_ARGS[@]}" "${HANDLE_ARGS[@]}" "${INSTANCE_ARGS[@]}"
  "$BIN/python" scripts/plot_learning_curve.py "$OUT_DIR/$name.train.log.jsonl" models/tiny_700.train.log.jsonl \
      -o "$OUT_DIR/$name.curve.png" --overwrite --title "$title"
}
