#!/usr/bin/env bash
# Exploratory (docs/results/encoder_learning/held_seeds/PLAN.md): DALI-S seeds 3 and 4 with the study's training
# command (held-ĉ default), then the encoder instrument on each. Resumable (--auto-resume; a run with its
# instrument output is skipped).
# Usage: studies/encoder_learning/held_seeds.sh [RUNS_DIR]   (default /work/runs/held_seeds)
set -uo pipefail
cd "$(dirname "$0")/../.."
source studies/encoder_learning/screen_lanes.sh
echo 10 > /proc/self/autogroup 2>/dev/null || true
export OMP_NUM_THREADS=1
runs="${1:-/work/runs/held_seeds}" out=docs/results/encoder_learning/held_seeds
mkdir -p "$runs" "$out/encoder" "$out/runs"
one() {
  seed=$1 name=ball_in_cup-catch_dali-s_featurized_double_s$1
  [ -f "$out/encoder/$name/encoder.json" ] && return
  torchrl-dali train --variant dali-s --task ball_in_cup-catch --contexts double --preset cpu --seed "$seed" \
    --set total_steps=30000 --run-dir "$runs/$name" --auto-resume > "$runs/$name.log" 2>&1 || { echo "s$seed failed"; return; }
  torchrl-dali analyse encoder "$runs/$name" --out "$out/encoder/$name" --threads 1 > "$out/encoder/$name.log" 2>&1
  record_run "$runs/$name" "$runs/$name.log" "$out/runs/$name"
  echo "$(date -u +%H:%M:%S) seed $seed done"
}
date -u
one 3 & one 4 & wait
echo "all done $(date -u)"
