"""Does the loop learn? Evaluation returns over a wall-clock budget, against a random policy.

    OMP_NUM_THREADS=1 python benchmarks/bench_learning.py                       # DALI-S-chi, walker-walk, 60 min
    OMP_NUM_THREADS=1 python benchmarks/bench_learning.py --minutes 4           # a short check
    OMP_NUM_THREADS=1 python benchmarks/bench_learning.py --variant dreamer-dr --task ball_in_cup-catch

Trains one variant (featurized, the ``cpu`` preset unless ``--preset``) for at most
``--minutes`` of wall time, evaluates the deterministic policy on the first
``--eval-contexts`` training contexts every ``--eval-every`` env steps and once at the
end (the final one over ``--final-episodes`` episodes per context, fresh initial states), and
measures a uniform random policy on the same contexts in the same run.
Goal (walker-walk, DALI-S-chi, 60 minutes on 2 cores): final return >= 150 (random ~35).
Prints the curve (env steps, updates, minutes, return) and the env steps / updates reached.
"""

from __future__ import annotations

import argparse
import tempfile
import time

import numpy as np
import torch

from torchrl_dali.envs import ContextSet
from torchrl_dali.evaluation.rollouts.zero_shot import evaluate
from torchrl_dali.training.config import TASK_STEPS, make_config
from torchrl_dali.training.loop import Training

parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
parser.add_argument("--variant", default="dali-s-x")
parser.add_argument("--task", default="walker-walk")
parser.add_argument("--contexts", default="double")
parser.add_argument("--preset", default="cpu")
parser.add_argument("--minutes", type=float, default=60.0, help="wall-clock budget of the training")
parser.add_argument("--eval-every", type=int, default=2000, help="env steps between evaluations")
parser.add_argument("--eval-contexts", type=int, default=5)
parser.add_argument("--eval-episodes", type=int, default=1, help="episodes per context of the curve's evaluations")
parser.add_argument(
    "--final-episodes", type=int, default=5, help="episodes per context of the final and the random-policy evaluation"
)
parser.add_argument("--goal", type=float, default=150.0)
parser.add_argument("--seed", type=int, default=0)
parser.add_argument("--run-dir", default=None)
parser.add_argument("--set", dest="overrides", action="append", default=[])
args = parser.parse_args()

cfg = make_config(
    args.variant,
    args.task,
    contexts=args.contexts,
    preset=args.preset,
    seed=args.seed,
    overrides=[
        f"total_steps={TASK_STEPS[args.task]}",
        f"eval_every={args.eval_every}",
        f"eval_contexts={args.eval_contexts}",
        f"eval_episodes={args.eval_episodes}",
        "logger=csv",
        "progress=false",
        "checkpoint_every=10000",
        *args.overrides,
    ],
)
run_dir = args.run_dir or tempfile.mkdtemp(prefix="bench_learning_")
print(
    f"{cfg.variant} on {cfg.task} ({cfg.modality}, {cfg.contexts}), preset {cfg.preset}, seed {cfg.seed}: "
    f"budget {args.minutes:g} min, {cfg.updates_per_env_step:g} updates/env step, torch threads "
    f"{torch.get_num_threads()} -> {run_dir}",
    flush=True,
)

contexts = ContextSet.from_name(cfg.task, cfg.contexts, seed=cfg.context_seed)[: cfg.eval_contexts]
random_results = evaluate(
    "random",
    cfg.task,
    contexts,
    episodes=args.final_episodes,
    action_repeat=cfg.action_repeat,
    seed=cfg.seed + 10_000,
    deterministic=False,
)
random_return = float(np.mean([r.mean for r in random_results]))
print(f"random policy: {random_return:.1f} (per context: {[round(r.mean, 1) for r in random_results]})", flush=True)

run = Training(cfg, run_dir, evaluate=evaluate)
start = time.monotonic()
curve = []
evaluate_contexts = run.evaluate_training_contexts


def timed_evaluation() -> float:
    value = evaluate_contexts()
    c = run.counters
    curve.append((c.env_steps, c.updates, (time.monotonic() - start) / 60, value))
    print(
        f"  env step {c.env_steps:7d}  updates {c.updates:7d}  {curve[-1][2]:6.1f} min  return {value:7.1f}", flush=True
    )
    return value


run.evaluate_training_contexts = timed_evaluation
print("evaluation curve (deterministic policy, training contexts):")
summary = run.run(time_limit=args.minutes * 60)
if not curve or curve[-1][0] != run.counters.env_steps:
    timed_evaluation()
final_results = evaluate(
    run.agent,
    cfg.task,
    contexts,
    episodes=args.final_episodes,
    action_repeat=cfg.action_repeat,
    seed=cfg.seed + 20_000,
)
final = float(np.mean([r.mean for r in final_results]))
print(
    f"final evaluation, {args.final_episodes} episodes per context: {final:.1f} "
    f"(per context: {[round(r.mean, 1) for r in final_results]})"
)
minutes = (time.monotonic() - start) / 60
print(
    f"reached {summary['env_steps']} env steps ({summary['env_steps'] - cfg.prefill_steps} after the "
    f"{cfg.prefill_steps}-step random prefill) and {summary['updates']} updates in {minutes:.1f} min"
)
print(
    f"final return {final:.1f} vs random {random_return:.1f}; goal >= {args.goal:g}: "
    f"{'met' if final >= args.goal else 'not met'}"
)
