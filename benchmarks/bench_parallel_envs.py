"""When do several envs pay off? Env steps/s of collection and of the full loop, 1 vs N envs, serial vs parallel.

    OMP_NUM_THREADS=1 python benchmarks/bench_parallel_envs.py [--task walker-walk] [--envs 1 2 4] [--pixels]

For each setting (1 env; ``num_envs`` = N with ``env_backend`` serial, i.e. TorchRL ``SerialEnv``
in this process, or parallel, ``ParallelEnv`` with one worker process per env), in one process:

- **collection**: TorchRL's ``Collector`` with the acting policy (batched over the envs), no
  updates: env steps/s over ``--acting-batches`` batches of ``50 x N`` steps after a warm-up batch (the
  largest divisor of the episode length up to 50 in place of 50: 40 for the ``test`` preset's episodes);
- **full loop** (unless ``--no-loop``): ``Training.run`` for one batch after the random prefill:
  collection, storing and the train-ratio updates (which do not depend on N: the schedule counts
  every env's steps).

Ratios are against the single env measured in the same run; ``--json OUT`` also writes them and the load
(``harness.py``). The settings run one after the other, not in rounds: each builds its own envs. ``--pixels``
measures collection only, on pixels (rendering is the env's main cost there). The quickest run:
``--envs 2 --backends serial --acting-batches 1 --no-loop``, with ``--preset test`` for micro models.
"""

from __future__ import annotations

import argparse
import tempfile
import time

import harness
import torch
from torchrl.collectors import Collector
from torchrl.envs import TransformedEnv
from torchrl.envs.utils import ExplorationType

from torchrl_dali.training.config import make_config
from torchrl_dali.training.loop import Training, build_agent, build_env, build_training_env

parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
parser.add_argument("--variant", default="dali-s-x")
parser.add_argument("--task", default="walker-walk")
parser.add_argument("--preset", default="cpu")
parser.add_argument("--envs", type=int, nargs="+", default=[2, 4], help="env counts to compare with 1 env")
parser.add_argument("--backends", nargs="+", default=["serial", "parallel"])
parser.add_argument("--acting-batches", type=int, default=3)
parser.add_argument("--loop-envs", type=int, nargs="+", default=[2], help="env counts of the full-loop measurement")
parser.add_argument("--no-loop", action="store_true")
parser.add_argument("--pixels", action="store_true", help="pixels, collection only")
parser.add_argument("--set", dest="overrides", action="append", default=[])
harness.add_json_argument(parser)
args = parser.parse_args()

_EPISODE = make_config(args.variant, args.task, preset=args.preset, overrides=args.overrides).episode_length
# env steps per env and batch: 50 for every task's 500-step episode, what divides shorter ones
PER_ENV = max(d for d in range(1, min(50, _EPISODE) + 1) if _EPISODE % d == 0)


def config(num_envs: int, backend: str, total_steps: int | None = None):
    overrides = [
        "logger=none",
        "progress=false",
        "eval_every=0",
        "checkpoint_every=0",
        f"num_envs={num_envs}",
        f"env_backend={backend}",
        f"frames_per_batch={PER_ENV * num_envs}",
        *args.overrides,
    ]
    cfg = make_config(
        args.variant,
        args.task,
        preset=args.preset,
        modality="pixels" if args.pixels else "featurized",
        overrides=overrides + [f"total_steps={num_envs * 1000 * 10}"],
    )
    if total_steps is not None:
        cfg.total_steps = total_steps
    return cfg


def acting_rate(num_envs: int, backend: str) -> float:
    cfg = config(num_envs, backend)
    torch.manual_seed(0)
    template = build_env(cfg)
    agent = build_agent(cfg, template)
    if num_envs == 1:
        env = agent.prime_env(template)
    else:
        template.close()
        primer = agent.primer()
        primer.expand_specs = True
        env = TransformedEnv(build_training_env(cfg), primer)
    collector = Collector(
        env,
        agent.policy,
        frames_per_batch=cfg.frames_per_batch,
        total_frames=-1,
        exploration_type=ExplorationType.RANDOM,
    )
    batches = iter(collector)
    next(batches)  # warm-up (worker start, first resets)
    start = time.perf_counter()
    for _ in range(args.acting_batches):
        next(batches)
    rate = args.acting_batches * cfg.frames_per_batch / (time.perf_counter() - start)
    collector.shutdown()  # (closes the env)
    return rate


def loop_rate(num_envs: int, backend: str) -> tuple[float, float]:
    cfg = config(num_envs, backend)
    run = Training(cfg, tempfile.mkdtemp(prefix="bench_parallel_envs_"))
    run.run(max_env_steps=cfg.prefill_steps)  # random prefill + the first update
    steps0, updates0 = run.counters.env_steps, run.counters.updates
    start = time.perf_counter()
    run.run(time_limit=0)  # one batch: collection, storing, its updates (no checkpoint mid-episode)
    wall = time.perf_counter() - start
    run.close()
    return (run.counters.env_steps - steps0) / wall, (run.counters.updates - updates0) / wall


def main() -> None:
    settings = [(1, "serial")] + [(n, b) for n in args.envs for b in args.backends]
    print(
        f"{args.variant} on {args.task} ({'pixels' if args.pixels else 'featurized'}), preset {args.preset}, "
        f"{PER_ENV} steps per env and batch, torch threads {torch.get_num_threads()}"
    )
    record = harness.Record("bench_parallel_envs.py", args)
    collection, loop = [], []
    print("collection (Collector + batched acting policy, no updates):")
    base = None
    for n, backend in settings:
        rate = acting_rate(n, backend)
        base = base or rate
        label = "1 env" if n == 1 else f"{n} envs {backend}"
        print(f"  {label:<18} {rate:8.1f} env steps/s   ratio vs 1 env {rate / base:5.2f}", flush=True)
        collection.append({"envs": n, "backend": backend, "env_steps_per_s": rate, "ratio_vs_1_env": rate / base})
    record.add("collection", collection)

    if not (args.no_loop or args.pixels):
        print("full loop (Training.run, one batch after the prefill, with its train-ratio updates):")
        base = None
        for n, backend in [(1, "serial")] + [(n, b) for n in args.loop_envs for b in args.backends]:
            steps, updates = loop_rate(n, backend)
            base = base or steps
            label = "1 env" if n == 1 else f"{n} envs {backend}"
            print(
                f"  {label:<18} {steps:8.2f} env steps/s  {updates:6.2f} updates/s   "
                f"ratio vs 1 env {steps / base:5.2f}",
                flush=True,
            )
            loop.append({"envs": n, "backend": backend, "env_steps_per_s": steps, "updates_per_s": updates})
        record.add("full loop", loop)
    record.write(args.json)


if __name__ == "__main__":  # (ParallelEnv workers are spawned: they import this module)
    main()
