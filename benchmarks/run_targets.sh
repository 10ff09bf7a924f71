#!/usr/bin/env bash
# Issue 13's measurement in one go, for a quiet host with the CPU the targets are about (AVX512-VNNI /
# AMX, cpu_baseline.md): RUNS (default 5) runs of fps.py on vits14 (random weights, 4 objects, int8
# and OpenVINO), one run on the shipped trained tiny model (the accuracy target names both), then
# targets.py's table for each preset. Every JSON goes into a new folder OUT (default
# out/targets-<date>); an existing OUT is refused, so earlier measurements are never written over.
#
#   benchmarks/run_targets.sh [OUT]
set -euo pipefail
cd "$(dirname "$0")/.."
BIN=.venv/bin
OUT=${1:-out/targets-$(date +%Y%m%d-%H%M%S)}
RUNS=${RUNS:-5}
if [ -e "$OUT" ]; then
  echo "run_targets.sh: $OUT exists; give a new folder (earlier measurements are never replaced)" >&2
  exit 2
fi
mkdir -p "$OUT"
lscpu > "$OUT/lscpu.txt"
for n in $(seq 1 "$RUNS"); do
  "$BIN/python" benchmarks/fps.py --preset vits14 --objects 4 --int8 --openvino --json "$OUT/vits14_run$n.json" \
      > "$OUT/vits14_run$n.txt"
done
"$BIN/python" benchmarks/fps.py --preset tiny --checkpoint models/tiny.pt --objects 4 --int8 --openvino \
    --json "$OUT/tiny_run1.json" > "$OUT/tiny_run1.txt"
"$BIN/python" benchmarks/targets.py "$OUT"/vits14_run*.json | tee "$OUT/targets_vits14.md"
"$BIN/python" benchmarks/targets.py "$OUT/tiny_run1.json" | tee "$OUT/targets_tiny.md"
echo "run_targets.sh: everything is in $OUT (grep -c avx512_vnni/amx_tile $OUT/lscpu.txt says which CPU it was)"
