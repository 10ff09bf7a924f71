#!/usr/bin/env bash
# The main job on the shipped default model (models/tiny.pt): render a small held-out synthetic test
# set (instances never seen in training), export the checkpoint to ONNX (verified against torch), run
# the CPU pipeline on the frames, evaluate with the NOCS protocol and leave visualisations in
# out/demo/run/vis/. Everything it writes goes under out/demo/. A rerun replaces only the tools' own
# earlier outputs there (each command's --overwrite refuses anything it did not write).
set -euo pipefail
cd "$(dirname "$0")"
BIN=.venv/bin
OUT=out/demo
FRAMES=${FRAMES:-24}
mkdir -p "$OUT"
"$BIN/mempose-synth" --out "$OUT/data" --frames "$FRAMES" --seed 100 --split test --overwrite
# --pose-solver umeyama: the shipped model's poses from its keypoint correspondences where they fit
# (docs/shipped_model.md); without it, the paper's regressed pose
"$BIN/mempose-export" models/tiny.pt -o "$OUT/model" --overwrite --pose-solver umeyama
"$BIN/mempose-run" --images "$OUT/data" --model "$OUT/model" --out "$OUT/run" --vis --threads 2 --overwrite
"$BIN/mempose-eval" "$OUT/run/results" --json "$OUT/metrics.json" --overwrite
echo "poses: $OUT/run/poses.jsonl  visualisations: $OUT/run/vis/  metrics: $OUT/metrics.json"
