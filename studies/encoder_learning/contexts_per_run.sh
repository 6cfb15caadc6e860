#!/usr/bin/env bash
# docs/results/encoder_learning/contexts_per_run/PLAN.md: DALI-S and DALI-S-χ with 100-step training episodes
# (60 contexts in 6,000 env steps; 10 prefill episodes keep the 1,000 prefill steps and 1,250 updates), seeds
# 0-2, two lanes, then the instrument on the plan's 500-step random-action episodes; compared with the held-ĉ
# screen's window runs. Waits for held_context.sh; run it with PYTHONPATH=/work/wt-held (the screen's code,
# 5819906). Resumable: rerun it (a run with its instrument output is skipped). The first pass lacked
# --episode-steps 500, so the instrument read the runs' own 100-step episodes (kept in encoder_100step/); the
# 500-step scores come from this script's INSTRUMENT_ARGS as it now reads (the option is newer than 5819906:
# from the main checkout), run by hand on each finished run.
# Usage: studies/encoder_learning/contexts_per_run.sh [RUNS_DIR]   (default /work/runs/contexts_per_run)
set -uo pipefail
cd "$(dirname "$0")/../.."
source studies/encoder_learning/screen_lanes.sh  # (one torch thread, the lower CPU share)
while pgrep -f "held_context.sh" > /dev/null; do sleep 20; done
declare -A ARGS=([s-ep100]="--variant dali-s" [x-ep100]="--variant dali-s-x")
TRAIN_ARGS="--set max_episode_steps=100 --set prefill_episodes=10" INSTRUMENT_ARGS="--episode-steps 500"
jobs=()
for seed in 0 1 2; do jobs+=("x-ep100_s$seed" "s-ep100_s$seed"); done
date -u
screen_lanes "${1:-/work/runs/contexts_per_run}" docs/results/encoder_learning/contexts_per_run "${jobs[@]}"
echo "all done $(date -u)"
