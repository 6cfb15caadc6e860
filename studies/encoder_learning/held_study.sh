#!/usr/bin/env bash
# docs/results/encoder_learning/held_study/PLAN.md: the study rerun with the held-ĉ default. DALI-S and DALI-S-χ
# (3 seeds) train anew. Dreamer-DR, cRSSM-S and the frozen control, whose training code did not change, come
# from the study of record: their checkpoints are copied, and so are their rows of results.jsonl, runs.json (the
# weights digests that evaluate checks), probes and instrument output. Then the study's command trains,
# evaluates and reports what is missing. Resumable: rerun it. KEPT (the variants copied) and RECORD (the study they
# come from) default to the above; cross_study.sh sets them.
# Usage: [DRY_RUN=1] [KEPT="V ..."] [RECORD=DIR] studies/encoder_learning/held_study.sh [OUT] [RUNS_DIR] [RECORD_RUNS]
set -uo pipefail
cd "$(dirname "$0")/../.."
echo 10 > /proc/self/autogroup 2>/dev/null || true
export OMP_NUM_THREADS=1
out="${1:-docs/results/encoder_learning/held_study}" runs="${2:-/work/runs/held_study}"
record="${RECORD:-docs/results/encoder_learning/final_code}" record_runs="${3:-/work/runs/final_code}"
read -ra kept <<< "${KEPT:-dreamer-dr crssm-s dali-s-frozen}"
mkdir -p "$out/probe" "$out/encoder" "$runs"
if [ ! -e "$out/results.jsonl" ]; then
  for v in "${kept[@]}"; do
    for s in 0 1 2; do
      name=ball_in_cup-catch_${v}_featurized_double_s$s
      [ -d "$runs/$name" ] || cp -r "$record_runs/$name" "$runs/$name"
      cp -r "$record/probe/$name" "$out/probe/"
      [ -d "$record/encoder/$name" ] && cp -r "$record/encoder/$name" "$out/encoder/"
    done
  done
  python studies/encoder_learning/copy_record_rows.py "$record" "$out" "$runs" "${kept[@]}"
fi
date -u
torchrl-dali study --variants dali-s-x dali-s dreamer-dr crssm-s dali-s-frozen \
    --steps 30000 --phases train evaluate report --encoder --cf-variants dali-s dali-s-x \
    --out "$out" --runs-dir "$runs" --jobs 2 ${DRY_RUN:+--dry-run}
echo "study exit $? at $(date -u)"
