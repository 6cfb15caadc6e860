#!/usr/bin/env bash
# docs/results/encoder_learning/contexts_per_run/PLAN.md: DALI-S and DALI-S-χ with 100-step training episodes
# (60 contexts in 6,000 env steps; 10 prefill episodes keep the 1,000 prefill steps and 1,250 updates), seeds
# 0-2, two lanes, then the instrument on the plan's 500-step random-action episodes; compared with the held-ĉ
# screen's window runs. Waits for held_context.sh; run it with PYTHONPATH=/work/wt-held (the screen's code,
# 5819906). Resumable: rerun it (a run with its instrument output is skipped). The first pass lacked
# --episode-steps 500, so the instrument read the runs' own 100-step episodes (kept in encoder_100step/); the
# 500-step scores come from this script's instrument line as it now reads (the option is newer than 5819906:
# from the main checkout), run by hand on each finished run.
# Usage: studies/encoder_learning/contexts_per_run.sh [RUNS_DIR]   (default /work/runs/contexts_per_run)
set -uo pipefail
cd "$(dirname "$0")/../.."
echo 10 > /proc/self/autogroup 2>/dev/null || true
while pgrep -f "held_context.sh" > /dev/null; do sleep 20; done
export OMP_NUM_THREADS=1
runs="${1:-/work/runs/contexts_per_run}" out=docs/results/encoder_learning/contexts_per_run
declare -A ARGS=([s-ep100]="--variant dali-s" [x-ep100]="--variant dali-s-x")
jobs=()
for seed in 0 1 2; do jobs+=("x-ep100_s$seed" "s-ep100_s$seed"); done
rm -rf "$runs/claims" && mkdir -p "$runs/claims" "$out/encoder" "$out/runs"
lane() {
  for job in "${jobs[@]}"; do
    [ -f "$out/encoder/$job/encoder.json" ] && continue
    mkdir "$runs/claims/$job" 2>/dev/null || continue
    name=${job%_s*} seed=${job##*_s} run="$runs/$job"
    # shellcheck disable=SC2086
    torchrl-dali train --task ball_in_cup-catch --preset cpu --contexts double --seed "$seed" \
      --set total_steps=6000 --set max_episode_steps=100 --set prefill_episodes=10 ${ARGS[$name]} --run-dir "$run" --auto-resume \
      > "$run.log" 2>&1 || { echo "$job: training failed"; continue; }
    torchrl-dali analyse encoder "$run" --out "$out/encoder/$job" --threads 1 --episode-steps 500 \
      > "$out/encoder/$job.log" 2>&1
    mkdir -p "$out/runs/$job" && cp "$run/config.json" "$run/config_history.jsonl" "$out/runs/$job/"
    tr -d '\000' < "$run.log" | tr '\r' '\n' | grep -v "step/s" > "$out/runs/$job/train.log"
    echo "$(date -u +%H:%M:%S) $job done"
  done
}
date -u
lane & lane & wait
echo "all done $(date -u)"
