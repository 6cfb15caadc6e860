#!/usr/bin/env bash
# docs/results/encoder_learning/window64/PLAN.md: DALI-S and DALI-S-χ with the paper's K = 64 (`--set window=64`),
# seeds 0-2, against the K = 32 study of record (setting_vs_record.sh). Resumable.
# Usage: studies/encoder_learning/window64.sh [RUNS_DIR]   (default /work/runs/window64)
exec "$(dirname "$0")/setting_vs_record.sh" docs/results/encoder_learning/window64 "${1:-/work/runs/window64}" \
  "--set window=64" k32 0 1 2
