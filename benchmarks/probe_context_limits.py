"""Where the simulation of each contextual task stops working: the evidence for the allowed ranges.

For each task and feature it runs episodes (1000 control steps; uniform random
actions and bang-bang actions, ±1 held for 10 steps, alternately) at the
bound of the allowed range (:data:`torchrl_dali.envs.contexts.TASKS`) and
past it, with the range check bypassed, and prints how many ended in
dm_control's ``PhysicsError`` (``mjWARN_BADQACC``) and the largest joint speed.
For ball_in_cup's string length it prints the share of collision-free draws
of dm_control's initial ball position (measured, and ``(0.975 - L) / 0.3``).

Goal: no episode fails at any bound; the values past it fail (or, for the
string, no draw succeeds). Run from the repository root::

    OMP_NUM_THREADS=1 python benchmarks/probe_context_limits.py [--episodes 4]
"""

from __future__ import annotations

import argparse
import time

import numpy as np

import torchrl_dali.envs  # noqa: F401  (headless rendering set-up before dm_control)
from torchrl_dali.envs import physics as physics_module
from torchrl_dali.envs.contexts import default_context, task_features

# (task, feature, values): the allowed bound first, then values past it.
CASES = [
    ("ball_in_cup-catch", "gravity", [100.0, 1e12]),
    ("walker-walk", "gravity", [100.0, 1e12]),
    ("quadruped-walk", "gravity", [100.0, 1e12]),
    ("walker-walk", "actuator_strength", [5.0, 10.0, 100.0]),
    ("quadruped-walk", "actuator_strength", [2.5, 2.7, 2.8, 3.0]),
    ("ball_in_cup-catch", "string_length", [0.025, 0.9]),
]
PLACEMENT = [0.6, 0.8, 0.9, 0.95, 0.97, 0.975, 1.0]


def _unchecked(task, context):
    return {**default_context(task), **context}


def run_episodes(task: str, context: dict, episodes: int, steps: int, seed: int) -> tuple[int, float]:
    from dm_control import suite
    from dm_control.rl.control import PhysicsError

    domain, name = task.split("-")
    env = suite.load(domain, name, task_kwargs={"random": seed})
    physics_module.ContextualPhysics(env, task).apply(context)
    spec = env.action_spec()
    rng = np.random.default_rng(seed)
    failures, speed = 0, 0.0
    for episode in range(episodes):
        try:
            env.reset()
            for t in range(steps):
                if episode % 2 == 0:
                    action = rng.uniform(spec.minimum, spec.maximum)
                elif t % 10 == 0:
                    action = rng.choice([-1.0, 1.0], size=spec.shape)
                env.step(action)
                speed = max(speed, float(np.abs(env.physics.data.qvel).max()))
        except PhysicsError:
            failures += 1
    return failures, speed


def placement_rate(length: float, draws: int, seed: int) -> float:
    """Share of dm_control's ball draws (``BallInCup.initialize_episode``) that touch nothing."""
    from dm_control import suite

    env = suite.load("ball_in_cup", "catch")
    physics_module.ContextualPhysics(env, "ball_in_cup-catch").apply({"string_length": length})
    physics, rng, free = env.physics, np.random.RandomState(seed), 0
    for _ in range(draws):
        physics.named.data.qpos["ball_x"] = rng.uniform(-0.2, 0.2)
        physics.named.data.qpos["ball_z"] = rng.uniform(0.2, 0.5)
        physics.after_reset()
        free += physics.data.ncon == 0
    return free / draws


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--episodes", type=int, default=4)
    parser.add_argument("--steps", type=int, default=1000, help="control steps per episode")
    parser.add_argument("--draws", type=int, default=2000, help="ball draws per string length")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    physics_module.validate_context = _unchecked  # the probe goes past the allowed ranges
    print(f"{'task':18s} {'feature':18s} {'value':>8s} {'allowed':>14s} {'failed':>7s} {'max |qvel|':>11s}")
    for task, feature, values in CASES:
        allowed = next(f for f in task_features(task) if f.name == feature).allowed_range
        for value in values:
            start = time.monotonic()
            failed, speed = run_episodes(task, {feature: value}, args.episodes, args.steps, args.seed)
            print(
                f"{task:18s} {feature:18s} {value:8.3g} {allowed:>14s} {failed:3d}/{args.episodes:<3d} "
                f"{speed:11.3g}  ({time.monotonic() - start:.1f} s)",
                flush=True,
            )
    print("\nball_in_cup: share of collision-free initial ball draws")
    for length in PLACEMENT:
        rate = placement_rate(length, args.draws, args.seed)
        print(f"  L = {length:5.3f}: {rate:.3f} (predicted {min(1.0, max(0.0, (0.975 - length) / 0.3)):.3f})")


if __name__ == "__main__":
    main()
