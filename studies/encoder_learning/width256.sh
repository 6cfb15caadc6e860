#!/usr/bin/env bash
# docs/results/encoder_learning/width256/PLAN.md: a one-seed screen of DALI-S and DALI-S-χ with the paper's context
# encoder width, 256 (`--set agent.encoder_hidden=256`; the cpu preset: 64), against the study of record's seed 0
# (setting_vs_record.sh). Resumable.
# Usage: studies/encoder_learning/width256.sh [RUNS_DIR]   (default /work/runs/width256)
exec "$(dirname "$0")/setting_vs_record.sh" docs/results/encoder_learning/width256 "${1:-/work/runs/width256}" \
  "--set agent.encoder_hidden=256" w64 0
