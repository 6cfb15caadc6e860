"""Zero-shot evaluation of trained runs over a context grid: resumable, optionally over a process pool.

Everything is validated before any episode; rows are appended as episodes finish, and episode ``e`` under
context ``i`` runs from seed ``episode_seed(seed, i, e)``, so neither an interruption, ``envs`` nor a pool
changes a row (docs/evaluation.md, "Evaluating trained runs").
"""

from __future__ import annotations

import collections
import csv
import dataclasses
import json
import multiprocessing
import os
from collections.abc import Callable, Iterable, Mapping, Sequence
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch

from torchrl_dali._optional import require
from torchrl_dali.envs import ContextSet
from torchrl_dali.envs.contexts import CONTEXT_SET_NAMES, REGIMES
from torchrl_dali.envs.episodes import DEFAULT_NUM_ENVS, EpisodeJob, run_batched_episodes
from torchrl_dali.evaluation.rollouts.runs import LoadedRun, RunLoadError, load_run, weights_digest
from torchrl_dali.evaluation.statistics.scores import RANDOM_VARIANT, ResultsLog, grid_index, result_row
from torchrl_dali.provenance import append_provenance
from torchrl_dali.training.run_lock import RunLock

__all__ = ["EvaluationPlan", "EvaluationResult", "load_contexts", "context_indices_of", "evaluate_runs"]

LOG_FILE, PLAN_FILE, RUNS_FILE = "results.jsonl", "plan.json", "runs.json"
_KEY = ("variant", "seed", "modality", "context_index", "episode")


def load_contexts(task: str, spec: str | os.PathLike | ContextSet | Iterable[Mapping[str, float]] | None) -> ContextSet:
    """The contexts to evaluate: a :class:`ContextSet`, a list of (partial) contexts, a set name (``"evaluation"``,
    the 84-context grid, by default; ``"quick"``: 2 per regime) or a ``.json`` (a list of ``{feature: value}``) /
    ``.csv`` (one column per feature) file; bad ones raise a ``ValueError`` naming the file and the value.
    """
    if spec is None:
        return ContextSet.evaluation_grid(task)
    if isinstance(spec, ContextSet):
        if spec.task != task:
            raise ValueError(f"the contexts are for task {spec.task!r}, the evaluation for {task!r}")
        return spec
    if isinstance(spec, str) and spec == "quick":
        from torchrl_dali.evaluation.rollouts.zero_shot import select_contexts

        return select_contexts(task, 2, REGIMES)
    if isinstance(spec, str) and spec in CONTEXT_SET_NAMES:
        return ContextSet.from_name(task, spec)
    if isinstance(spec, (str, os.PathLike)):
        path = Path(spec)
        if not path.is_file():
            raise ValueError(
                f"contexts {str(spec)!r}: neither a context set name ({list(CONTEXT_SET_NAMES) + ['quick']}) "
                f"nor an existing .json / .csv file"
            )
        try:
            if path.suffix == ".json":
                data = json.loads(path.read_text())
                data = data.get("contexts", data) if isinstance(data, dict) else data
            elif path.suffix == ".csv":
                with path.open() as f:
                    data = [{k: float(v) for k, v in row.items() if v not in ("", None)} for row in csv.DictReader(f)]
            else:
                raise ValueError(f"unknown file type {path.suffix!r}; use .json or .csv")
            if not isinstance(data, list) or not all(isinstance(c, dict) for c in data):
                raise ValueError("expected a list of {feature: value} objects")
            return ContextSet(task, data)
        except (ValueError, json.JSONDecodeError) as error:
            raise ValueError(f"{path}: bad context grid: {error}") from None
    return ContextSet(task, spec)  # it says what it expects of a non-list


@dataclass(frozen=True)
class EvaluationPlan:
    """What one evaluation runs (saved as ``plan.json``; a resumed evaluation must have the same plan)."""

    task: str
    contexts: tuple[dict[str, float], ...]
    context_indices: tuple[int, ...]
    episodes: int
    max_episode_steps: int | None
    action_repeat: int
    seed: int

    #: fields that may differ when an evaluation is resumed
    RESUMABLE = ("episodes",)

    def to_dict(self) -> dict[str, Any]:
        plan = dataclasses.asdict(self)
        return {**plan, "contexts": [dict(c) for c in self.contexts], "context_indices": list(self.context_indices)}

    def check_resume(self, path: Path) -> None:
        """Raises if ``path`` (a saved plan) describes another evaluation."""
        try:
            saved = json.loads(path.read_text())
        except (OSError, json.JSONDecodeError) as error:
            raise ValueError(f"{path}: unreadable evaluation plan ({error}); remove it or use another --out") from None
        mine = self.to_dict()
        differ = {k: (saved.get(k), v) for k, v in mine.items() if k not in self.RESUMABLE and saved.get(k) != v}
        if differ:
            shown = {
                k: (s if k != "contexts" else f"{len(s or [])} contexts", m if k != "contexts" else f"{len(m)}")
                for k, (s, m) in differ.items()
            }
            raise ValueError(
                f"{path} holds an evaluation with another plan (saved, asked): {shown}; pass another output "
                f"folder, or the same settings to resume it"
            )


@dataclass
class EvaluationResult:
    """The outcome of :func:`evaluate_runs`.

    Attributes:
        table: every row of the log, normalised when random rows exist (a DataFrame).
        log: the :class:`ResultsLog`.
        plan: the :class:`EvaluationPlan`.
        ran: episodes run by this call (0: everything was already there).
        files: ``{"jsonl", "csv", "json", "plan"}`` paths (see :func:`evaluate_runs`' example).
    """

    table: Any
    log: ResultsLog
    plan: EvaluationPlan
    ran: int
    files: dict[str, Path]


@dataclass(frozen=True)
class _Source:
    label: str
    seed: int
    modality: str
    path: str | None  # None: the random policy


@dataclass(frozen=True)
class _Job:
    source: _Source
    # (context_index, context items, episode): plain tuples cross the process pool
    episodes: tuple[tuple[int, tuple[tuple[str, float], ...], int], ...]


_WORKER_RUNS: dict[str, LoadedRun] = {}


def _policy_of(source: _Source, runs: Mapping[str, LoadedRun]):
    if source.path is None:
        return RANDOM_VARIANT, None
    run = runs.get(source.path)
    if run is None:
        run = runs[source.path] = load_run(source.path, modality=source.modality)
    return run.agent.policy, run.agent.primer()


def _job_returns(job: _Job, plan: EvaluationPlan, runs: Mapping[str, LoadedRun], num_envs: int):
    policy, primer = _policy_of(job.source, runs)
    episodes = [EpisodeJob(index, dict(items), episode) for index, items, episode in job.episodes]
    env = dict(task=plan.task, modality=job.source.modality, action_repeat=plan.action_repeat, seed=plan.seed)
    steps = plan.max_episode_steps
    for episode, value in run_batched_episodes(
        policy, episodes, max_episode_steps=steps, primer=primer, num_envs=num_envs, **env
    ):
        yield (episode.context_index, tuple(episode.context.items()), episode.episode), value


def _init_worker() -> None:
    torch.set_num_threads(1)


def _run_job_in_worker(args) -> tuple[_Job, list[tuple[tuple, float]]]:
    job, plan, num_envs = args
    return job, list(_job_returns(job, plan, _WORKER_RUNS, num_envs))


def _rows(source: _Source, plan: EvaluationPlan, returns) -> list[dict]:
    common = dict(variant=source.label, seed=source.seed, task=plan.task, modality=source.modality)
    return [
        result_row(context=dict(items), context_index=index, episode=episode, episode_return=value, **common)
        for (index, items, episode), value in returns
    ]


def context_indices_of(task: str, contexts: ContextSet) -> tuple[int, ...]:
    """Grid indices when every context is on the evaluation grid (heat-maps, pooling), else positions."""
    try:
        return tuple(grid_index(task, c) for c in contexts)
    except ValueError:
        return tuple(range(len(contexts)))


def _common(runs: Sequence[LoadedRun], name: str, given):
    values = {getattr(r.config, name) for r in runs}
    if given is not None:
        return given
    if len(values) > 1:
        by_run = {str(r.path): getattr(r.config, name) for r in runs}
        raise ValueError(f"the runs differ in {name} {by_run}: pass {name} to evaluate them alike")
    return values.pop() if values else None


def _keys(loaded: Sequence[LoadedRun]) -> list[str]:
    return [f"{run.label} seed {run.seed} ({run.modality})" for run in loaded]


def _run_identities(path: Path, loaded: Sequence[LoadedRun], paths: Sequence[str]) -> dict[str, dict[str, Any]]:
    """``runs.json``'s entries with the given runs added; raises if one of them is another agent than recorded."""
    saved: dict[str, dict[str, Any]] = {}
    if path.exists():
        try:
            saved = json.loads(path.read_text())
        except (OSError, json.JSONDecodeError) as error:
            raise ValueError(f"{path}: unreadable run record ({error}); remove it or use another --out") from None
        if not isinstance(saved, dict):
            raise ValueError(f"{path}: not a run record (a JSON object), got {type(saved).__name__}")
    identities, clashes = dict(saved), []
    for run, where, key in zip(loaded, paths, _keys(loaded), strict=True):
        entry = {"path": where, "weights": weights_digest(run.agent), "env_steps": run.env_steps}
        known = saved.get(key)
        if known is not None and known.get("weights") != entry["weights"]:
            clashes.append(
                f"{key}: {where} has weights {entry['weights']} ({entry['env_steps']} env steps), the recorded "
                f"{known.get('path')} had {known.get('weights')} ({known.get('env_steps')} env steps)"
            )
        identities[key] = entry
    if clashes:
        raise ValueError(
            f"{path} records other agents under these labels, whose rows the results would mix with the new ones: "
            + "; ".join(clashes)
            + ". Pass another output folder, or give the run another label (label=path)"
        )
    return identities


def evaluate_runs(
    runs: Sequence[LoadedRun | str | os.PathLike | tuple[str, str | os.PathLike]],
    out_dir: str | os.PathLike,
    *,
    task: str | None = None,
    modality: str | None = None,
    contexts=None,
    episodes: int = 50,
    max_episode_steps: int | None | str = "run",
    action_repeat: int | None = None,
    seed: int = 0,
    random_policy: bool = True,
    workers: int = 1,
    chunk: int | None = None,
    envs: int = DEFAULT_NUM_ENVS,
    reference=1000.0,
    progress: Callable[[str], None] | None = None,
) -> EvaluationResult:
    """Evaluates runs (and the random policy) on a context grid, resumably.

    Args:
        runs: run directories / checkpoints, ``(label, path)`` pairs, or loaded runs.
        out_dir: the output folder (an existing evaluation there is resumed).
        task, modality: the task (default: the runs'; required without runs); only runs of ``modality``.
        contexts: see :func:`load_contexts` (default: the task's 84-context evaluation grid).
        episodes: episodes per context (reference protocol: 50).
        max_episode_steps: ``"run"`` (the runs' common training setting), ``None`` (full episodes) or a number.
        action_repeat, seed: default the runs' (2); the evaluation seed.
        random_policy: also evaluate the uniform-random policy (needed to normalise).
        workers, chunk, envs: processes (1: this one), episodes per pool job (default ``4 * envs``), envs each
            process steps together.
        reference: the normalisation's reference return(s) (see ``normalize_scores``).
        progress: called with a line of text after each context of each run.

    Raises:
        RunLoadError, ValueError: a bad run, context or count, two runs with the same label and seed, or an
            output folder of another plan or another agent under a run's label; all before any episode.
        RunLockedError: another process is evaluating into ``out_dir``.

    Examples:
        >>> import tempfile
        >>> from torchrl_dali.envs import ContextSet
        >>> from torchrl_dali.evaluation import evaluate_runs
        >>> from torchrl_dali.testing import trained_run
        >>> out, contexts = tempfile.mkdtemp(), ContextSet("ball_in_cup-catch", [{}, {"gravity": 2.45}])
        >>> result = evaluate_runs([trained_run()], out, contexts=contexts, episodes=2, max_episode_steps=10)
        >>> result.ran, len(result.table), "normalized_score" in result.table
        (8, 8, True)
        >>> evaluate_runs([trained_run()], out, contexts=contexts, episodes=2, max_episode_steps=10).ran  # resumed
        0
    """
    from torchrl_dali.evaluation.statistics.scores import normalize_scores, write_results

    require("pandas")  # the results table, needed at the end: fail before the episodes
    for name, value in (("episodes", episodes), ("workers", workers), ("chunk", chunk), ("envs", envs)):
        if (name != "chunk" or value is not None) and (
            isinstance(value, bool) or not isinstance(value, int) or value < 1
        ):
            raise ValueError(f"{name} must be {'None or ' * (name == 'chunk')}a positive integer, got {value!r}")
    loaded, paths = [], []
    for item in runs:
        label = None
        if isinstance(item, tuple):
            label, item = item
        if isinstance(item, LoadedRun):
            run = item if label is None else LoadedRun(item.path, item.state_path, item.config, item.agent, label)
            paths.append(str(item.state_path))
        else:
            run = load_run(item, task=task, modality=modality, label=label)
            paths.append(str(item))
        if task is not None and run.task != task:
            raise RunLoadError(f"{run.state_path}: the run was trained on task {run.task!r}, not {task!r}")
        if modality is not None and run.modality != modality:
            raise RunLoadError(f"{run.state_path}: the run was trained on modality {run.modality!r}, not {modality!r}")
        loaded.append(run)
    tasks = {r.task for r in loaded}
    if len(tasks) > 1:
        raise ValueError(f"the runs are of several tasks {sorted(tasks)}: evaluate one task at a time")
    task = task or (tasks.pop() if tasks else None)
    if task is None:
        raise ValueError("no runs given: pass task=... (to evaluate the random policy only)")
    seen: dict[tuple, str] = {}
    for run, path in zip(loaded, paths, strict=True):
        key = (run.label, run.seed, run.modality)
        if key in seen:
            raise ValueError(
                f"{seen[key]} and {path} are both {run.label!r} seed {run.seed} ({run.modality}): give them "
                f"different labels (label=path)"
            )
        if run.label == RANDOM_VARIANT:
            raise ValueError(f"{path}: the label {RANDOM_VARIANT!r} is reserved for the random policy")
        seen[key] = path
    if max_episode_steps == "run":
        max_episode_steps = _common(loaded, "max_episode_steps", None)
    elif max_episode_steps is not None and (not isinstance(max_episode_steps, int) or max_episode_steps < 1):
        raise ValueError(f"max_episode_steps must be 'run', None or a positive integer, got {max_episode_steps!r}")
    action_repeat = _common(loaded, "action_repeat", action_repeat) or 2
    context_set = load_contexts(task, contexts)
    contexts = tuple(dict(c) for c in context_set)
    indices = context_indices_of(task, context_set)
    plan = EvaluationPlan(task, contexts, indices, episodes, max_episode_steps, int(action_repeat), int(seed))
    out = Path(out_dir)
    plan_path = out / PLAN_FILE
    if plan_path.exists():
        plan.check_resume(plan_path)
    identities = _run_identities(out / RUNS_FILE, loaded, paths)
    out.mkdir(parents=True, exist_ok=True)
    _lock = RunLock(out, purpose="evaluation").acquire()  # one writer of results.jsonl; released on return
    log = ResultsLog(out / LOG_FILE)
    plan_path.write_text(json.dumps(plan.to_dict(), indent=2))
    (out / RUNS_FILE).write_text(json.dumps(identities, indent=2))
    append_provenance(out, "evaluate", runs={k: identities[k]["weights"] for k in _keys(loaded)}, episodes=episodes)

    sources = [_Source(r.label, r.seed, r.modality, p) for r, p in zip(loaded, paths, strict=True)]
    if random_policy:
        sources.append(_Source(RANDOM_VARIANT, 0, "featurized", None))
    done = log.completed(task=task, key=_KEY)
    jobs = []
    size = chunk or 4 * envs
    for source in sources:
        missing = [
            (index, tuple(context.items()), e)
            for index, context in zip(plan.context_indices, plan.contexts, strict=True)
            for e in range(episodes)
            if (source.label, source.seed, source.modality, index, e) not in done
        ]
        step = size if workers > 1 else max(1, len(missing))  # serial: one batched run per source
        jobs += [_Job(source, tuple(missing[k : k + step])) for k in range(0, len(missing), step)]
    ran = 0
    say = progress or (lambda line: None)
    total = sum(len(j.episodes) for j in jobs)
    if jobs:
        say(f"{total} episodes to run ({len(jobs)} jobs, {workers} worker{'s' if workers > 1 else ''}, {envs} envs)")
    if workers == 1:
        local = {p: r for r, p in zip(loaded, paths, strict=True)}
        for job in jobs:
            left = collections.Counter(index for index, _, _ in job.episodes)
            for episode, value in _job_returns(job, plan, local, envs):
                log.append(_rows(job.source, plan, [(episode, value)]))
                ran += 1
                index = episode[0]
                left[index] -= 1
                if not left[index]:
                    say(f"  {job.source.label} s{job.source.seed}: context {index} done ({ran}/{total})")
    elif jobs:
        # spawn: no forked torch / MuJoCo state; a worker that dies raises BrokenProcessPool instead of hanging
        spawn = multiprocessing.get_context("spawn")
        with ProcessPoolExecutor(min(workers, len(jobs)), mp_context=spawn, initializer=_init_worker) as pool:
            futures = [pool.submit(_run_job_in_worker, (job, plan, envs)) for job in jobs]
            try:
                for future in as_completed(futures):
                    job, returns = future.result()
                    log.append(_rows(job.source, plan, returns))
                    ran += len(returns)
                    say(f"  {job.source.label} s{job.source.seed}: {len(returns)} episodes ({ran}/{total})")
            except BaseException:
                for future in futures:
                    future.cancel()
                raise
    table = log.read()
    table = table[table["task"] == task]
    files = {"jsonl": log.path, "plan": plan_path}
    if (table["variant"] == RANDOM_VARIANT).any():
        table = normalize_scores(table, reference=reference)
        files["csv"] = write_results(table, out / "results.csv")
        files["json"] = write_results(table, out / "results.json")
    return EvaluationResult(table, log, plan, ran, files)
