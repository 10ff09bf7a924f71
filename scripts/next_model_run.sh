# Sourced by train_next_model.sh, train_third_cycle.sh and train_fourth_cycle.sh: the settings, run
# names and mempose-train flags their runs share, in one place. SEED, MEMORY (0: buffer length 0),
# THREADS and OUT_DIR come from the environment; RUN_SUFFIX names the run (_nomem, _s<seed>) in every
# stage.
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

recipe_train() {  # NAME [mempose-train flags: --data, --iters, ...]: resume (or start) OUT_DIR/NAME.pt
  local name=$1
  shift
  OMP_NUM_THREADS=$THREADS "$BIN/mempose-train" --preset tiny --cycles 2 --batch 12 --seed "$SEED" \
      "${MEMORY_ARGS[@]}" --save-every 50 --log-every 10 --threads "$THREADS" \
      --val-data "$D/heldout" --val-every 200 --out "$OUT_DIR/$name.pt" --log "$OUT_DIR/$name.train.log.jsonl" \
      --no-progress --resume "$@"
}
