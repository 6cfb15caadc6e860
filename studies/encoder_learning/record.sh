#!/usr/bin/env bash
# Copies a finished screen run's record (config, scalar logs, the end of its training log) into
# docs/results/encoder_learning/runs/NAME and runs the encoder instrument on it into .../screen/NAME.
# Usage: studies/encoder_learning/record.sh NAME_sSEED [...]   (checkpoints stay under runs/, not committed)
set -euo pipefail
cd "$(dirname "$0")/../.."
for name in "$@"; do
  run="runs/encoder_screen/$name" record="docs/results/encoder_learning/runs/$name"
  grep -q "^done in" "$run.log" || { echo "error: $run has not finished" >&2; exit 1; }
  mkdir -p "$record" docs/results/encoder_learning/screen
  cp "$run/config.json" "$run/config_history.jsonl" "$record/"
  rm -rf "$record/scalars" && cp -r "$run/logs/scalars" "$record/"
  tr -d '\000' < "$run.log" | tr '\r' '\n' | grep -v "step/s" > "$record/train.log"
  OMP_NUM_THREADS=1 torchrl-dali analyse encoder "$run" --out "docs/results/encoder_learning/screen/$name" \
    > "docs/results/encoder_learning/screen/$name.log" 2>&1
done
