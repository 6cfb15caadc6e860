"""Policy stepping of a tiny agent with one torch thread vs torch's default: the rule of ``torchrl_dali.threads``.

    python benchmarks/bench_threads.py [--task walker-walk] [--variant dali-s-x] [--steps 200] [--rounds 3]

Run it WITHOUT ``OMP_NUM_THREADS`` (torch's default is then one thread per core). One
process; the two settings alternate round by round and each reports its median, so the
ratio holds on a loaded machine (note the load: ``uptime``). The goal: 1 thread at least as
fast as the default on a shared 2-core machine for the test / cpu presets.
"""

from __future__ import annotations

import argparse
import os
import statistics
import time

import torch

from torchrl_dali import make_agent, make_env

parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
parser.add_argument("--task", default="walker-walk")
parser.add_argument("--variant", default="dali-s-x")
parser.add_argument("--steps", type=int, default=200)
parser.add_argument("--rounds", type=int, default=3)
args = parser.parse_args()

default = torch.get_num_threads()
env = make_env(args.task, contexts="double", seed=0)
agent = make_agent(args.variant, env, size="tiny")
env = agent.prime_env(env)
times: dict[int, list[float]] = {1: [], default: []}
with torch.no_grad():
    env.rollout(20, agent.policy)  # warm-up
    for _ in range(args.rounds):
        for threads in times:
            torch.set_num_threads(threads)
            start = time.perf_counter()
            env.rollout(args.steps, agent.policy, break_when_any_done=False)
            times[threads].append(time.perf_counter() - start)
one, many = statistics.median(times[1]), statistics.median(times[default])
print(
    f"{args.variant} tiny on {args.task}, {args.steps} policy steps, median of {args.rounds} rounds; "
    f"OMP_NUM_THREADS={os.environ.get('OMP_NUM_THREADS')}, {os.cpu_count()} cores"
)
print(f"  1 thread:            {one:6.2f} s")
print(f"  {default} threads (default): {many:6.2f} s")
print(f"  default / 1 thread:  {many / one:6.2f}x")
