#!/usr/bin/env bash
# Screen of the encoder study (docs/results/encoder_learning.md): one run per line of RUNS,
# cpu preset, ball_in_cup-catch, `double`, seed and steps as given; resumable (--auto-resume).
# Usage: studies/encoder_learning/screen.sh NAME [NAME ...]   (names from the table below)
set -euo pipefail
cd "$(dirname "$0")/../.."
declare -A RUNS=(
  [s-fw32]="--variant dali-s --set agent.forward_hidden=32"
  [s-fw128]="--variant dali-s --set agent.forward_hidden=128"
  [s-fw128-lr1e-3]="--variant dali-s --set agent.forward_hidden=128 --set agent.lr_context=1e-3"
  [s-fw128-lr1e-4]="--variant dali-s --set agent.forward_hidden=128 --set agent.lr_context=1e-4"
  [x-fw128]="--variant dali-s-x --set agent.forward_hidden=128"
  [x-fw128-norm]="--variant dali-s-x --set agent.forward_hidden=128 --set agent.cross_context_norm=batch"
  [x-fw128-cw0.1]="--variant dali-s-x --set agent.forward_hidden=128 --set agent.cross_context_weight=0.1"
  [x-fw128-fdall]="--variant dali-s-x --set agent.forward_hidden=128 --set agent.fd_targets=all"
  [x-fw128-norm-fdall]="--variant dali-s-x --set agent.forward_hidden=128 --set agent.cross_context_norm=batch --set agent.fd_targets=all"
  [x-fw128-cw0.1-fdall]="--variant dali-s-x --set agent.forward_hidden=128 --set agent.cross_context_weight=0.1 --set agent.fd_targets=all"
  # The confirmation: the settings the screen chose (decisions 1-4), spelled out for the pinned code.
  [x-final]="--variant dali-s-x --set agent.forward_hidden=128 --set agent.cross_context_weight=0.1 --set agent.fd_targets=all --set agent.lr_context=1e-3"
)
steps=${STEPS:-6000}
seed=${SEED:-0}
for name in "$@"; do
  args=${RUNS[$name]:?unknown screen run $name}
  # shellcheck disable=SC2086
  OMP_NUM_THREADS=1 torchrl-dali train --task ball_in_cup-catch --preset cpu --contexts double --seed "$seed" \
    --set total_steps="$steps" $args --run-dir "runs/encoder_screen/${name}_s${seed}" --auto-resume \
    > "runs/encoder_screen/${name}_s${seed}.log" 2>&1
done
