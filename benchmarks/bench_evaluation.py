"""Zero-shot evaluation throughput: episodes/s over an evaluation grid, serial env vs ``ParallelEnv``.

The zero-shot protocol runs every context of the 84-context grid for 50
episodes per seed and variant: 4,200 full episodes (500 agent steps each with
action repeat 2) per trained agent and modality. This script measures how fast
that goes for one policy:

- ``serial``: one ``make_env(task, contexts=<the contexts>, order="sequential")``
  rolled out with ``break_when_any_done=False`` (the env resets itself; every
  episode has the same length, so episode ``i`` runs context ``i``);
- ``parallel-N``: ``ParallelEnv`` with ``N`` workers, the contexts split into
  ``N`` contiguous shards (worker ``w`` runs shard ``w`` sequentially, seed
  ``seed + w``); the policy acts on the ``[N]`` batch once per step.

Each case is timed in ``--repeats`` rounds, interleaved (``harness.py``; ``--json OUT`` also writes
every round, the medians and the load), after a warm-up
episode; the table gives the median episodes/s, agent steps/s and the speed-up
over serial, plus the ``ParallelEnv`` start-up time (process spawn, paid once
per evaluation). Each case also checks that every requested context was run
exactly ``--episodes`` times, and every episode becomes a row of the results
table (:func:`torchrl_dali.evaluation.statistics.scores.result_row`; ``--out`` writes them
to a :class:`~torchrl_dali.evaluation.statistics.scores.ResultsLog`).

Policies: ``random`` (uniform actions: env cost only) and ``untrained`` (an
untrained agent of ``--variant``, ``size="tiny"`` by default: env + network
cost, the shape of a real evaluation). ``load_policy`` is the place to plug a
trained checkpoint in once the training side's checkpoint format exists.

``--pool N [N ...]`` instead times :func:`torchrl_dali.evaluation.rollouts.grid_evaluation.evaluate_runs`
(what ``examples/evaluate.py`` runs: one env per context, per-episode seeds, rows appended to a
resumable log) serially and with a process pool of ``N`` workers, on the same contexts and
episodes, for the random policy or a trained run (``--run PATH``); the pool's time includes its
start-up (spawned workers import torch and load the run). It checks the pool wrote the serial
rows and prints the ratio.

``--batched`` times the episode runner every evaluation uses
(:func:`torchrl_dali.envs.episodes.run_batched_episodes`: ``--envs`` envs stepped together,
one batched policy call per step) against the former serial path
(``reference_episodes`` of ``tests/reference_episodes.py``: one env per context, one
episode at a time, a batch-1 policy), in the same run, for each ``--tasks`` x ``--modalities``,
env creation included in both. It also times raw ``DMControlEnv`` stepping at the same action
repeat (random actions, featurized: the stretch goal's yardstick), counts the rows that equal
the serial path's bit for bit, and extrapolates the full 84 x 50 protocol of one run (and of
the random policy the normalisation needs)::

    OMP_NUM_THREADS=1 python benchmarks/bench_evaluation.py --batched --policy untrained --contexts 16 \
        --episodes 2 --max-steps 250 --tasks walker-walk ball_in_cup-catch --modalities featurized

Run (about a minute on 2 shared cores with the defaults)::

    OMP_NUM_THREADS=1 python benchmarks/bench_evaluation.py
    OMP_NUM_THREADS=1 python benchmarks/bench_evaluation.py --policy untrained --variant dali-s --workers 2 4
    OMP_NUM_THREADS=1 python benchmarks/bench_evaluation.py --pool 2 --contexts 8 --episodes 2 --max-steps 100
"""

from __future__ import annotations

import argparse
import functools
import os
import statistics
import sys
import time
from pathlib import Path

import torchrl_dali.envs  # noqa: F401  (sets MUJOCO_GL before dm_control loads)

# isort: split
import harness
import numpy as np
import torch
from torchrl.envs import ParallelEnv, StepCounter, TransformedEnv
from torchrl.envs.utils import ExplorationType, set_exploration_type
from torchrl.modules import RandomPolicy

from torchrl_dali.envs import DMC_CONTROL_STEPS, ContextSet, make_env
from torchrl_dali.evaluation.statistics.scores import ResultsLog, result_row


def pick_contexts(task: str, count: int) -> ContextSet:
    """``count`` contexts spread evenly over the evaluation grid (all 84 with ``count >= 84``)."""
    grid = ContextSet.evaluation_grid(task)
    picks = np.unique(np.linspace(0, len(grid) - 1, min(count, len(grid))).round().astype(int))
    return ContextSet(task, [grid[int(i)] for i in picks])


def _key(context) -> tuple:
    return tuple(round(float(v), 4) for v in context.values())  # grid values have <= 4 decimals; envs give float32


def grid_index(task: str) -> dict[tuple, int]:
    grid = ContextSet.evaluation_grid(task)
    return {_key(c): i for i, c in enumerate(grid)}


def build_env(task, modality, contexts, seed, action_repeat, max_steps):
    env = make_env(
        task, modality=modality, contexts=contexts, order="sequential", seed=seed, action_repeat=action_repeat
    )
    if max_steps is not None:
        for transform in env.transform:
            if isinstance(transform, StepCounter):
                transform.max_steps = max_steps
    return env


def load_policy(args, env):
    """``(policy, primer)`` acting on ``env`` (single or batched). Extend here for trained checkpoints."""
    if args.policy == "random":
        return RandomPolicy(env.action_spec), None
    if args.policy == "untrained":
        from torchrl_dali.agent import make_agent

        agent = make_agent(args.variant, env, size=args.size, window=args.window)
        return agent.policy, agent.primer()
    raise ValueError(f"unknown policy {args.policy!r}; allowed: random, untrained (checkpoints: extend load_policy)")


class Case:
    """One way of running the evaluation: builds its env once, runs all episodes on each call."""

    def __init__(self, name, args, contexts: ContextSet, workers: int):
        self.name, self.args, self.contexts, self.workers = name, args, contexts, workers
        self.episode_steps = args.max_steps or DMC_CONTROL_STEPS // args.action_repeat
        reps = [c for c in contexts for _ in range(args.episodes)]
        start = time.perf_counter()
        if workers == 0:
            self.env = build_env(
                args.task, args.modality, ContextSet(args.task, reps), args.seed, args.action_repeat, args.max_steps
            )
            self.rounds = len(reps)
        else:
            if len(reps) % workers:
                raise ValueError(f"{len(reps)} episodes do not split evenly over {workers} workers")
            per = len(reps) // workers
            shards = [ContextSet(args.task, reps[w * per : (w + 1) * per]) for w in range(workers)]
            factories = [
                functools.partial(
                    build_env, args.task, args.modality, shard, args.seed + w, args.action_repeat, args.max_steps
                )
                for w, shard in enumerate(shards)
            ]
            # one thread in the main process: it only batches the workers' outputs and runs the policy
            self.env = ParallelEnv(workers, factories, num_threads=args.main_threads)
            self.rounds = per
        self.policy, primer = load_policy(args, self.env)
        if primer is not None:
            self.env = TransformedEnv(self.env, primer)
        self.env.reset()
        self.startup = time.perf_counter() - start
        self.rows: list[dict] = []

    def run(self, record: bool = False) -> None:
        with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
            td = self.env.rollout(
                self.rounds * self.episode_steps, self.policy, break_when_any_done=False, auto_reset=True
            )
        if record:
            self.rows = self.episode_rows(td)

    def episode_rows(self, td) -> list[dict]:
        args, names = self.args, self.contexts.names
        index, grid = grid_index(args.task), ContextSet.evaluation_grid(args.task)
        done = td["next", "done"].squeeze(-1)
        if done.dim() == 1:
            done, td = done[None], td[None]
        rows, seen = [], {}
        for w in range(done.shape[0]):
            for t in done[w].nonzero().squeeze(-1).tolist():
                i = index[_key({n: td[w, t]["context", n] for n in names})]
                seen[i] = seen.get(i, -1) + 1  # the episode's index under its context
                rows.append(
                    result_row(
                        variant=args.policy if args.policy == "random" else args.variant,
                        seed=args.seed,
                        task=args.task,
                        modality=args.modality,
                        context=grid[i],
                        context_index=i,  # the grid's exact values
                        episode=seen[i],
                        episode_return=float(td[w, t]["next", "episode_reward"]),
                        case=self.name,
                    )
                )
        return rows

    def close(self):
        self.env.close()


def bench_pool(args) -> None:
    """Serial vs process-pool ``evaluate_runs`` on the same plan; prints episodes/s and the ratio."""
    import tempfile

    from torchrl_dali.evaluation.rollouts.grid_evaluation import evaluate_runs

    contexts = pick_contexts(args.task, args.contexts)
    runs = [args.run] if args.run else []
    kwargs = dict(
        task=args.task,
        contexts=contexts,
        episodes=args.episodes,
        max_episode_steps=args.max_steps,
        action_repeat=args.action_repeat,
        random_policy=not runs,
    )
    times, tables = {}, {}
    for workers in [1, *args.pool]:
        with tempfile.TemporaryDirectory() as out:
            start = time.perf_counter()
            result = evaluate_runs(runs, out, workers=workers, **kwargs)
            times[workers] = time.perf_counter() - start
            tables[workers] = result.table.sort_values(["variant", "context_index", "episode"])["return"].tolist()
    episodes = len(tables[1])
    steps = episodes * (args.max_steps or DMC_CONTROL_STEPS // args.action_repeat)
    print(
        f"evaluate_runs throughput: {args.task}, {'run ' + args.run if runs else 'random policy'}, "
        f"{len(contexts)} contexts x {args.episodes} episodes of {steps // episodes} agent steps, "
        f"{os.cpu_count()} CPUs"
    )
    print(f"{'workers':<8} {'s total':>8} {'episodes/s':>11} {'steps/s':>9} {'vs serial':>10}  same rows")
    for workers, t in times.items():
        same = tables[workers] == tables[1]
        print(f"{workers:<8} {t:>8.2f} {episodes / t:>11.2f} {steps / t:>9.0f} {times[1] / t:>9.2f}x  {same}")


def bench_batched(args) -> None:
    """Batched runner vs the former serial path (and raw DMControlEnv), per task, modality and ``--envs``."""
    from torchrl.envs.libs.dm_control import DMControlEnv

    from torchrl_dali.envs.episodes import EpisodeJob, episode_steps, run_batched_episodes

    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))  # the former loop
    from reference_episodes import reference_episodes

    torch.set_num_threads(args.main_threads)
    per_episode = episode_steps(args.action_repeat, args.max_steps)
    full_episode = episode_steps(args.action_repeat, None)
    protocol_steps = 84 * 50 * full_episode
    agent = "" if args.policy == "random" else f" ({args.variant}, {args.size}, K={args.window})"
    print(
        f"batched evaluation: policy {args.policy}{agent}, {args.contexts} contexts x {args.episodes} episodes of "
        f"{per_episode} agent steps, action repeat {args.action_repeat}, torch threads "
        f"{torch.get_num_threads()}, load average {os.getloadavg()[0]:.1f} on {os.cpu_count()} CPUs"
    )
    print(
        f"{'task':<18} {'modality':<10} {'envs':>4} {'serial steps/s':>14} {'batched steps/s':>15} {'speed-up':>8} "
        f"{'DMControlEnv':>12} {'vs raw':>7} {'same rows':>9}  full 84x50 protocol"
    )
    serial_env_rates, floors = [], []
    for task in args.tasks:
        contexts = pick_contexts(task, args.contexts)
        indices = [grid_index(task)[_key(c)] for c in contexts]
        jobs = [EpisodeJob(i, dict(c), e) for i, c in zip(indices, contexts, strict=True) for e in range(args.episodes)]
        steps = len(jobs) * per_episode
        kwargs = dict(action_repeat=args.action_repeat, max_episode_steps=args.max_steps, seed=args.seed)
        for modality in args.modalities:
            env = make_env(task, modality=modality, action_repeat=args.action_repeat)
            args.modality = modality
            policy, primer = load_policy(args, env)
            env.close()
            start = time.perf_counter()
            serial = {}
            for job in jobs:
                episode = reference_episodes(
                    policy,
                    task=task,
                    modality=modality,
                    context=job.context,
                    context_index=job.context_index,
                    episodes=[job.episode],
                    primer=primer,
                    **kwargs,
                )
                serial[job] = dict(episode)[job.episode]
            serial_rate = steps / (time.perf_counter() - start)
            raw_rate = None
            if modality == "featurized":
                domain, name = task.split("-")
                dm = DMControlEnv(domain, name, frame_skip=args.action_repeat)
                dm.set_seed(args.seed)
                dm.rollout(10, break_when_any_done=False)
                start = time.perf_counter()
                dm.rollout(4 * full_episode, break_when_any_done=False)
                raw_rate = 4 * full_episode / (time.perf_counter() - start)
                dm.close()
                serial_env_rates.append((task, serial_env_rate(task, args)))
                for indexed in (False, True):
                    rate = dm_control_rate(task, args.action_repeat, args.seed, 4 * full_episode, indexed=indexed)
                    floors.append((task, indexed, rate))
            for num_envs in args.envs:
                # the protocol's thousands of episodes pay the envs' creation once: it is timed apart
                created = creation_time(task, modality, min(num_envs, len(jobs)), args.action_repeat)
                start = time.perf_counter()
                runs = run_batched_episodes(
                    policy, jobs, task=task, modality=modality, primer=primer, num_envs=num_envs, **kwargs
                )
                batched = dict(runs)
                elapsed = time.perf_counter() - start
                rate = steps / elapsed
                same = sum(batched[j] == serial[j] for j in jobs)
                protocol = created + protocol_steps * (elapsed - created) / steps
                text = f"{protocol / 60:.1f} min"
                raw = " " * 20 if raw_rate is None else f"{raw_rate:>12.0f} {raw_rate / rate:>6.2f}x"
                if modality == "featurized" and args.policy != "random":  # the normalisation's random policy
                    start = time.perf_counter()
                    list(run_batched_episodes("random", jobs, task=task, num_envs=num_envs, **kwargs))
                    elapsed = time.perf_counter() - start
                    both = protocol + created + protocol_steps * (elapsed - created) / steps
                    text += f" (+ random policy: {both / 60:.1f} min)"
                print(
                    f"{task:<18} {modality:<10} {num_envs:>4} {serial_rate:>14.0f} {rate:>15.0f} "
                    f"{rate / serial_rate:>7.2f}x {raw} {same:>4}/{len(jobs):<4}  {text}"
                )
    for task, (serial_env, single) in serial_env_rates:
        print(
            f"why not SerialEnv: {task}, random actions, env steps/s of a SerialEnv of {args.envs[0]} make_env envs "
            f"{serial_env:.0f}, of one make_env env {single:.0f} (raw DMControlEnv above)"
        )
    for task, indexed, rate in floors:
        print(
            f"floor: {task}, {FLOOR_CASES[indexed]} {rate:.0f} agent steps/s: the 84x50 protocol takes at least "
            f"{protocol_steps / rate / 60:.1f} min"
        )
    print(
        "(batched steps/s include creating the envs; the protocol column counts their creation once, "
        "timed apart, and the rest at the measured per-step rate)"
    )


def creation_time(task: str, modality: str, num_envs: int, action_repeat: int) -> float:
    """Seconds to build ``num_envs`` make_env envs and take their first reset, as the batched runner does."""
    start = time.perf_counter()
    envs = [make_env(task, modality=modality, action_repeat=action_repeat, seed=0) for _ in range(num_envs)]
    for env in envs:
        env.reset()
    elapsed = time.perf_counter() - start
    for env in envs:
        env.close()
    return elapsed


FLOOR_CASES = {
    False: "dm_control's own env.step alone (no TorchRL, no policy, random actions)",
    True: "the same with make_env's indexed accessors (envs.indexed_physics)",
}


def dm_control_rate(task: str, action_repeat: int, seed: int, steps: int, indexed: bool = False) -> float:
    """Agent steps/s of ``dm_control.suite`` itself: ``action_repeat`` ``env.step`` calls per agent step.

    ``indexed``: with the accessors :func:`~torchrl_dali.envs.indexed_physics.index_physics` binds (make_env's).
    """
    from dm_control import suite

    from torchrl_dali.envs.indexed_physics import index_physics

    domain, name = task.split("-")
    env = suite.load(domain, name, task_kwargs={"random": seed})
    if indexed:
        index_physics(env.physics, domain)
    spec = env.action_spec()
    rng = np.random.default_rng(seed)
    actions = rng.uniform(spec.minimum, spec.maximum, size=(steps, *spec.shape))
    env.reset()
    start = time.perf_counter()
    for action in actions:
        for _ in range(action_repeat):
            if env.step(action).last():
                env.reset()
    return steps / (time.perf_counter() - start)


def serial_env_rate(task: str, args, batch_steps: int = 40) -> tuple[float, float]:
    """Env steps/s of ``SerialEnv(args.envs[0], make_env)`` and of one ``make_env`` env, random actions."""
    from torchrl.envs import SerialEnv

    make = functools.partial(make_env, task, action_repeat=args.action_repeat, seed=args.seed)
    rates = []
    for env, n in ((SerialEnv(args.envs[0], make), args.envs[0]), (make(), 1)):
        env.rollout(2, break_when_any_done=False)
        start = time.perf_counter()
        env.rollout(batch_steps, break_when_any_done=False)
        rates.append(batch_steps * n / (time.perf_counter() - start))
        env.close()
    return rates[0], rates[1]


def main():
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--task", default="walker-walk")
    parser.add_argument("--modality", default="featurized", choices=["featurized", "pixels"])
    parser.add_argument("--contexts", type=int, default=4, help="contexts spread over the grid (84: all)")
    parser.add_argument("--episodes", type=int, default=1, help="episodes per context")
    parser.add_argument("--workers", type=int, nargs="+", default=[2], help="ParallelEnv sizes to compare")
    parser.add_argument("--max-steps", type=int, default=None, help="truncate episodes (default: full, 500)")
    parser.add_argument("--action-repeat", type=int, default=2)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--policy", default="random", choices=["random", "untrained"])
    parser.add_argument("--variant", default="dali-s")
    parser.add_argument("--size", default="tiny")
    parser.add_argument("--window", type=int, default=64)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--main-threads", type=int, default=1, help="torch threads of the ParallelEnv main process")
    parser.add_argument("--out", default=None, help="write the episodes of the last round to this .jsonl log")
    parser.add_argument("--pool", type=int, nargs="+", default=None, help="time evaluate_runs with N workers")
    parser.add_argument("--run", default=None, help="--pool: a trained run directory (default: random policy)")
    parser.add_argument("--batched", action="store_true", help="batched runner vs the former serial path")
    parser.add_argument(
        "--envs", type=int, nargs="+", default=[16], help="--batched: envs stepped together (several: one row each)"
    )
    parser.add_argument("--tasks", nargs="+", default=["walker-walk"], help="--batched: tasks")
    parser.add_argument("--modalities", nargs="+", default=["featurized"], help="--batched: modalities")
    parser.add_argument("--floor", action="store_true", help="only dm_control's own env.step rate of --tasks")
    harness.add_json_argument(parser)
    args = parser.parse_args()
    if args.json and (args.floor or args.batched or args.pool):
        parser.error(
            "--json records the default serial / ParallelEnv comparison only, not --floor, --batched or --pool"
        )
    if args.floor:
        from torchrl_dali.envs.episodes import episode_steps

        full_episode = episode_steps(args.action_repeat, None)
        for task in args.tasks:
            for indexed in (False, True):
                rate = dm_control_rate(task, args.action_repeat, args.seed, 4 * full_episode, indexed=indexed)
                print(
                    f"floor: {task}, {FLOOR_CASES[indexed]} {rate:.0f} agent steps/s: the 84x50 protocol takes "
                    f"at least {84 * 50 * full_episode / rate / 60:.1f} min (load average {os.getloadavg()[0]:.1f})"
                )
        return
    if args.batched:
        bench_batched(args)
        return
    if args.pool:
        bench_pool(args)
        return

    contexts = pick_contexts(args.task, args.contexts)
    cases = [Case("serial", args, contexts, 0)] + [Case(f"parallel-{w}", args, contexts, w) for w in args.workers]
    for case in cases:  # warm-up: one full pass, and the rows checked
        case.run(record=True)
        counts = {}
        for row in case.rows:
            counts[row["context_index"]] = counts.get(row["context_index"], 0) + 1
        expected = {grid_index(args.task)[_key(c)]: args.episodes for c in contexts}
        if counts != expected:
            raise RuntimeError(f"{case.name}: episodes per context {counts}, expected {expected}")
    fns = {case.name: (lambda case=case: case.run(record=case is cases[0] and args.out is not None)) for case in cases}
    rounds = harness.interleaved_rounds(fns, args.repeats, warmup=0)  # the warm-up pass is above
    times = {name: clocks["wall"] for name, clocks in rounds.items()}

    episodes = len(contexts) * args.episodes
    steps = episodes * cases[0].episode_steps
    print(
        f"zero-shot evaluation throughput: {args.task} ({args.modality}), policy {args.policy}"
        f"{'' if args.policy == 'random' else f' ({args.variant}, {args.size})'}, {len(contexts)} contexts x "
        f"{args.episodes} episodes of {cases[0].episode_steps} agent steps, torch threads "
        f"{torch.get_num_threads()}, median of {args.repeats}"
    )
    print(f"{'case':<12} {'start-up s':>10} {'s / pass':>9} {'episodes/s':>11} {'steps/s':>9} {'speed-up':>9}")
    serial = statistics.median(times["serial"])
    for case in cases:
        t = statistics.median(times[case.name])
        print(
            f"{case.name:<12} {case.startup:>10.2f} {t:>9.2f} {episodes / t:>11.2f} {steps / t:>9.0f} "
            f"{serial / t:>8.2f}x"
        )
    best = steps / min(statistics.median(v) for v in times.values())
    full = 84 * 50 * (DMC_CONTROL_STEPS // args.action_repeat) / best
    print(
        f"the full protocol (84 contexts x 50 full episodes) at the best steps/s: {full / 60:.0f} min per agent, "
        f"seed and modality"
    )
    record = harness.Record("bench_evaluation.py", args)
    record.add_timing("passes", rounds, baseline="serial", episodes=episodes, agent_steps=steps)
    record.add("startup_s", {case.name: case.startup for case in cases})
    record.write(args.json)
    if args.out:
        ResultsLog(args.out).append(cases[0].rows)
        print(f"wrote {len(cases[0].rows)} rows to {args.out}")
    for case in cases:
        case.close()


if __name__ == "__main__":
    main()
