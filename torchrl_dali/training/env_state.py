"""What a resumed run needs to replay the environment and the random streams exactly.

A periodic checkpoint follows the collector's reset into the next episode, which drew its context
(``ContextTransform``) and initial state from the task's random state. :class:`ResetSnapshot` records that
random state and the context queue just before every reset (:func:`draw_state`);
:func:`restore_draw_state` makes a fresh env's next reset draw the same (a dm_control reset clears the
simulation). A signal's checkpoint holds the episode in progress (:func:`episode_state`: MuJoCo's
``mjSTATE_INTEGRATION`` state, the step counter, the context), which :func:`restore_episode_state` continues
bitwise. With several envs each sub-env is a :class:`DrawStateEnv`, reached through the batched env's method
dispatch (``ParallelEnv`` workers too): :func:`draw_snapshots`, :func:`episode_states` and their restores.

>>> from torchrl_dali.envs import make_env
>>> env = make_env("walker-walk", contexts="double", seed=0)
>>> env.append_transform(ResetSnapshot())  # doctest: +ELLIPSIS
TransformedEnv(...)
>>> _ = env.reset(); first = env.reset()
>>> state = env.transform[-1].snapshot  # taken before the second reset
>>> other = make_env("walker-walk", contexts="double", seed=123)
>>> restore_draw_state(other, state)
>>> again = other.reset()
>>> bool((again["observation"] == first["observation"]).all())
True
>>> float(again["context", "gravity"]) == float(first["context", "gravity"])
True
"""

from __future__ import annotations

import contextlib
import random
from typing import Any

import numpy as np
import torch
from tensordict import TensorDictBase
from torchrl.envs import EnvBase, Transform, TransformedEnv
from torchrl.envs.batched_envs import BatchedEnvBase

from torchrl_dali.envs.transforms import ContextTransform

__all__ = [
    "ResetSnapshot",
    "DrawStateEnv",
    "draw_snapshots",
    "restore_draw_snapshots",
    "draw_state",
    "restore_draw_state",
    "capture_rng",
    "restore_rng",
    "preserve_rng",
    "find_transform",
    "episode_state",
    "restore_episode_state",
    "episode_states",
    "restore_episode_states",
]


def find_transform(env: EnvBase, kind: type) -> Transform | None:
    """The first transform of type ``kind`` in ``env``'s transforms (nested envs included), or ``None``."""
    while isinstance(env, TransformedEnv):
        transforms = getattr(env.transform, "transforms", [env.transform])
        found = next((t for t in transforms if isinstance(t, kind)), None)
        if found is not None:
            return found
        env = env.base_env
    return None


def _dm_env(env: EnvBase):
    """The dm_control environment under a (transformed) TorchRL dm_control env."""
    while isinstance(env, TransformedEnv):
        env = env.base_env
    dm_env = getattr(env, "_env", None)
    if getattr(dm_env, "task", None) is None:
        raise TypeError(f"expected a (transformed) dm_control env, got {type(env).__name__}")
    return dm_env


def _np_state(state: tuple) -> dict[str, Any]:
    name, keys, pos, has_gauss, cached = state
    keys = torch.from_numpy(np.asarray(keys, dtype=np.int64))
    return {"name": name, "keys": keys, "pos": int(pos), "has_gauss": int(has_gauss), "cached_gaussian": float(cached)}


def _np_tuple(state: dict[str, Any]) -> tuple:
    keys = state["keys"].numpy().astype(np.uint32)
    return (state["name"], keys, state["pos"], state["has_gauss"], state["cached_gaussian"])


def draw_state(env: EnvBase) -> dict[str, Any]:
    """The state the next reset draws from: the task's random state and the context queue."""
    state = {"random": _np_state(_dm_env(env).task.random.get_state()), "queue": [], "restart": True}
    contexts = find_transform(env, ContextTransform)
    if contexts is not None:
        state.update(contexts.draw_state())
    return state


def restore_draw_state(env: EnvBase, state: dict[str, Any]) -> None:
    """Makes ``env``'s next reset draw exactly what the recorded one drew (same context, same initial state)."""
    _dm_env(env).task.random.set_state(_np_tuple(state["random"]))
    contexts = find_transform(env, ContextTransform)
    if contexts is not None:
        contexts.load_draw_state(state)


def episode_state(env: EnvBase) -> dict[str, Any]:
    """The episode in progress in ``env`` (``torch.load(weights_only=True)``-safe): MuJoCo's integration state,
    dm_control's step counter, the context index and the current :func:`draw_state`.

    Example:
        >>> import torch
        >>> from torchrl_dali.envs import make_env
        >>> env = make_env("walker-walk", contexts="double", seed=0)
        >>> td = env.rollout(10, break_when_any_done=False)[-1]["next"]  # 10 steps into an episode
        >>> other = make_env("walker-walk", contexts="double", seed=7)
        >>> _ = other.reset()
        >>> restore_episode_state(other, episode_state(env))
        >>> action = torch.full(env.action_spec.shape, 0.5)
        >>> a, b = env.step(td.clone().set("action", action)), other.step(td.clone().set("action", action))
        >>> torch.equal(a["next", "observation"], b["next", "observation"])
        True
        >>> float(b["next", "context", "gravity"]) == float(td["context", "gravity"])
        True
    """
    import mujoco

    dm_env = _dm_env(env)
    model, data = dm_env.physics.model.ptr, dm_env.physics.data.ptr
    physics = np.empty(mujoco.mj_stateSize(model, mujoco.mjtState.mjSTATE_INTEGRATION))
    mujoco.mj_getState(model, data, physics, mujoco.mjtState.mjSTATE_INTEGRATION)
    contexts = find_transform(env, ContextTransform)
    return {
        "physics": torch.from_numpy(physics),
        "step_count": int(dm_env._step_count),
        "reset_next_step": bool(dm_env._reset_next_step),
        "context": None if contexts is None else contexts.context_index,
        "draw": draw_state(env),
    }


def restore_episode_state(env: EnvBase, state: dict[str, Any]) -> None:
    """Puts the episode :func:`episode_state` recorded into ``env`` (built like the recorded one and reset once):
    its next step continues that episode exactly.

    Raises:
        ValueError: the recorded physics state does not fit ``env``'s model.
    """
    import mujoco

    dm_env = _dm_env(env)
    contexts = find_transform(env, ContextTransform)
    if contexts is not None and state["context"] is not None:
        contexts.set_context_index(state["context"])  # the episode's physical parameters, before its state
    model, data = dm_env.physics.model.ptr, dm_env.physics.data.ptr
    spec = mujoco.mjtState.mjSTATE_INTEGRATION
    physics = state["physics"].numpy()
    if physics.shape != (mujoco.mj_stateSize(model, spec),):
        raise ValueError(f"a physics state of {physics.shape[0]} values does not fit this env's model")
    mujoco.mj_setState(model, data, physics, spec)
    # dm_control's (legacy) step ends with mj_step1 and starts the next with mj_step2: recompute what step1 gives
    mujoco.mj_step1(model, data)
    dm_env._step_count, dm_env._reset_next_step = state["step_count"], state["reset_next_step"]
    restore_draw_state(env, state["draw"])


class ResetSnapshot(Transform):
    """Records :func:`draw_state` before every reset in :attr:`snapshot` (``None`` before the first); append it
    last (resets preprocess outermost first)."""

    def __init__(self):
        super().__init__(in_keys=[], out_keys=[])
        self.snapshot: dict[str, Any] | None = None

    def _reset_env_preprocess(self, tensordict: TensorDictBase | None) -> TensorDictBase | None:
        if self.container is None:
            raise RuntimeError("ResetSnapshot must be part of a TransformedEnv")
        self.snapshot = draw_state(self.container)
        return tensordict

    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase) -> TensorDictBase:
        return tensordict_reset


class DrawStateEnv(TransformedEnv):
    """``env`` with a :class:`ResetSnapshot` outermost, and methods a batched env can dispatch to its workers.

    Example:
        >>> from torchrl.envs import SerialEnv
        >>> from torchrl_dali.envs import make_env
        >>> envs = SerialEnv(2, [lambda s=s: DrawStateEnv(make_env("ball_in_cup-catch", seed=s)) for s in (0, 1)])
        >>> _ = envs.reset()
        >>> second = envs.reset()
        >>> states = draw_snapshots(envs)  # one per env, taken before the latest reset
        >>> restore_draw_snapshots(envs, states)
        >>> bool((envs.reset()["observation"] == second["observation"]).all())
        True
        >>> envs.close()
    """

    def __init__(self, env: EnvBase, *args, **kwargs):
        # (TransformedEnv methods such as clone() rebuild with (env, transform))
        super().__init__(env, *(args or (ResetSnapshot(),)), **kwargs)

    def draw_snapshot(self) -> dict[str, Any] | None:
        """The draw state recorded before this env's latest reset (``None`` before the first)."""
        return find_transform(self, ResetSnapshot).snapshot

    load_draw_snapshot = restore_draw_state
    episode_state = episode_state
    load_episode_state = restore_episode_state


def draw_snapshots(env: BatchedEnvBase) -> list[dict[str, Any] | None]:
    """Every sub-env's :meth:`DrawStateEnv.draw_snapshot`, in env order."""
    return list(env.draw_snapshot())


def restore_draw_snapshots(env: BatchedEnvBase, states: list[dict[str, Any]]) -> None:
    """Restores each sub-env's draw state (the batched env is started if needed); ``ValueError``: not one per env."""
    if len(states) != env.num_workers:
        raise ValueError(f"got {len(states)} draw states for {env.num_workers} envs")
    if env.is_closed:
        env.start()
    for index, state in enumerate(states):
        env[index].load_draw_snapshot(state)


def episode_states(env: BatchedEnvBase) -> list[dict[str, Any]]:
    """Every sub-env's episode in progress (:func:`episode_state`), in env order."""
    return list(env.episode_state())


def restore_episode_states(env: BatchedEnvBase, states: list[dict[str, Any]]) -> None:
    """Restores each sub-env's episode in progress; ``ValueError``: not one state per env."""
    if len(states) != env.num_workers:
        raise ValueError(f"got {len(states)} episode states for {env.num_workers} envs")
    for index, state in enumerate(states):
        env[index].load_episode_state(state)


def capture_rng() -> dict[str, Any]:
    """The global torch (CPU, and each CUDA device's once CUDA is in use), numpy and Python random states
    (``torch.load(weights_only=True)``-safe)."""
    state = {"torch": torch.get_rng_state(), "numpy": _np_state(np.random.get_state()), "python": random.getstate()}
    if torch.cuda.is_available() and torch.cuda.is_initialized():
        state["cuda"] = torch.cuda.get_rng_state_all()
    return state


def restore_rng(state: dict[str, Any]) -> None:
    """Restores what :func:`capture_rng` recorded (CUDA states only where CUDA is available)."""
    torch.set_rng_state(state["torch"].cpu())
    cuda = state.get("cuda")
    if cuda and torch.cuda.is_available():
        for index, value in enumerate(cuda[: torch.cuda.device_count()]):
            torch.cuda.set_rng_state(value.cpu(), index)
    np.random.set_state(_np_tuple(state["numpy"]))
    python = state["python"]
    random.setstate((python[0], tuple(python[1]), python[2]))


@contextlib.contextmanager
def preserve_rng():
    """Runs a block (e.g. an evaluation) without changing the global random streams."""
    state = capture_rng()
    try:
        yield
    finally:
        restore_rng(state)
