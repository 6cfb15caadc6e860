#!/usr/bin/env bash
# The held-ĉ screen (docs/results/encoder_learning/held_context/PLAN.md): DALI-S and DALI-S-χ, agent.fd_context
# window vs held, seeds 0-2, 6,000 env steps, two lanes that take the next unclaimed run; after each run the
# instrument. Resumable: rerun it; a run with its instrument output is skipped, a cut one resumes (--auto-resume).
# Usage: studies/encoder_learning/held_context.sh [RUNS_DIR]   (default /work/runs/held_context)
set -uo pipefail
cd "$(dirname "$0")/../.."
echo 10 > /proc/self/autogroup 2>/dev/null || true
export OMP_NUM_THREADS=1
runs="${1:-/work/runs/held_context}" out=docs/results/encoder_learning/held_context
declare -A ARGS=(
  [s-window]="--variant dali-s" [s-held]="--variant dali-s --set agent.fd_context=held"
  [x-window]="--variant dali-s-x" [x-held]="--variant dali-s-x --set agent.fd_context=held"
)
jobs=()
for seed in 0 1 2; do
  for name in x-window x-held s-window s-held; do jobs+=("${name}_s$seed"); done
done
rm -rf "$runs/claims" && mkdir -p "$runs/claims" "$out/encoder" "$out/runs"
lane() {
  for job in "${jobs[@]}"; do
    [ -f "$out/encoder/$job/encoder.json" ] && continue
    mkdir "$runs/claims/$job" 2>/dev/null || continue
    name=${job%_s*} seed=${job##*_s} run="$runs/$job"
    # shellcheck disable=SC2086
    torchrl-dali train --task ball_in_cup-catch --preset cpu --contexts double --seed "$seed" \
      --set total_steps=6000 ${ARGS[$name]} --run-dir "$run" --auto-resume > "$run.log" 2>&1 || { echo "$job: training failed"; continue; }
    torchrl-dali analyse encoder "$run" --out "$out/encoder/$job" --threads 1 > "$out/encoder/$job.log" 2>&1
    mkdir -p "$out/runs/$job" && cp "$run/config.json" "$run/config_history.jsonl" "$out/runs/$job/"
    tr -d '\000' < "$run.log" | tr '\r' '\n' | grep -v "step/s" > "$out/runs/$job/train.log"
    echo "$(date -u +%H:%M:%S) $job done"
  done
}
date -u
lane & lane & wait
echo "all done $(date -u)"
