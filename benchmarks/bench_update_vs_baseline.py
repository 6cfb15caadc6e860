"""One training update of two checkouts of this package, timed in alternating subprocesses (issue 27's goal).

The goal: the ``cpu`` preset's update on TorchRL's modules is no slower than 1.25x today's (the lean
stack's), measured in the same run. One long-lived subprocess per checkout imports ``torchrl_dali`` from it
(``PYTHONPATH``), builds each variant's agent as training does (``make_config(variant, "walker-walk",
preset)`` + ``build_agent``, seed 0) and runs ``--warmup`` untimed updates; then, on request, it times
``--updates`` updates of one fixed synthetic featurized walker sample (one episode boundary in the middle)
with one torch thread. Rounds alternate the two subprocesses (today, new, new, today, ...) for each variant,
one running at a time, so that a shared machine's load falls on both alike; a round's figure is the median
of its updates, the result the median over rounds. Prints, per variant, both medians and the ratio
new / today by CPU time (the goal's clock) and wall clock, and the load average before and after;
``--json PATH`` stores everything.

Run (the goal's measurement; about 25 minutes on a loaded 2-core machine)::

    OMP_NUM_THREADS=1 nice -n 10 python benchmarks/bench_update_vs_baseline.py \\
        --today /path/to/today/checkout --new . --preset cpu --variants dali-s-x,dreamer-dr --budget 1500

``--backend scan`` runs the new checkout with ``agent.rollout_backend=scan`` (TorchRL's
``compile_rollout("scan")``; each subprocess compiles it first, minutes on a CPU). ``--new-set KEY=VALUE``
(repeatable) gives the new side more ``make_config`` overrides: with ``--today .`` too, the cost of a setting
on one code, e.g. ``--new-set window=64`` (the paper's K against the ``cpu`` preset's 32); such a run
measures the setting, not issue 27's goal, and prints no verdict. ``--quick``: the ``test``
preset, one round, one timed update (a check that both sides run, not a measurement).
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import time

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import harness  # noqa: E402

GOAL = 1.25

WORKER = r"""
import json, sys, time
import torch
torch.set_num_threads(1)
from tensordict import TensorDict
from torchrl_dali.envs import make_env
from torchrl_dali.training.config import make_config
from torchrl_dali.training.loop import build_agent

preset, backend, warmup, extra = sys.argv[1], sys.argv[2], int(sys.argv[3]), json.loads(sys.argv[4])
env = make_env("walker-walk")
built = {}


def build(variant):
    overrides = ([] if backend == "default" else [f"agent.rollout_backend={backend}"]) + extra
    config = make_config(variant, "walker-walk", preset=preset, overrides=overrides)
    torch.manual_seed(0)
    agent = build_agent(config, env, compile=False)
    optimizer = agent.optimizer()
    obs_dim = env.observation_spec["observation"].shape[-1]
    act_dim = env.action_spec.shape[-1]
    batch, steps = config.batch_size, agent.sample_length(config.sequence_length)
    g = torch.Generator().manual_seed(0)
    obs = torch.randn(batch, steps + 1, obs_dim, generator=g)
    is_init = torch.zeros(batch, steps, 1, dtype=torch.bool)
    done = torch.zeros(batch, steps, 1, dtype=torch.bool)
    is_init[:, steps // 2] = True
    done[:, steps // 2 - 1] = True
    context = {"gravity": torch.full((batch, steps, 1), 9.81), "actuator_strength": torch.ones(batch, steps, 1)}
    sample = TensorDict({
        "observation": obs[:, :-1], "action": torch.rand(batch, steps, act_dim, generator=g) * 2 - 1,
        "is_init": is_init, "context": context,
        "next": {"observation": obs[:, 1:].clone(), "reward": torch.rand(batch, steps, 1, generator=g),
                 "done": done, "terminated": torch.zeros(batch, steps, 1, dtype=torch.bool),
                 "context": dict(context)},
    }, [batch, steps])
    start = time.perf_counter()
    for _ in range(warmup):
        agent.update(sample, optimizer)
    return agent, optimizer, sample, time.perf_counter() - start


print("READY", flush=True)
for line in sys.stdin:
    variant, updates = line.split()
    if variant not in built:
        built[variant] = build(variant)
    agent, optimizer, sample, warmup_s = built[variant]
    cpu, wall = [], []
    for _ in range(int(updates)):
        c0, w0 = time.process_time(), time.perf_counter()
        losses = agent.update(sample, optimizer)
        cpu.append(time.process_time() - c0)
        wall.append(time.perf_counter() - w0)
    finite = all(bool(torch.isfinite(v).all()) for k, v in losses.items() if k.startswith("loss_"))
    print("RESULT " + json.dumps({"cpu": cpu, "wall": wall, "warmup_s": warmup_s, "finite": finite,
                                  "batch": sample.shape[0], "sample_length": sample.shape[1]}), flush=True)
"""


class Worker:
    """A subprocess that imports ``torchrl_dali`` from ``checkout`` once and times updates on request."""

    def __init__(self, checkout: str, preset: str, backend: str, warmup: int, overrides: list[str] = ()):
        env = {**os.environ, "PYTHONPATH": os.path.abspath(checkout), "OMP_NUM_THREADS": "1"}
        self.name = f"{checkout} ({backend}{''.join(' ' + o for o in overrides)})"
        self.process = subprocess.Popen(
            [sys.executable, "-c", WORKER, preset, backend, str(warmup), json.dumps(list(overrides))],
            env=env,
            cwd=os.path.abspath(checkout),
            stdin=subprocess.PIPE,
            stdout=subprocess.PIPE,
            text=True,
        )
        self._expect("READY")

    def _expect(self, prefix: str) -> str:
        for line in self.process.stdout:
            if line.startswith(prefix):
                return line[len(prefix) :].strip()
        raise RuntimeError(f"worker {self.name} exited ({self.process.wait()}) before {prefix!r}")

    def time_updates(self, variant: str, updates: int) -> dict:
        """Per-update CPU and wall seconds of ``updates`` updates (the agent is built and warmed on first use)."""
        self.process.stdin.write(f"{variant} {updates}\n")
        self.process.stdin.flush()
        return json.loads(self._expect("RESULT "))

    def close(self) -> None:
        self.process.stdin.close()
        self.process.wait()


def summarize(results: dict[str, list[dict]]) -> dict:
    """Per side: the median over rounds of each round's median (CPU and wall), and the ratios new / today."""
    out = {}
    for side, rounds in results.items():
        out[side] = {clock: statistics.median(statistics.median(r[clock]) for r in rounds) for clock in ("cpu", "wall")}
        out[side]["rounds"] = len(rounds)
        out[side]["finite"] = all(r["finite"] for r in rounds)
    if results.get("today") and results.get("new"):
        for clock in ("cpu", "wall"):
            out[f"ratio_{clock}"] = out["new"][clock] / out["today"][clock]
    return out


def main(argv: list[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--today", required=True, help="checkout of today's code (the baseline)")
    parser.add_argument("--new", default=".", help="checkout of the new code (default: this one)")
    parser.add_argument("--preset", default="cpu", help="make_config preset (default cpu)")
    parser.add_argument("--variants", default="dali-s-x,dreamer-dr")
    parser.add_argument("--backend", default="default", help="the new checkout's agent.rollout_backend")
    parser.add_argument("--new-set", action="append", default=[], metavar="KEY=VALUE", help="the new side's overrides")
    parser.add_argument("--rounds", type=int, default=8, help="rounds per variant (at most)")
    parser.add_argument("--warmup", type=int, default=2)
    parser.add_argument("--updates", type=int, default=6, help="timed updates per subprocess")
    parser.add_argument("--budget", type=float, default=1500, help="start no round after this many seconds")
    parser.add_argument("--quick", action="store_true", help="test preset, one round, one update")
    parser.add_argument("--json", default=None)
    args = parser.parse_args(argv)
    if args.quick:
        args.preset, args.rounds, args.warmup, args.updates = "test", 1, 1, 1
    variants = [v for v in args.variants.split(",") if v]
    load_before = harness.load_average()
    start = time.perf_counter()
    workers = {
        "today": Worker(args.today, args.preset, "default", args.warmup),
        "new": Worker(args.new, args.preset, args.backend, args.warmup, args.new_set),
    }
    results = {v: {"today": [], "new": []} for v in variants}
    try:
        for index in range(args.rounds):
            if index and time.perf_counter() - start > args.budget:
                break
            order = ("today", "new") if index % 2 == 0 else ("new", "today")
            for variant in variants:
                for side in order:
                    results[variant][side].append(workers[side].time_updates(variant, args.updates))
            print(f"round {index + 1} done at {time.perf_counter() - start:.0f} s", file=sys.stderr, flush=True)
    finally:
        for worker in workers.values():
            worker.close()
    load_after = harness.load_average()
    summary = {variant: summarize(results[variant]) for variant in variants}
    payload = {
        "preset": args.preset,
        "backend": args.backend,
        "new_set": args.new_set,
        "today": os.path.abspath(args.today),
        "new": os.path.abspath(args.new),
        "warmup": args.warmup,
        "updates": args.updates,
        "load_before": load_before,
        "load_after": load_after,
        "elapsed_s": time.perf_counter() - start,
        "summary": summary,
        "results": results,
    }
    print(
        f"preset {args.preset}, new backend {args.backend}{''.join(' ' + o for o in args.new_set)}, one thread, "
        f"{args.warmup} warm-up + {args.updates} timed updates per subprocess, rounds alternate the checkouts"
    )
    print(
        f"{'variant':<12} {'rounds':>6} {'today cpu s':>11} {'new cpu s':>9} {'x today':>7}  "
        f"{'today wall s':>12} {'new wall s':>10} {'x today':>7}" + ("" if args.new_set else f"  goal (cpu) <= {GOAL}x")
    )
    for variant, s in summary.items():
        if "ratio_cpu" not in s:
            continue
        verdict = "" if args.new_set else "met" if s["ratio_cpu"] <= GOAL else "NOT met"
        print(
            f"{variant:<12} {s['new']['rounds']:>6} {s['today']['cpu']:>11.3f} {s['new']['cpu']:>9.3f} "
            f"{s['ratio_cpu']:>7.2f}  {s['today']['wall']:>12.3f} {s['new']['wall']:>10.3f} {s['ratio_wall']:>7.2f}"
            f"  {verdict}"
        )
    print(f"load before: {load_before.get('uptime', load_before)}")
    print(f"load after:  {load_after.get('uptime', load_after)}")
    if args.json:
        harness.write_json(args.json, payload)
    return payload


if __name__ == "__main__":
    main()
