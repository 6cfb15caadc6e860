#!/usr/bin/env bash
# docs/results/encoder_learning/cross_study/PLAN.md: the study with the held-ĉ L_cross default. DALI-S-χ's runs are
# held_cross_30k's seeds 0-2 (the study's command with the settings that became the default); the other variants,
# whose training does not read L_cross, come from the held-ĉ study. held_study.sh copies those and runs the study's
# command, which evaluates, probes and reports what is missing. Resumable: rerun it.
# Usage: [DRY_RUN=1] studies/encoder_learning/cross_study.sh [OUT] [RUNS_DIR] [CHI_RUNS]
set -uo pipefail
cd "$(dirname "$0")"
runs="${2:-/work/runs/cross_study}" chi="${3:-/work/runs/held_cross_30k}"
mkdir -p "$runs"
for s in 0 1 2; do
  name=ball_in_cup-catch_dali-s-x_featurized_double_s$s
  [ -d "$runs/$name" ] || cp -r "$chi/$name" "$runs/$name"
done
KEPT="dreamer-dr crssm-s dali-s-frozen dali-s" RECORD=docs/results/encoder_learning/held_study \
  exec ./held_study.sh "${1:-docs/results/encoder_learning/cross_study}" "$runs" /work/runs/held_study
