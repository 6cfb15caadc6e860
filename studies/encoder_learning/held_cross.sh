#!/usr/bin/env bash
# The held-ĉ L_cross screen (docs/results/encoder_learning/held_cross/PLAN.md): DALI-S-χ with the defaults,
# with L_cross at every step, and with L_cross at every step on the segment's first ĉ; seeds 0-2, 6,000 env
# steps, two lanes, the instrument after each run. Resumable: rerun it.
# Usage: studies/encoder_learning/held_cross.sh [RUNS_DIR]   (default /work/runs/held_cross)
set -uo pipefail
cd "$(dirname "$0")/../.."
source studies/encoder_learning/screen_lanes.sh  # (one torch thread, the lower CPU share)
declare -A ARGS=(
  [x-held]="--variant dali-s-x" [x-all]="--variant dali-s-x --set agent.cross_targets=all"
  [x-cross-held]="--variant dali-s-x --set agent.cross_targets=all --set agent.cross_context=held"
)
jobs=()
for seed in 0 1 2; do
  for name in x-cross-held x-all x-held; do jobs+=("${name}_s$seed"); done
done
date -u
screen_lanes "${1:-/work/runs/held_cross}" docs/results/encoder_learning/held_cross "${jobs[@]}"
echo "all done $(date -u)"
