#!/usr/bin/env bash
# The final-code check of docs/results/encoder_study.md: Dreamer-DR and DALI-S-χ seed 0 trained and evaluated
# by the study's own command on this checkout's code (the study itself trained at d897ff6), DALI-S-χ's encoder
# instrument, then final_code_check.py against the study's three seeds (exit 1 if the tables do not hold).
# Resumable: rerun the same command. Usage: [JOBS=1] studies/encoder_learning/final_code_check.sh [RUNS_DIR]
set -euo pipefail
cd "$(dirname "$0")/../.."
out=docs/results/encoder_learning/final_code runs="${1:-runs/final_code}"
run=ball_in_cup-catch_dali-s-x_featurized_double_s0
export OMP_NUM_THREADS=1
torchrl-dali study --variants dreamer-dr dali-s-x --seeds 0 --steps 30000 --phases train evaluate \
    --out "$out" --runs-dir "$runs" --jobs "${JOBS:-2}"
[ -f "$out/encoder/$run/encoder.json" ] ||
    torchrl-dali analyse encoder "$runs/$run" --out "$out/encoder/$run" --threads 1
python studies/encoder_learning/final_code_check.py docs/results/encoder_learning/study "$out" | tee "$out/check.txt"
