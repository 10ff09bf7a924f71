#!/usr/bin/env bash
# Rebuilds the shipped tiny model and the README's accuracy tables from scratch on a CPU machine:
# training data (1200 synthetic frames, seeds 1 and 2), the held-out test set (60 frames of instances
# never used in training, seed 100), two trainings run side by side (with memory: the shipped
# models/tiny.pt; without memory: the buffer-length-0 baseline), export and evaluation in frozen and
# updating memory mode. About 65 minutes on 2 cores (each training gets one core).
set -euo pipefail
# Every command takes --overwrite: a rerun replaces this script's own earlier outputs (and only those).
cd "$(dirname "$0")/.."
BIN=.venv/bin
D=out/data
T=out/train
mkdir -p "$D" "$T"
"$BIN/mempose-synth" --out "$D/train_a" --frames 600 --seed 1 --split train --no-progress --overwrite &
"$BIN/mempose-synth" --out "$D/train_b" --frames 600 --seed 2 --split train --no-progress --overwrite &
wait
"$BIN/mempose-synth" --out "$D/heldout" --frames 60 --seed 100 --split test --no-progress --overwrite
COMMON=(--preset tiny --data "$D/train_a" --data "$D/train_b" --iters 700 --batch 12 --seed 0
        --save-every 50 --log-every 10 --threads 1 --overwrite)
OMP_NUM_THREADS=1 "$BIN/mempose-train" "${COMMON[@]}" --out "$T/tiny_mem.pt" --log "$T/tiny_mem.log.jsonl" &
OMP_NUM_THREADS=1 "$BIN/mempose-train" "${COMMON[@]}" --memory-length 0 --out "$T/tiny_nomem.pt" \
    --log "$T/tiny_nomem.log.jsonl" &
wait
for name in tiny_mem tiny_nomem; do
  "$BIN/mempose-export" "$T/$name.pt" -o "$T/${name}_onnx" --overwrite
done
"$BIN/mempose-run" --images "$D/heldout" --model "$T/tiny_mem_onnx" --out "$T/eval_frozen" --overwrite --no-progress
"$BIN/mempose-run" --images "$D/heldout" --model "$T/tiny_mem_onnx" --out "$T/eval_update" --overwrite --no-progress \
    --update-memory
"$BIN/mempose-run" --images "$D/heldout" --model "$T/tiny_nomem_onnx" --out "$T/eval_nomem" --overwrite --no-progress
for run in eval_nomem eval_frozen eval_update; do
  echo "== $run"
  "$BIN/mempose-eval" "$T/$run/results" --json "$T/$run.metrics.json" --overwrite
done
