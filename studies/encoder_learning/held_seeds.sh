#!/usr/bin/env bash
# Exploratory (docs/results/encoder_learning/held_seeds/PLAN.md): DALI-S seeds 3 and 4 with the study's training
# command (held-ĉ default), then the encoder instrument on each (long_runs.sh).
# Usage: studies/encoder_learning/held_seeds.sh [RUNS_DIR]   (default /work/runs/held_seeds)
cd "$(dirname "$0")" && exec ./long_runs.sh docs/results/encoder_learning/held_seeds "${1:-/work/runs/held_seeds}" dali-s "" 3 4
