#!/usr/bin/env bash
# Evaluates one checkpoint of scripts/train_next_model.sh the way the README's tables are made:
# export (verified against torch), mempose-run on the 60 held-out frames, mempose-eval (original NOCS
# IoU, AP in %). A memory model gives two ablation rows (frozen, and --update-memory); a buffer-length-0
# model gives the "none" row. Each row is run with both pose solvers (mempose.geometry.pose_solver): the
# paper's regression (MODE.metrics.json) and umeyama, which the shipped model is exported with
# (MODE_umeyama.metrics.json; the export records umeyama, the regression runs override it).
#
#   scripts/evaluate_next_model.sh models/tiny_next.pt          -> out/eval/tiny_next/{frozen,update}{,_umeyama}.metrics.json
#   scripts/evaluate_next_model.sh models/tiny_next_nomem.pt    -> out/eval/tiny_next_nomem/none{,_umeyama}.metrics.json
#   INT8=1 scripts/evaluate_next_model.sh models/tiny_next.pt   also exports and checks the int8 graphs
#
# Everything it writes is under out/eval/<checkpoint name>/ (EVAL_DIR=... for another root); a rerun
# replaces only its own outputs (every command's --overwrite refuses what it did not write).
# HELDOUT=DIR evaluates on another frame folder instead of the 60 held-out frames.
set -euo pipefail
cd "$(dirname "$0")/.."
if [ $# -ne 1 ] || [ ! -f "$1" ]; then
  echo "usage: scripts/evaluate_next_model.sh CHECKPOINT.pt (an existing file)" >&2
  exit 2
fi
BIN=.venv/bin
D=${HELDOUT:-out/data/heldout}
if [ -z "${HELDOUT:-}" ]; then scripts/next_model_data.sh heldout; fi
NAME=$(basename "$1" .pt)
E=${EVAL_DIR:-out/eval}/$NAME
mkdir -p "$E"
EXPORT_ARGS=()
if [ "${INT8:-0}" = 1 ]; then EXPORT_ARGS=(--int8); fi
"$BIN/mempose-export" "$1" -o "$E/model" --overwrite -q --pose-solver umeyama "${EXPORT_ARGS[@]}"
THREADS=${THREADS:-1}
# The memory length is in the manifest: 0 means the model has no memory (the ablation's "none" row).
LENGTH=$("$BIN/python" -c "import json,sys; print(json.load(open(sys.argv[1]))['config']['memory_length'])" \
         "$E/model/manifest.json")
if [ "$LENGTH" = 0 ]; then MODES=(none); else MODES=(frozen update); fi
for mode in "${MODES[@]}"; do
  for solver in regression umeyama; do
    RUN_ARGS=(--pose-solver "$solver")
    if [ "$mode" = update ]; then RUN_ARGS+=(--update-memory); fi
    run=$mode
    if [ "$solver" = umeyama ]; then run=${mode}_umeyama; fi
    "$BIN/mempose-run" --images "$D" --model "$E/model" --out "$E/run_$run" --threads "$THREADS" \
        --overwrite --no-progress "${RUN_ARGS[@]}"
    echo "== $NAME $mode, pose solver $solver"
    "$BIN/mempose-eval" "$E/run_$run/results" --json "$E/$run.metrics.json" --overwrite
  done
done
