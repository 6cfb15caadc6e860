#!/usr/bin/env bash
# Exploratory 30,000-step runs scored by the encoder instrument only (no zero-shot grid): the study's training
# command (cpu preset, ball_in_cup-catch, `double`, one thread) for VARIANT with the extra `train` arguments ARGS,
# two seeds at a time; then `analyse encoder` into OUT/encoder/NAME and the run's record into OUT/runs/NAME.
# Resumable (--auto-resume, its log appended to; a run with its instrument output is skipped).
# Usage: studies/encoder_learning/long_runs.sh OUT RUNS_DIR VARIANT "ARGS" SEED...
set -uo pipefail
cd "$(dirname "$0")/../.."
source studies/encoder_learning/screen_lanes.sh  # (one torch thread, the lower CPU share)
out=$1 runs=$2 variant=$3 args=$4
shift 4
mkdir -p "$runs" "$out/encoder" "$out/runs"
one() {
  local seed=$1 name=ball_in_cup-catch_${variant}_featurized_double_s$1
  [ -f "$out/encoder/$name/encoder.json" ] && return
  # shellcheck disable=SC2086
  torchrl-dali train --variant "$variant" --task ball_in_cup-catch --contexts double --preset cpu --seed "$seed" \
    --set total_steps=30000 $args --run-dir "$runs/$name" --auto-resume >> "$runs/$name.log" 2>&1 \
    || { echo "s$seed failed"; return; }
  # a run stopped by a signal exits 0 at its checkpoint: measure only a finished one (a rerun resumes the other)
  grep -q '"finished": true' "$runs/$name/summary.json" 2>/dev/null || { echo "s$seed stopped before the end"; return; }
  torchrl-dali analyse encoder "$runs/$name" --out "$out/encoder/$name" --threads 1 > "$out/encoder/$name.log" 2>&1
  record_run "$runs/$name" "$runs/$name.log" "$out/runs/$name"
  echo "$(date -u +%H:%M:%S) seed $seed done"
}
date -u
seeds=("$@")
for ((i = 0; i < ${#seeds[@]}; i += 2)); do
  one "${seeds[i]}" & { [ -n "${seeds[i + 1]:-}" ] && one "${seeds[i + 1]}"; } & wait
done
echo "all done $(date -u)"
