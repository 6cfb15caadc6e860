"""Throughput of the training loop at the cpu preset: env steps/s, updates/s, collection overhead.

    OMP_NUM_THREADS=1 python benchmarks/bench_throughput.py [--variant dali-s-x] [--task walker-walk]

Measures, in one process (after a random prefill):

- **update**: ``Agent.update`` on replay samples (sampling included), ``--updates`` per round;
- **sample**: the replay sample alone;
- **acting**: the collector with the acting policy, no updates (env steps/s of collection);
- **loop**: ``Training.run`` over ``--loop-steps`` env steps (collection, storing, the
  train-ratio updates, logging; the final checkpoint is timed apart).

Rounds of update / sample / acting are interleaved (``harness.py``) and their medians reported. The
collection overhead is the loop's wall time over the time its updates alone take
(``updates x median update time``): 1.0 means collection is free. ``--json OUT`` also writes every round,
the loop's figures and the load. The quickest run: ``--preset test --updates 1 --acting-steps 20 --rounds 1
--loop-steps 20``.
"""

from __future__ import annotations

import argparse
import statistics
import tempfile
import time

import harness
import torch
from torchrl.collectors import Collector
from torchrl.envs.utils import ExplorationType

from torchrl_dali.training.config import make_config
from torchrl_dali.training.loop import Training, build_env
from torchrl_dali.training.replay import from_storage

parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
parser.add_argument("--variant", default="dali-s-x")
parser.add_argument("--task", default="walker-walk")
parser.add_argument("--preset", default="cpu")
parser.add_argument("--updates", type=int, default=5, help="updates per round")
parser.add_argument("--acting-steps", type=int, default=200, help="policy env steps per round")
parser.add_argument("--rounds", type=int, default=3)
parser.add_argument("--loop-steps", type=int, default=200, help="env steps of the full-loop measurement")
parser.add_argument("--set", dest="overrides", action="append", default=[])
harness.add_json_argument(parser)
args = parser.parse_args()
record = harness.Record("bench_throughput.py", args)
torch.set_num_threads(torch.get_num_threads())

cfg = make_config(
    args.variant,
    args.task,
    preset=args.preset,
    overrides=["logger=none", "progress=false", "eval_every=0", "checkpoint_every=0", *args.overrides],
)
cfg.total_steps = cfg.prefill_steps + cfg.episode_length * -(-args.loop_steps // cfg.episode_length)
run = Training(cfg, tempfile.mkdtemp(prefix="bench_throughput_"))
t0 = time.perf_counter()
run.run(max_env_steps=cfg.prefill_steps)  # random prefill + the first update + a checkpoint
prefill_time = time.perf_counter() - t0
agent, optimizer = run.agent, run.optimizer
print(
    f"{cfg.variant} on {cfg.task}, preset {cfg.preset}: B={cfg.batch_size} x T={run.sample_length} "
    f"(L={cfg.sequence_length}, K={cfg.window}), {cfg.updates_per_env_step:g} updates/env step, "
    f"torch threads {torch.get_num_threads()}"
)
print(f"prefill: {cfg.prefill_steps} random env steps + 1 update in {prefill_time:.1f} s")

acting_env = agent.prime_env(build_env(cfg, seed=cfg.seed + 1))
collector = Collector(
    acting_env,
    agent.policy,
    frames_per_batch=args.acting_steps,
    total_frames=-1,
    exploration_type=ExplorationType.RANDOM,
)
batches = iter(collector)
next(batches)  # warm-up


def update_round() -> None:
    for _ in range(args.updates):
        agent.update(from_storage(run.replay.sample()), optimizer)


def sample_round() -> None:
    for _ in range(args.updates):
        from_storage(run.replay.sample())


fns = {"update": update_round, "sample": sample_round, "acting": lambda: next(batches)}
rounds = harness.interleaved_rounds(fns, args.rounds, warmup=0)
collector.shutdown()
update, sample = (statistics.median(rounds[n]["wall"]) / args.updates for n in ("update", "sample"))
acting = statistics.median(args.acting_steps / t for t in rounds["acting"]["wall"])
record.add_timing("rounds", rounds, baseline="update", updates_per_round=args.updates)

updates_before, steps_before = run.counters.updates, run.counters.env_steps
run.timings = dict.fromkeys(run.timings, 0.0)
start, cpu_start = time.perf_counter(), time.process_time()
run.run()
loop_wall, loop_cpu = time.perf_counter() - start, time.process_time() - cpu_start
phases = run.timings
loop_time = loop_wall - phases["checkpoint"]
loop_updates = run.counters.updates - updates_before
loop_steps = run.counters.env_steps - steps_before

print(
    f"update (sample included): {update * 1e3:8.1f} ms  -> {1 / update:6.2f} updates/s   "
    f"(replay sample alone {sample * 1e3:.1f} ms)"
)
print(f"acting (collector + policy, no updates): {acting:8.1f} env steps/s  ({1e3 / acting:.2f} ms/step)")
print(
    f"full loop: {loop_steps} env steps, {loop_updates} updates in {loop_time:.1f} s -> "
    f"{loop_steps / loop_time:.2f} env steps/s, {loop_updates / loop_time:.2f} updates/s "
    f"(process CPU {loop_cpu:.1f} s of {loop_wall:.1f} s wall; final checkpoint {phases['checkpoint']:.2f} s)"
)
print("loop phases: " + ", ".join(f"{k} {v:.1f} s ({100 * v / loop_wall:.1f}%)" for k, v in phases.items()))
print(
    f"collection overhead: loop time / its update time = {loop_time / phases['update']:.3f}; "
    f"vs the pure update step (median above) = {loop_time / (loop_updates * update):.3f}"
)
record.add(
    "loop",
    {
        "updates_per_s": 1 / update,
        "acting_env_steps_per_s": acting,
        "loop_env_steps": loop_steps,
        "loop_updates": loop_updates,
        "loop_s": loop_time,
        "loop_cpu_s": loop_cpu,
        "phases_s": dict(phases),
        "overhead_vs_loop_updates": loop_time / phases["update"],
        "overhead_vs_update_step": loop_time / (loop_updates * update),
    },
)
record.write(args.json)
