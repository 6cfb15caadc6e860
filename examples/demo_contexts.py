"""Random-policy episodes across contexts: what the contextual envs do.

Rolls out one episode per context of a few training, interpolation and
extrapolation contexts of ``ball_in_cup-catch`` and ``walker-walk`` and prints
each context, its regime and the return. Runs in about a minute on a laptop CPU.

    python examples/demo_contexts.py [--episodes-per-task 4] [--seed 0]
"""

import argparse
import time

import torch

from torchrl_dali.envs import ContextSet, make_env, regime


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--tasks", nargs="+", default=["ball_in_cup-catch", "walker-walk"])
    parser.add_argument("--episodes-per-task", type=int, default=6)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    torch.set_num_threads(1)  # one env step at a time: more threads only wait on each other (torchrl_dali/threads.py)

    for task in args.tasks:
        grid = ContextSet.evaluation_grid(task)
        # An even spread over the grid, so every regime shows up.
        step = max(1, len(grid) // args.episodes_per_task)
        contexts = grid[::step][: args.episodes_per_task]
        env = make_env(task, contexts=contexts, order="sequential", seed=args.seed)
        print(f"\n{task}: {len(contexts)} random-policy episodes, action repeat 2")
        print(f"  {'context':<44} {'regime':<12} {'return':>8}")
        for _ in contexts:
            start = time.perf_counter()
            td = env.rollout(10_000, break_when_any_done=True)
            context = {name: round(float(td[0]["context", name]), 3) for name in contexts.names}
            ret = float(td[-1]["next", "episode_reward"])
            label = regime(task, context)
            print(f"  {str(context):<44} {label:<12} {ret:8.1f}   ({time.perf_counter() - start:.1f} s)")


if __name__ == "__main__":
    main()
