"""One torch thread vs torch's default for this package's small models, beside busy processes: the rule of
``torchrl_dali.threads`` and of its warning.

    python benchmarks/bench_threads.py [--task walker-walk] [--variant dali-s-x] [--steps 200] [--rounds 3]
    python benchmarks/bench_threads.py --compose-loss [--updates 5] [--rounds 2] [--busy 0 1]

Default: policy stepping of a tiny agent (``env.rollout``) in this process, the two settings
alternating round by round, each reporting its median. ``--compose-loss`` times the library user's
own loop instead: ``examples/compose_loss.py --updates N`` run whole (its random prefill, collection
and ``N`` rounded up to 50 updates) in a fresh process, once with ``--threads 1`` and once with
``--threads 0`` (torch's default, one thread per core), alternating. ``--busy`` lists how many
busy-loop processes (``while True: pass``, what a second job on the machine is) run beside the
measurement; each count is measured in turn in the same run, so the ratios compare under the same
background load (note it: the load average is printed).

The rounds interleave the two settings (``harness.py``); ``--json OUT`` also writes every round, the medians
and the load. The quickest run: ``--steps 20 --rounds 1``.

Run it WITHOUT ``OMP_NUM_THREADS`` (torch's default is then one thread per core). The goal: one thread at
least as fast as the default on a shared 2-core machine for the test / cpu presets and the tiny size.
"""

from __future__ import annotations

import argparse
import contextlib
import os
import subprocess
import sys
import time
from pathlib import Path

import harness

COMPOSE_LOSS = Path(__file__).resolve().parents[1] / "examples" / "compose_loss.py"


@contextlib.contextmanager
def busy_loops(count: int):
    """``count`` busy-loop processes for the duration of the block."""
    loops = [subprocess.Popen([sys.executable, "-c", "while True: pass"]) for _ in range(count)]
    try:
        time.sleep(1.0 if count else 0.0)  # let them start spinning
        yield
    finally:
        for loop in loops:
            loop.kill()
            loop.wait()


def policy_rounds(args, default: int) -> dict[int, dict[str, list[float]]]:
    import torch

    from torchrl_dali import make_agent, make_env

    env = make_env(args.task, contexts="double", seed=0)
    agent = make_agent(args.variant, env, size="tiny")
    env = agent.prime_env(env)

    def rollout(threads: int) -> None:
        torch.set_num_threads(threads)
        env.rollout(args.steps, agent.policy, break_when_any_done=False)

    with torch.no_grad():
        env.rollout(20, agent.policy)  # warm-up
        times = harness.interleaved_rounds({n: (lambda n=n: rollout(n)) for n in (1, default)}, args.rounds, warmup=0)
    torch.set_num_threads(default)
    return times


def compose_loss_rounds(args, default: int) -> dict[int, dict[str, list[float]]]:
    env = {k: v for k, v in os.environ.items() if k != "OMP_NUM_THREADS"}

    def whole_script(threads: int) -> None:
        argv = [sys.executable, str(COMPOSE_LOSS), "--updates", str(args.updates)]
        argv += ["--threads", "1" if threads == 1 else "0"]
        start = time.perf_counter()
        subprocess.run(argv, env=env, check=True, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        print(f"    ({threads} thread(s): {time.perf_counter() - start:.1f} s)", flush=True)  # a run can take minutes

    fns = {n: (lambda n=n: whole_script(n)) for n in (1, default)}
    return harness.interleaved_rounds(fns, args.rounds, warmup=0)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--task", default="walker-walk")
    parser.add_argument("--variant", default="dali-s-x")
    parser.add_argument("--steps", type=int, default=200, help="policy steps per round")
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--compose-loss", action="store_true", help="time examples/compose_loss.py in subprocesses")
    parser.add_argument("--updates", type=int, default=5, help="--compose-loss: its --updates")
    parser.add_argument("--busy", type=int, nargs="+", default=[0], help="busy-loop processes beside it, per part")
    harness.add_json_argument(parser)
    args = parser.parse_args(argv)
    if "OMP_NUM_THREADS" in os.environ:
        print(f"note: OMP_NUM_THREADS={os.environ['OMP_NUM_THREADS']} is set; torch's default is then that count")
    import torch

    default = torch.get_num_threads()
    record = harness.Record("bench_threads.py", args)
    if default == 1:
        print("torch's default is one thread here: nothing to compare")
        return 0
    if args.compose_loss:
        what = f"python examples/compose_loss.py --updates {args.updates} (whole script, fresh process)"
    else:
        what = f"{args.variant} tiny on {args.task}, {args.steps} policy steps"
    print(f"{what}; median of {args.rounds} rounds; {os.cpu_count()} cores, torch default {default} threads")
    for busy in args.busy:
        with busy_loops(busy):
            load = os.getloadavg()[0]
            times = (compose_loss_rounds if args.compose_loss else policy_rounds)(args, default)
        rows = record.add_timing(f"{busy} busy", times, baseline=1, busy=busy, load_at_start=load)
        one, many = rows[1]["median_wall"], rows[default]["median_wall"]
        print(f"  {busy} busy-loop process(es) beside it (load average {load:.1f} at the start):")
        print(f"    1 thread:             {one:7.2f} s  ({', '.join(f'{t:.1f}' for t in times[1]['wall'])})")
        rounds = ", ".join(f"{t:.1f}" for t in times[default]["wall"])
        print(f"    {default} threads (default): {many:7.2f} s  ({rounds})")
        print(f"    default / 1 thread:   {many / one:7.2f}x")
    record.write(args.json)
    return 0


if __name__ == "__main__":
    sys.exit(main())
