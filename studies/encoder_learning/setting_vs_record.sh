#!/usr/bin/env bash
# One setting against the study of record (../cross_study/), paired by seed: DALI-S and DALI-S-χ trained with the
# study's command plus ARGS (long_runs.sh: 30,000 env steps, the instrument on each), one lane per variant, seeds in
# order; the record's instrument output of the same seeds copied beside them as <PREFIX>_<run>_s<seed>; then
# decide.py for each variant into OUT/decision.txt. Resumable.
# Usage: studies/encoder_learning/setting_vs_record.sh OUT RUNS_DIR "ARGS" PREFIX SEED...
set -uo pipefail
cd "$(dirname "$0")/../.."
out=$1 runs=$2 args=$3 prefix=$4
shift 4
mkdir -p "$out/encoder"
for variant in dali-s dali-s-x; do
  name=ball_in_cup-catch_${variant}_featurized_double
  for s in "$@"; do
    [ -d "$out/encoder/${prefix}_${name}_s$s" ] \
      || cp -r "docs/results/encoder_learning/cross_study/encoder/${name}_s$s" "$out/encoder/${prefix}_${name}_s$s"
  done
  (for s in "$@"; do studies/encoder_learning/long_runs.sh "$out" "$runs" "$variant" "$args" "$s"; done) &
done
wait
for variant in dali-s dali-s-x; do
  name=ball_in_cup-catch_${variant}_featurized_double
  python studies/encoder_learning/decide.py "$out/encoder" "${prefix}_$name:$name"
done | tee "$out/decision.txt"
