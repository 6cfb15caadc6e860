"""Cost of the in-training probe of ĉ (``probe_every``): its share of the training loop's wall time.

    OMP_NUM_THREADS=1 python benchmarks/bench_context_monitor.py [--variant dali-s-x] [--task ball_in_cup-catch]
        [--preset cpu] [--steps 5000] [--set probe_every=500]

Runs one training run with the monitor on (the preset's default interval unless ``--set``) and
reports the wall time of the probes (reading the replay, encoding, the ridge fit, the context-swap
test, logging) against the loop's, and the swap test's own share (``context/swap_ratio``). The
probe draws no random number, so the run trains exactly as with ``probe_every=0``
(tests/test_context_monitor.py checks the weights): the loop without it takes ``loop - probe``,
and the ratio printed is ``loop / (loop - probe)``. ``--json OUT`` also writes the figures and the load
(``harness.py``).
"""

from __future__ import annotations

import argparse
import os
import tempfile
import time

import harness
import torch

from torchrl_dali.training.config import make_config
from torchrl_dali.training.loop import Training

parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
parser.add_argument("--variant", default="dali-s-x")
parser.add_argument("--task", default="ball_in_cup-catch")
parser.add_argument("--preset", default="cpu")
parser.add_argument("--steps", type=int, default=3000, help="env steps of the run")
parser.add_argument("--set", dest="overrides", action="append", default=[])
harness.add_json_argument(parser)
args = parser.parse_args()
record = harness.Record("bench_context_monitor.py", args)

cfg = make_config(
    args.variant,
    args.task,
    preset=args.preset,
    overrides=[f"total_steps={args.steps}", "logger=none", "progress=false", "checkpoint_every=0", *args.overrides],
)
run = Training(cfg, tempfile.mkdtemp(prefix="bench_context_monitor_"))
probes = []
probe = run._maybe_probe


def timed_probe():
    before = run.monitor_time
    probe()
    if run.monitor_time > before:
        probes.append((run.counters.env_steps, run.monitor_time - before, dict(run.probe_scores)))
        step, seconds, scores = probes[-1]
        shown = " ".join(f"{k.removeprefix('r2_')}={v:.2f}" for k, v in scores.items()) or "(too few episodes)"
        loop = sum(run.timings.values())
        print(f"  probe at {step}: {seconds * 1000:.0f} ms (loop so far {loop:.0f} s)  {shown}", flush=True)


run._maybe_probe = timed_probe
start = time.perf_counter()
run.run()
wall = time.perf_counter() - start
loop = sum(run.timings.values())
print(
    f"{cfg.variant} on {cfg.task}, preset {cfg.preset}: {cfg.total_steps} env steps, {run.counters.updates} updates, "
    f"probe every {cfg.probe_interval} env steps, torch threads {torch.get_num_threads()}, load {os.getloadavg()}"
)
# A full probe (the monitor's max_episodes, here the stored episodes repeated: same sizes, same cost)
# against the loop time of one probe interval.
from torchrl_dali.training.context_monitor import recent_episodes  # noqa: E402

stored = recent_episodes(run.replay.storage, cfg.total_steps, episode_length=cfg.episode_length, num_envs=cfg.num_envs)
full = stored[torch.arange(run.monitor.max_episodes) % stored.shape[0]]
times, swap_times = [], []
for _ in range(3):
    before = run.monitor.swap_time
    t0 = time.perf_counter()
    run.monitor(full, cfg.total_steps)
    times.append(time.perf_counter() - t0)
    swap_times.append(run.monitor.swap_time - before)
per_interval = loop / (cfg.total_steps / cfg.probe_interval)
print(
    f"one probe of {full.shape[0]} episodes x {full.shape[1]} steps: {1000 * min(times):.0f} ms (best of 3), "
    f"{100 * min(times) / per_interval:.2f} % of the loop's {per_interval:.1f} s per probe interval; "
    f"its swap test (context/swap_ratio, goal <= 2 %): {1000 * min(swap_times):.0f} ms, "
    f"{100 * min(swap_times) / per_interval:.2f} %"
)
print(
    f"loop {loop:.1f} s (wall {wall:.1f} s), probes {run.monitor_time:.2f} s in {len(probes)} calls: "
    f"{100 * run.monitor_time / loop:.2f} % of the loop; loop with / without the monitor: "
    f"{loop / (loop - run.monitor_time):.4f}"
)
record.add(
    "monitor",
    {
        "loop_s": loop,
        "wall_s": wall,
        "probes": [{"env_steps": step, "seconds": seconds, "scores": scores} for step, seconds, scores in probes],
        "monitor_s": run.monitor_time,
        "share_of_loop": run.monitor_time / loop,
        "full_probe_s": times,
        "full_probe_swap_s": swap_times,
        "full_probe_share_of_interval": min(times) / per_interval,
    },
)
record.write(args.json)
