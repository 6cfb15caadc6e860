#!/usr/bin/env bash
# docs/results/encoder_learning/width256_study/PLAN.md: the study of record (cross_study) with DALI-S-χ's runs
# replaced by the three width-256 runs (width256/: the screen's seed 0, the confirmation's seeds 1 and 2).
#   1. A width-256 run that is not finished (its checkpoint lost) is trained again by the screen's command
#      (long_runs.sh), its instrument output in OUT/wide/ to compare with width256/encoder/.
#   2. The other variants' evaluation is the record's: its rows and run identities (copy_record_rows.py), so
#      their checkpoints are not needed.
#   3. The study's command evaluates the width-256 runs, `evaluate --report-only` reports all five variants, and
#      the study's report phase probes and instruments the width-256 runs and runs the counterfactual on the best
#      of them.
# Resumable: rerun it. DRY_RUN=1 trains nothing and prints the study's plan.
# Usage: [DRY_RUN=1] studies/encoder_learning/width256_study.sh [OUT] [WIDE_RUNS]
set -uo pipefail
cd "$(dirname "$0")/../.."
echo 10 > /proc/self/autogroup 2>/dev/null || true
export OMP_NUM_THREADS=1
out="${1:-docs/results/encoder_learning/width256_study}" wide="${2:-/work/runs/width256}"
record=docs/results/encoder_learning/cross_study name=ball_in_cup-catch_dali-s-x_featurized_double
kept=(dali-s dreamer-dr crssm-s dali-s-frozen)
todo=()
for s in 0 1 2; do
  grep -q '"finished": true' "$wide/${name}_s$s/summary.json" 2>/dev/null || todo+=("$s")
done
if [ ${#todo[@]} -gt 0 ]; then
  echo "width-256 runs to train: seeds ${todo[*]}"
  [ -n "${DRY_RUN:-}" ] || studies/encoder_learning/long_runs.sh "$out/wide" "$wide" dali-s-x \
    "--set agent.encoder_hidden=256" "${todo[@]}"
fi
for s in 0 1 2; do  # a run of another width (a wrong WIDE_RUNS) would pass for one of these
  config="$wide/${name}_s$s/config.json"
  [ -n "${DRY_RUN:-}" ] && [ ! -f "$config" ] && continue
  python -c "import json, sys; sys.exit(json.load(open('$config'))['agent']['encoder_hidden'] != 256)" ||
    { echo "not a width-256 run: $config" >&2; exit 1; }
done
[ -e "$out/results.jsonl" ] || [ -n "${DRY_RUN:-}" ] ||
  python studies/encoder_learning/copy_record_rows.py "$record" "$out" /work/runs/cross_study "${kept[@]}" || exit 1
study=(torchrl-dali study --variants dali-s-x --steps 30000 --set agent.encoder_hidden=256 --out "$out"
  --runs-dir "$wide" --jobs 2 ${DRY_RUN:+--dry-run})
date -u
"${study[@]}" --phases train evaluate || exit 1
[ -n "${DRY_RUN:-}" ] || torchrl-dali evaluate --report-only --out "$out" --variants dali-s-x "${kept[@]}" \
  --poi-variant dali-s-x || exit 1
"${study[@]}" --phases report --encoder --cf-variants dali-s-x
echo "study exit $? at $(date -u)"
