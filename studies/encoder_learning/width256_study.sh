#!/usr/bin/env bash
# docs/results/encoder_learning/width256_study/PLAN.md: the study of record (cross_study) with DALI-S-χ's runs
# replaced by the width-256 runs (width256/: the screen's seed 0, the confirmation's seeds 1 and 2); the other
# variants copied from cross_study (cross_study.sh with RECORD, RECORD_RUNS). Resumable: rerun it.
# Usage: [DRY_RUN=1] studies/encoder_learning/width256_study.sh [OUT] [RUNS_DIR] [WIDE_RUNS]
set -uo pipefail
wide="${3:-/work/runs/width256}"
for s in 0 1 2; do  # an unfinished run would be trained by the study's train phase, at the preset's width 64
  summary="$wide/ball_in_cup-catch_dali-s-x_featurized_double_s$s/summary.json"
  grep -q '"finished": true' "$summary" 2>/dev/null || { echo "not a finished run: $summary" >&2; exit 1; }
done
RECORD=docs/results/encoder_learning/cross_study RECORD_RUNS=/work/runs/cross_study \
  exec "$(dirname "$0")/cross_study.sh" "${1:-docs/results/encoder_learning/width256_study}" \
  "${2:-/work/runs/width256_study}" "$wide"
