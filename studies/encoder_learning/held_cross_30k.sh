#!/usr/bin/env bash
# Exploratory (docs/results/encoder_learning/held_cross_30k/PLAN.md): DALI-S-χ with L_cross on the held ĉ at every
# step, seeds 0-2, the study's training command, then the encoder instrument on each (long_runs.sh).
# Usage: studies/encoder_learning/held_cross_30k.sh [RUNS_DIR]   (default /work/runs/held_cross_30k)
cd "$(dirname "$0")" && exec ./long_runs.sh docs/results/encoder_learning/held_cross_30k \
  "${1:-/work/runs/held_cross_30k}" dali-s-x "--set agent.cross_targets=all --set agent.cross_context=held" 0 1 2
