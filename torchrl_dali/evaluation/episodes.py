"""The one episode runner of every evaluation: ``num_envs`` envs stepped at once, one batched policy call per step.

:func:`run_batched_episodes` takes a list of :class:`EpisodeJob` (context, episode) and yields
``(job, return)`` as episodes finish. ``num_envs`` slots, each a :func:`~torchrl_dali.envs.make_env`
env, run one job each; a slot whose episode ends starts the next pending job. Per step, the
policy (or the uniform random policy) acts once on the ``[num_envs]`` batch.

**A row depends only on (run, seed, context, episode).** Each job starts its slot from scratch:
the slot's physics gets the job's context (set explicitly, not drawn), its env is seeded with
``episode_seed(seed, context_index, episode)``, the recurrent entries are zeroed (``"is_init"``),
and the slot gets its own ``torch.Generator`` seeded the same way. That generator draws the
slot's random numbers: the uniform actions of the random policy, and the uniforms of
:class:`~torchrl_dali.modules.policy.ContextPolicy`'s posterior sample (passed under
``"posterior_uniform"``). With ``num_envs=1`` and ``min_rows=1`` this replays exactly the
streams of the former one-env-per-context path (``tests/test_batched_episodes.py`` checks
the rows are identical). One difference by design: ``env.set_seed`` resets the env once, and
the former path's first episode in an env took that reset under the default physics; here
it sees the job's context (Ball-in-Cup's initial-state rejection sampling depends on the
string length, so such a first episode can start elsewhere than it did).

**Batch-size invariance of the numerics.** CPU matrix products take a different kernel for
1, 2-3 and >= 4 rows, which changes the last bits of a row's result (measured with torch
2.13 / MKL; 4, 7, 8, 16, 33 and 64 rows agree bit for bit). The policy therefore always acts
on at least ``min_rows`` (8) rows, idle slots padding the batch, so a row is bit-identical
whatever ``num_envs`` and whichever jobs share its batch. A policy acting on more rows than
``min_rows`` is exactly as deterministic; a stochastic actor (``deterministic=False``) draws
from the global stream, seeded once, and is not invariant.

**Why not ``SerialEnv``.** The slots are stepped by hand: the dm_control env under each
``make_env`` env, the action repeated as ``DMControlWrapper`` repeats it, the observation
assembled as ``make_env``'s transforms assemble it (featurized: the state vector; pixels: its
``RenderPixels`` / ``ToTensorImage``), while every reset goes through the ``make_env`` env itself
(tests check the rows equal the ``make_env`` path's bit for bit). TorchRL's per-env step cost
set the pace otherwise: with random actions and no policy, a ``SerialEnv`` of 16 ``make_env``
envs stepped 948 env steps/s (walker), about as many as one ``make_env`` env (916) and half as
many as this runner with a tiny Dreamer-DR policy (1811; ``benchmarks/bench_evaluation.py --batched``,
docs/evaluation.md).

>>> from torchrl_dali.envs import ContextSet
>>> grid = ContextSet("walker-walk", [{}, {"gravity": 2.45}])
>>> jobs = [EpisodeJob(i, dict(c), e) for i, c in enumerate(grid) for e in range(2)]
>>> rows = dict(run_batched_episodes("random", jobs, task="walker-walk", max_episode_steps=5, num_envs=3))
>>> sorted((job.context_index, job.episode) for job in rows)
[(0, 0), (0, 1), (1, 0), (1, 1)]
>>> again = dict(run_batched_episodes("random", jobs, task="walker-walk", max_episode_steps=5, num_envs=1))
>>> again == rows
True
"""

from __future__ import annotations

import math
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass, field

import numpy as np
import torch
from tensordict import TensorDict

from torchrl_dali.envs import DMC_CONTROL_STEPS, ContextSet, make_env

__all__ = [
    "EpisodeJob",
    "episode_seed",
    "episode_steps",
    "context_env",
    "run_batched_episodes",
    "run_batched_trajectories",
    "DEFAULT_NUM_ENVS",
    "MIN_ROWS",
]

RANDOM = "random"
DEFAULT_NUM_ENVS = 16
#: the fewest rows a policy call acts on (see "Batch-size invariance" above)
MIN_ROWS = 8


def episode_seed(seed: int, context_index: int, episode: int) -> int:
    """The env / latent seed of episode ``episode`` under context ``context_index`` (order independent)."""
    return int(np.random.SeedSequence([int(seed), int(context_index), int(episode)]).generate_state(1)[0] >> 1)


@dataclass(frozen=True)
class EpisodeJob:
    """One episode to run: the context's index (part of the seed), the context, the episode index.

    Examples:
        >>> from torchrl_dali.evaluation.episodes import EpisodeJob
        >>> EpisodeJob(3, {"gravity": 2.45}, episode=1)
        EpisodeJob(context_index=3, context={'gravity': 2.45}, episode=1)
        >>> EpisodeJob(3, {"gravity": 2.45}, 1) == EpisodeJob(3, {}, 1)  # identified by (context_index, episode)
        True
    """

    context_index: int
    context: Mapping[str, float] = field(compare=False)  # jobs compare and hash by (context_index, episode)
    episode: int = 0


class _Slot:
    """One ``make_env`` env: reset through TorchRL, stepped by hand (see the module docstring)."""

    def __init__(self, env, positions: Mapping[int, int], modality: str, max_steps: int | None):
        self.env, self.positions, self.max_steps = env, positions, max_steps
        self.dm = env.base_env._env
        self.frame_skip = env.base_env.wrapper_frame_skip
        transforms = list(env.transform)
        self.context_transform = transforms[0]
        if modality == "featurized":
            self.state_keys = list(transforms[1].in_keys)  # the CatTensors of make_env
            self.render = self.to_image = None
        else:
            self.render = next(t for t in transforms if type(t).__name__ == "RenderPixels")
            self.to_image = next(t for t in transforms if type(t).__name__ == "ToTensorImage")
        self.job: EpisodeJob | None = None
        self.rewards: list[float] = []
        self.steps = 0

    def start(self, job: EpisodeJob, seed: int) -> TensorDict:
        """Resets into ``job``: its context applied, then the env seeded with the episode seed, as before."""
        self.job, self.rewards, self.steps = job, [], 0
        transform = self.context_transform
        # the seed's own reset (DMControlWrapper.set_seed resets) already sees the job's physics
        transform.physics.apply(job.context)
        self.env.set_seed(episode_seed(seed, job.context_index, job.episode))
        transform.load_draw_state({"queue": [self.positions[job.context_index]], "restart": False})
        return self.env.reset()

    def step(self, action: np.ndarray) -> tuple[np.ndarray | torch.Tensor, bool]:
        """Repeats ``action`` as DMControlWrapper does; returns the observation and whether the episode ended.

        The observation is the float64 state vector (featurized; the caller casts it to float32 as
        ``DoubleToFloat`` does) or the float32 frame (pixels).
        """
        reward, last = 0, False
        for _ in range(self.frame_skip):
            timestep = self.dm.step(action)
            if timestep.reward is not None:
                reward = reward + timestep.reward
            if timestep.last():
                last = True
                break
        self.rewards.append(reward)
        self.steps += 1
        if self.render is None:
            obs = np.concatenate([np.asarray(timestep.observation[k], np.float64).reshape(-1) for k in self.state_keys])
        else:
            obs = self.to_image._apply_transform(self.render._render())
        return obs, last or (self.max_steps is not None and self.steps >= self.max_steps)

    def episode_return(self) -> float:
        # the old rollout's ("next", "reward"): float64 per step, float32 after DoubleToFloat, summed as [T, 1]
        return float(torch.tensor(self.rewards, dtype=torch.float64).float().reshape(-1, 1).sum())


def _random_actions(spec):
    """A function of a generator: ``spec.rand()`` (Bounded, float) drawn from it, the same numbers from the same
    stream (the spec is read once: a TorchRL env builds its ``action_spec`` anew at every access)."""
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
) -> Iterator[tuple[EpisodeJob, float]]:
    """Runs ``jobs`` on ``num_envs`` envs at once; yields ``(job, return)`` as episodes finish.

    Args:
        policy: a TorchRL policy (pass a recurrent policy's ``primer``), or ``"random"`` (uniform actions).
        jobs: the episodes to run (each ``(context_index, episode)`` at most once).
        task, modality, action_repeat, max_episode_steps: the envs (:func:`~torchrl_dali.envs.make_env`).
        seed: the evaluation's seed (episode seeds derive from it, see :func:`episode_seed`).
        primer: the recurrent policy's :class:`~torchrl.envs.transforms.TensorDictPrimer` (its entries are
            zeroed when a slot starts an episode).
        num_envs: envs stepped together (fewer when there are fewer jobs).
        deterministic: act with the actor's mode (``False``: sample; not invariant to the batch).
        min_rows: the fewest rows a policy call acts on (idle rows pad it).

    Raises:
        ValueError: an unknown policy name, ``num_envs`` / ``min_rows`` < 1, a job given twice, or two
            contexts under one context index.

    Examples:
        >>> from torchrl_dali.evaluation.episodes import EpisodeJob, run_batched_episodes
        >>> jobs = [EpisodeJob(0, {}, 0), EpisodeJob(1, {"gravity": 2.45}, 0), EpisodeJob(1, {"gravity": 2.45}, 1)]
        >>> returns = dict(run_batched_episodes("random", jobs, task="walker-walk", max_episode_steps=5, num_envs=2))
        >>> sorted((job.context_index, job.episode) for job in returns)
        [(0, 0), (1, 0), (1, 1)]
        >>> returns == dict(run_batched_episodes("random", jobs, task="walker-walk", max_episode_steps=5, num_envs=3))
        True
    """
    runs = _batched(
        policy,
        jobs,
        (),
        task,
        modality,
        action_repeat,
        max_episode_steps,
        seed,
        primer,
        num_envs,
        deterministic,
        min_rows,
    )
    for job, value, _ in runs:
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
) -> Iterator[tuple[EpisodeJob, float, TensorDict]]:
    """:func:`run_batched_episodes`, also keeping what the policy saw and computed at every step.

    Yields ``(job, return, steps)``: ``steps`` is a ``[T]`` TensorDict of entries of the policy's
    tensordict, read just after each call (the observation, ``"is_init"``, the recurrent state it
    computed, ``("next", window)``...), as ``env.rollout(..., policy)`` records them. ``keys`` names
    them (a sequence of keys), or maps each name of ``steps`` to a key or to a function of the
    ``[rows]`` tensordict (e.g. ``lambda td: td["next", "context_window"][:, -1]``: keep only what
    is needed; a kept entry lives until its episode ends). The episodes, their seeds and their
    numerics are those of :func:`run_batched_episodes`, whose other arguments it takes.

    Raises:
        ValueError: no entry to keep, or any of :func:`run_batched_episodes`' errors.
        KeyError: an entry the policy's tensordict does not have (naming the ones it has).

    >>> jobs = [EpisodeJob(0, {}, 0), EpisodeJob(0, {}, 1)]
    >>> runs = run_batched_trajectories("random", jobs, ["observation"], task="walker-walk", max_episode_steps=5)
    >>> [(job.episode, steps["observation"].shape) for job, _, steps in sorted(runs, key=lambda r: r[0].episode)]
    [(0, torch.Size([5, 24])), (1, torch.Size([5, 24]))]
    """
    keys = tuple(keys.items()) if isinstance(keys, Mapping) else tuple((key, key) for key in keys)
    if not keys:
        raise ValueError("keys must name at least one entry to keep (else use run_batched_episodes)")
    yield from _batched(
        policy,
        jobs,
        keys,
        task,
        modality,
        action_repeat,
        max_episode_steps,
        seed,
        primer,
        num_envs,
        deterministic,
        min_rows,
    )


def _batched(
    policy,
    jobs,
    keys,
    task,
    modality,
    action_repeat,
    max_episode_steps,
    seed,
    primer,
    num_envs,
    deterministic,
    min_rows,
):
    from torchrl.envs.utils import ExplorationType, set_exploration_type

    if isinstance(policy, str) and policy != RANDOM:
        raise ValueError(f"unknown policy {policy!r}: pass a policy or {RANDOM!r}")
    for name, value in (("num_envs", num_envs), ("min_rows", min_rows)):
        if isinstance(value, bool) or not isinstance(value, int) or value < 1:
            raise ValueError(f"{name} must be a positive integer, got {value!r}")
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
    contexts = ContextSet(task, list(unique.values()))
    positions = {index: k for k, index in enumerate(unique)}
    n = min(num_envs, len(jobs))
    slots = []
    try:
        for _ in range(n):
            env = make_env(
                task,
                modality=modality,
                contexts=contexts,
                order="sequential",
                action_repeat=action_repeat,
                max_episode_steps=max_episode_steps,
            )
            slots.append(_Slot(env, positions, modality, max_episode_steps))
        mode = ExplorationType.DETERMINISTIC if deterministic else ExplorationType.RANDOM
        rows = max(n, 1 if isinstance(policy, str) else min_rows)
        with torch.random.fork_rng(devices=[]), torch.no_grad(), set_exploration_type(mode):
            torch.manual_seed(seed)  # only a stochastic actor or a policy without per-row streams draws from it
            yield from _run(policy, slots, list(jobs), seed, primer, rows, keys)
    finally:
        for slot in slots:
            slot.env.close()


def _run(policy, slots, pending, seed, primer, rows, keys) -> Iterator[tuple[EpisodeJob, float, TensorDict | None]]:
    random = isinstance(policy, str)
    random_action = _random_actions(slots[0].env.action_spec) if random else None
    obs_key = "pixels" if slots[0].render is not None else "observation"
    device = torch.device("cpu") if random else _policy_device(policy)
    first = slots[0].start(pending[0], seed)
    # the observations are gathered on the host, row by row, and go to the policy's device once per step
    host = first[obs_key].expand(rows, *first[obs_key].shape).clone()
    # a slot steps float64 state vectors (featurized) or float32 frame tensors (pixels); numpy's row writes
    # into the same memory cast float64 to float32 as DoubleToFloat does
    step_rows = host.numpy() if obs_key == "observation" else host
    td = TensorDict({obs_key: host}, [rows])
    td["is_init"] = torch.ones(rows, 1, dtype=torch.bool)
    if "context" in first.keys():
        td["context"] = first["context"].expand(rows).clone()
    if primer is not None:
        td.update(primer.primers.zero((rows,)))
    td = td.to(device)
    posterior = getattr(getattr(getattr(policy, "world_model", None), "nets", None), "posterior", None)
    categoricals = getattr(posterior, "num_categoricals", None) if getattr(policy, "uniform_key", None) else None
    primer_keys = list(primer.primers.keys(True, True)) if primer is not None else []
    generators = [torch.Generator() for _ in slots]
    queue = iter(pending)
    next(queue)
    kept: list[dict] = [{name: [] for name, _ in keys} for _ in slots]  # per slot: each entry's per-step rows

    def load(i: int, job: EpisodeJob, out) -> None:
        generators[i].manual_seed(episode_seed(seed, job.context_index, job.episode))
        host[i] = out[obs_key]
        td["is_init"][i] = True
        if "context" in out.keys():
            td["context"][i] = out["context"].to(device)
        for key in primer_keys:
            td.get(key)[i].zero_()

    load(0, pending[0], first)
    for i, slot in enumerate(slots[1:], 1):
        job = next(queue)
        load(i, job, slot.start(job, seed))
    td.set(obs_key, host.to(device))
    active = list(range(len(slots)))
    while active:
        if random:
            action = torch.stack([random_action(generators[i]) for i in active])
            actions = dict(zip(active, action.double().numpy(), strict=True))
            _keep(td, keys, active, kept)
        else:
            if categoricals is not None:
                uniform = torch.zeros(rows, categoricals)
                for i in active:
                    torch.rand(categoricals, generator=generators[i], out=uniform[i])
                td.set(policy.uniform_key, uniform.to(device))
            td = policy(td)
            action = td.get("action").detach().to("cpu", torch.float64).numpy()
            actions = {i: action[i] for i in active}
            _keep(td, keys, active, kept)
            nxt = td.get("next", None)
            if nxt is not None:  # the recurrent entries the policy carries to the next step
                for key in nxt.keys(True, True):
                    td.set(key, nxt.get(key))
        td["is_init"].zero_()
        still = []
        for i in active:
            slot = slots[i]
            obs, done = slot.step(actions[i])
            if not done:
                step_rows[i] = obs
                still.append(i)
                continue
            yield slot.job, slot.episode_return(), _trajectory(kept[i], keys)
            job = next(queue, None)
            if job is not None:
                load(i, job, slot.start(job, seed))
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


def _trajectory(kept: dict, keys) -> TensorDict | None:
    """The finished episode's ``[T]`` TensorDict (its lists emptied for the slot's next job)."""
    if not keys:
        return None
    names = [name for name, _ in keys]
    steps = TensorDict({name: torch.stack(kept[name]) for name in names}, [len(kept[names[0]])])
    for name in names:
        kept[name] = []
    return steps


def episode_steps(action_repeat: int, max_episode_steps: int | None) -> int:
    """Agent steps of one episode (the task's 1000 control steps over the action repeat, or the cap)."""
    steps = math.ceil(DMC_CONTROL_STEPS / action_repeat)
    return steps if max_episode_steps is None else min(steps, max_episode_steps)


def context_env(task, modality, context, action_repeat, max_episode_steps, seed, primer=None):
    """A ``make_env`` env of one context (seeded; with the recurrent policy's ``primer`` appended)."""
    env = make_env(
        task,
        modality=modality,
        contexts=ContextSet(task, [context]),
        seed=seed,
        action_repeat=action_repeat,
        max_episode_steps=max_episode_steps,
    )
    if primer is not None:
        env.append_transform(primer)
    return env
