#!/usr/bin/env bash
# Does training reproduce bit for bit on one machine? The same cpu-preset DALI-S-χ run (ball_in_cup-catch, double
# contexts, seed 0, 3,000 env steps, one thread) trained twice in a row from this checkout; prints both weights
# digests (equal: it does). With machine_check.sh: two machines give two agents, one machine the same agent.
# Usage: studies/encoder_learning/determinism.sh [RUNS_DIR]     (run 2026-12-24 03:21-03:36 UTC; torchrl_dali/ as at f631341)
set -uo pipefail
cd "$(dirname "$0")/../.."
export OMP_NUM_THREADS=1
runs="${1:-runs/determinism}"
for k in a b; do
  rm -rf "$runs/$k"
  torchrl-dali train --variant dali-s-x --task ball_in_cup-catch --contexts double --preset cpu --seed 0 \
      --set total_steps=3000 --no-random-baseline --run-dir "$runs/$k" > "$runs.$k.log" 2>&1
  echo "train $k exit $?"
done
python - "$runs" <<'PY'
import sys

from torchrl_dali.evaluation.rollouts.runs import load_run, weights_digest

for k in "ab":
    run = load_run(f"{sys.argv[1]}/{k}")
    print(k, run.env_steps, weights_digest(run.agent))
PY
