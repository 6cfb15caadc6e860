"""The one episode runner: ``num_envs`` envs stepped at once, one batched policy call per step.

:func:`run_batched_episodes` runs :class:`EpisodeJob` (context, episode) on ``num_envs`` slots (each an
:class:`~torchrl_dali.envs.factory.EpisodeEnv`) and yields ``(job, return)`` as episodes finish; a slot
whose episode ends starts the next pending job. A row depends only on (run, seed, context, episode):
each job starts its slot from ``episode_seed(seed, context_index, episode)`` with its context set, its
recurrent state zeroed and its own generator (random actions, ContextPolicy's posterior uniforms); the
policy acts on at least ``min_rows`` rows (CPU matrix products round 1, 2-3 and >= 4 rows differently),
so rows are bit-identical whatever the batch (docs/evaluation.md, "Batched episodes").
``seeding="stream"`` runs the jobs in turn in one env seeded once (the probe's random-action datasets).
"""

from __future__ import annotations

import math
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass, field

import numpy as np
import torch
from tensordict import TensorDict

from torchrl_dali.envs.contexts import ContextSet, check_positive
from torchrl_dali.envs.factory import DMC_CONTROL_STEPS, EpisodeEnv

__all__ = [
    "EpisodeJob",
    "episode_seed",
    "episode_steps",
    "run_batched_episodes",
    "run_batched_trajectories",
    "DEFAULT_NUM_ENVS",
    "MIN_ROWS",
]

RANDOM = "random"
SEEDINGS = ("episode", "stream")  # each episode by its own episode_seed, or all from one stream
DEFAULT_NUM_ENVS = 16
MIN_ROWS = 8  # the fewest rows a policy call acts on (see above)


def episode_seed(seed: int, context_index: int, episode: int) -> int:
    """The env / latent seed of episode ``episode`` under context ``context_index``."""
    return int(np.random.SeedSequence([int(seed), int(context_index), int(episode)]).generate_state(1)[0] >> 1)


@dataclass(frozen=True)
class EpisodeJob:
    """One episode to run: the context's index (part of the seed), the context, the episode index.

    Examples:
        >>> from torchrl_dali.envs import EpisodeJob
        >>> EpisodeJob(3, {"gravity": 2.45}, episode=1)
        EpisodeJob(context_index=3, context={'gravity': 2.45}, episode=1)
        >>> EpisodeJob(3, {"gravity": 2.45}, 1) == EpisodeJob(3, {}, 1)  # identified by (context_index, episode)
        True
    """

    context_index: int
    context: Mapping[str, float] = field(compare=False)  # jobs compare and hash by (context_index, episode)
    episode: int = 0


def _random_actions(spec):
    """``spec.rand()`` drawn from a given generator (the spec read once: TorchRL builds it at every access)."""
    low, high, shape, dtype = spec.space.low, spec.space.high, spec.shape, spec.dtype

    def draw(generator: torch.Generator) -> torch.Tensor:
        out = torch.zeros(shape, dtype=dtype).uniform_(generator=generator) * (high - low) + low
        return torch.where(out < low, low, torch.where(out > high, high, out))

    return draw


def _policy_device(policy) -> torch.device:
    params = policy.parameters() if hasattr(policy, "parameters") else iter(())
    first = next(iter(params), None)
    return first.device if first is not None else torch.device("cpu")


def run_batched_episodes(
    policy,
    jobs: Sequence[EpisodeJob],
    *,
    task: str,
    modality: str = "featurized",
    action_repeat: int = 2,
    max_episode_steps: int | None = None,
    seed: int = 0,
    primer=None,
    num_envs: int = DEFAULT_NUM_ENVS,
    deterministic: bool = True,
    min_rows: int = MIN_ROWS,
    seeding: str = "episode",
) -> Iterator[tuple[EpisodeJob, float]]:
    """Runs ``jobs`` on ``num_envs`` envs at once; yields ``(job, return)`` as episodes finish.

    Args:
        policy: a TorchRL policy, or ``"random"`` (uniform actions).
        jobs: the episodes to run (each ``(context_index, episode)`` at most once).
        task, modality, action_repeat, max_episode_steps: the envs (:func:`~torchrl_dali.envs.make_env`).
        seed: the seed the episode seeds derive from (:func:`episode_seed`).
        primer: a recurrent policy's ``TensorDictPrimer`` (its entries are zeroed when a slot starts an episode).
        num_envs: envs stepped together (fewer when there are fewer jobs).
        deterministic: act with the actor's mode (``False``: sample; not invariant to the batch).
        min_rows: the fewest rows a policy call acts on (idle rows pad it).
        seeding: ``"episode"`` (:func:`episode_seed`) or ``"stream"`` (the jobs in turn in one env seeded once
            by ``seed``, one generator: ``num_envs=1``).

    Raises:
        ValueError: an unknown policy name or seeding, ``num_envs`` / ``min_rows`` < 1, ``num_envs > 1`` with
            ``seeding="stream"``, a job given twice, or two contexts under one context index.

    Examples:
        >>> from torchrl_dali.envs import EpisodeJob, run_batched_episodes
        >>> jobs = [EpisodeJob(0, {}, 0), EpisodeJob(1, {"gravity": 2.45}, 0), EpisodeJob(1, {"gravity": 2.45}, 1)]
        >>> returns = dict(run_batched_episodes("random", jobs, task="walker-walk", max_episode_steps=5, num_envs=2))
        >>> sorted((job.context_index, job.episode) for job in returns)
        [(0, 0), (1, 0), (1, 1)]
        >>> returns == dict(run_batched_episodes("random", jobs, task="walker-walk", max_episode_steps=5, num_envs=3))
        True
    """
    env = dict(task=task, modality=modality, action_repeat=action_repeat, max_episode_steps=max_episode_steps)
    for job, value, _ in _batched(policy, jobs, (), env, seed, primer, num_envs, deterministic, min_rows, seeding):
        yield job, value


def run_batched_trajectories(
    policy,
    jobs: Sequence[EpisodeJob],
    keys: Sequence | Mapping,
    *,
    task: str,
    modality: str = "featurized",
    action_repeat: int = 2,
    max_episode_steps: int | None = None,
    seed: int = 0,
    primer=None,
    num_envs: int = DEFAULT_NUM_ENVS,
    deterministic: bool = True,
    min_rows: int = MIN_ROWS,
    seeding: str = "episode",
) -> Iterator[tuple[EpisodeJob, float, TensorDict]]:
    """:func:`run_batched_episodes`, also keeping what the policy saw and computed at every step.

    Yields ``(job, return, steps)``, ``steps`` a ``[T]`` TensorDict of the policy's tensordict's entries read
    after each call, as ``env.rollout(..., policy)`` records them (observation, ``"is_init"``, ``"action"``,
    recurrent state, ...), and ``("next", <observation key>)``, the observation the step returned. ``keys``
    names them, or maps each name of ``steps`` to a key or to a function of the ``[rows]`` tensordict (e.g.
    ``lambda td: td["next", "context_window"][:, -1]``: keep only what is needed). Episodes, seeds and
    numerics are :func:`run_batched_episodes`', whose other arguments it takes.

    Raises:
        ValueError: no entry to keep, or any of :func:`run_batched_episodes`' errors.
        KeyError: an entry the policy's tensordict does not have (naming the ones it has).

    Examples:
        >>> from torchrl_dali.envs import EpisodeJob, run_batched_trajectories
        >>> jobs = [EpisodeJob(0, {}, 0), EpisodeJob(0, {}, 1)]
        >>> keys = {"obs": "observation", "next_obs": ("next", "observation")}
        >>> runs = run_batched_trajectories("random", jobs, keys, task="walker-walk", max_episode_steps=5)
        >>> runs = sorted(runs, key=lambda run: run[0].episode)
        >>> [(job.episode, steps["obs"].shape) for job, _, steps in runs]
        [(0, torch.Size([5, 24])), (1, torch.Size([5, 24]))]
        >>> steps = runs[0][2]
        >>> bool((steps["next_obs"][:-1] == steps["obs"][1:]).all())  # o_{t+1} is the next step's o_t
        True
    """
    keys = tuple(keys.items()) if isinstance(keys, Mapping) else tuple((key, key) for key in keys)
    if not keys:
        raise ValueError("keys must name at least one entry to keep (else use run_batched_episodes)")
    env = dict(task=task, modality=modality, action_repeat=action_repeat, max_episode_steps=max_episode_steps)
    yield from _batched(policy, jobs, keys, env, seed, primer, num_envs, deterministic, min_rows, seeding)


def _batched(policy, jobs, keys, env: dict, seed, primer, num_envs, deterministic, min_rows, seeding):
    from torchrl.envs.utils import ExplorationType, set_exploration_type

    if isinstance(policy, str) and policy != RANDOM:
        raise ValueError(f"unknown policy {policy!r}: pass a policy or {RANDOM!r}")
    if seeding not in SEEDINGS:
        raise ValueError(f"unknown seeding {seeding!r}; allowed values are {list(SEEDINGS)}")
    check_positive("num_envs", num_envs)
    check_positive("min_rows", min_rows)
    if seeding == "stream" and num_envs != 1:
        raise ValueError(f'seeding="stream" runs the episodes in turn in one env: num_envs must be 1, got {num_envs}')
    if len(set(jobs)) != len(jobs):
        raise ValueError("a (context_index, episode) job is given twice")
    if not jobs:
        return
    unique = {}
    for job in jobs:
        if unique.setdefault(job.context_index, dict(job.context)) != dict(job.context):
            raise ValueError(
                f"context index {job.context_index} is given two contexts: {unique[job.context_index]} and "
                f"{dict(job.context)}"
            )
    contexts = ContextSet(env["task"], list(unique.values()))
    positions = {index: k for k, index in enumerate(unique)}
    stream = seeding == "stream"
    n = min(num_envs, len(jobs))
    slots = []
    try:
        for _ in range(n):
            slots.append(EpisodeEnv(contexts=contexts, seed=seed if stream else None, **env))
        mode = ExplorationType.DETERMINISTIC if deterministic else ExplorationType.RANDOM
        rows = max(n, 1 if isinstance(policy, str) else min_rows)
        with torch.random.fork_rng(devices=[]), torch.no_grad(), set_exploration_type(mode):
            torch.manual_seed(seed)  # only a stochastic actor or a policy without per-row streams draws from it
            yield from _run(policy, slots, list(jobs), positions, seed, stream, primer, rows, keys)
    finally:
        for slot in slots:
            slot.close()


def _uniform_size(policy) -> int | None:
    """The posterior uniforms per row of a policy that takes them under ``policy.uniform_key`` (else ``None``)."""
    if not getattr(policy, "uniform_key", None):
        return None
    posterior = getattr(getattr(getattr(policy, "world_model", None), "nets", None), "posterior", None)
    return getattr(posterior, "num_categoricals", None)


def _run(policy, slots, pending, positions, seed, stream, primer, rows, keys):
    random = isinstance(policy, str)
    random_action = _random_actions(slots[0].action_spec) if random else None
    obs_key = slots[0].obs_key
    next_names = [name for name, read in keys if read == ("next", obs_key)]  # the step's observation
    keys = tuple((name, read) for name, read in keys if name not in next_names)
    names = [name for name, _ in keys] + next_names
    kept: list[dict] = [{name: [] for name in names} for _ in slots]  # per slot: each entry's per-step rows
    device = torch.device("cpu") if random else _policy_device(policy)
    categoricals = _uniform_size(policy)
    primer_keys = list(primer.primers.keys(True, True)) if primer is not None else []
    generators = [torch.Generator() for _ in slots]
    if stream:  # one generator for all the episodes, seeded once
        generators[0].manual_seed(seed)
    jobs: list[EpisodeJob | None] = [None] * len(slots)

    def start(i: int, job: EpisodeJob):
        jobs[i] = job
        episode = None if stream else episode_seed(seed, job.context_index, job.episode)
        if not stream:
            generators[i].manual_seed(episode)
        return slots[i].start(positions[job.context_index], seed=episode)

    def load(i: int, out) -> None:
        host[i] = out[obs_key]
        td["is_init"][i] = True
        if "context" in out.keys():
            td["context"][i] = out["context"].to(device)
        for key in primer_keys:
            td.get(key)[i].zero_()

    first = start(0, pending[0])
    # the observations are gathered on the host, row by row, and go to the policy's device once per step
    host = first[obs_key].expand(rows, *first[obs_key].shape).clone()
    # a slot steps float32 state vectors (featurized, NumPy) or float32 frame tensors (pixels)
    step_rows = host.numpy() if obs_key == "observation" else host
    td = TensorDict({obs_key: host}, [rows])
    td["is_init"] = torch.ones(rows, 1, dtype=torch.bool)
    if "context" in first.keys():
        td["context"] = first["context"].expand(rows).clone()
    if primer is not None:
        td.update(primer.primers.zero((rows,)))
    td = td.to(device)
    load(0, first)
    queue = iter(pending[1:])
    for i in range(1, len(slots)):
        load(i, start(i, next(queue)))
    td.set(obs_key, host.to(device))
    active = list(range(len(slots)))
    while active:  # every episode ends: dm_control's time limit, or max_episode_steps
        if random:
            action = torch.stack([random_action(generators[i]) for i in active])
            full = torch.zeros(rows, *action.shape[1:], dtype=action.dtype)
            full[active] = action
            td.set("action", full)
        else:
            if categoricals is not None:
                uniform = torch.zeros(rows, categoricals)
                for i in active:
                    torch.rand(categoricals, generator=generators[i], out=uniform[i])
                td.set(policy.uniform_key, uniform.to(device))
            td = policy(td)
        action = td.get("action").detach().to("cpu", torch.float64).numpy()
        _keep(td, keys, active, kept)
        nxt = td.get("next", None)
        if nxt is not None:  # the recurrent entries the policy carries to the next step
            for key in nxt.keys(True, True):
                td.set(key, nxt.get(key))
        td["is_init"].zero_()
        still = []
        for i in active:
            obs, done = slots[i].step(action[i])
            for name in next_names:
                kept[i][name].append(torch.as_tensor(obs))
            if not done:
                step_rows[i] = obs
                still.append(i)
                continue
            yield jobs[i], slots[i].episode_return(), _trajectory(kept[i], names)
            job = next(queue, None)
            if job is not None:
                load(i, start(i, job))
                still.append(i)
        td.set(obs_key, host.to(device))
        active = still


def _keep(td: TensorDict, keys, active, kept) -> None:
    """Appends the active rows of the ``(name, key or function)`` entries (copies: rows are overwritten in place)."""
    for name, read in keys:
        value = read(td) if callable(read) else td.get(read, None)
        if value is None:
            raise KeyError(
                f"the policy's tensordict has no {read!r} entry to keep; it has {sorted(td.keys(True, True), key=str)}"
            )
        value = value.cpu()
        for i in active:
            kept[i][name].append(value[i].clone())


def _trajectory(kept: dict, names) -> TensorDict | None:
    """The finished episode's ``[T]`` TensorDict (emptying its lists for the slot's next job)."""
    if not names:
        return None
    steps = TensorDict({name: torch.stack(kept[name]) for name in names}, [len(kept[names[0]])])
    for name in names:
        kept[name] = []
    return steps


def episode_steps(action_repeat: int, max_episode_steps: int | None) -> int:
    """Agent steps of one episode (the task's 1000 control steps over the action repeat, or the cap)."""
    steps = math.ceil(DMC_CONTROL_STEPS / action_repeat)
    return steps if max_episode_steps is None else min(steps, max_episode_steps)
