#!/usr/bin/env bash
# How much of a held-out number is the point sampling: reruns one model that
# scripts/evaluate_next_model.sh has exported (out/eval/<name>/model) on the same held-out frames with
# other sampling seeds (mempose-run --seed), frozen memory (or none) and the umeyama solver, as shipped.
# With 41 cameras one object is 2.4 points of a class's recall, and two samplings of the same model
# differ by several objects; compare models on the mean over seeds (scripts/ablation_table.py).
#
#   scripts/sampling_spread.sh out/eval/tiny_c4            -> out/eval/tiny_c4/sampling/s{1..4}.metrics.json
#   SEEDS="1 2" scripts/sampling_spread.sh out/eval/tiny_c4
#
# Seed 0 is the evaluate_next_model.sh run itself (run_frozen_umeyama or run_none_umeyama). Writes only
# under <eval dir>/sampling/; a rerun replaces only its own outputs (--overwrite refuses the rest).
set -euo pipefail
cd "$(dirname "$0")/.."
if [ $# -ne 1 ] || [ ! -f "$1/model/manifest.json" ]; then
  echo "usage: scripts/sampling_spread.sh EVAL_DIR (one with model/manifest.json: run evaluate_next_model.sh first)" >&2
  exit 2
fi
BIN=.venv/bin
E=$1
D=${HELDOUT:-out/data/heldout}
SEEDS=${SEEDS:-1 2 3 4}
for seed in $SEEDS; do
  if ! [[ $seed =~ ^[0-9]+$ ]]; then echo "sampling_spread.sh: seed '$seed' is not a non-negative integer" >&2; exit 2; fi
done
mkdir -p "$E/sampling"
for seed in $SEEDS; do
  "$BIN/mempose-run" --images "$D" --model "$E/model" --out "$E/sampling/run_s$seed" --threads "${THREADS:-1}" \
      --overwrite --no-progress -q --seed "$seed" --pose-solver umeyama
  "$BIN/mempose-eval" "$E/sampling/run_s$seed/results" --json "$E/sampling/s$seed.metrics.json" --overwrite -q
done
