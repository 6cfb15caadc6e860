"""A TorchRL transform that resamples the physical context at every reset."""

from __future__ import annotations

import torch
from tensordict import TensorDictBase
from torchrl.data import Bounded, Composite, Unbounded
from torchrl.envs import Transform
from torchrl.envs.libs.dm_control import DMControlWrapper

from torchrl_dali.envs.contexts import ContextSet
from torchrl_dali.envs.physics import FAST_RENDER_FLAGS, ContextualPhysics, use_fast_rendering

__all__ = ["ContextTransform", "RenderPixels", "CONTEXT_ORDERS"]

CONTEXT_ORDERS = ("cycle", "uniform", "sequential")
"""The orders in which :class:`ContextTransform` draws contexts: ``"cycle"`` (every context once per pass, a fresh
random order each pass), ``"uniform"`` (an independent draw per reset), ``"sequential"`` (the set's order, repeated).

Examples:
    >>> from torchrl_dali.envs import CONTEXT_ORDERS
    >>> CONTEXT_ORDERS
    ('cycle', 'uniform', 'sequential')
"""


def _dm_control_env(transform: Transform):
    """The dm_control environment under ``transform``'s TorchRL env."""
    base = transform.container.base_env if transform.container is not None else None
    if not isinstance(base, DMControlWrapper) or base.batch_size:
        raise TypeError(
            f"{type(transform).__name__} must sit on a non-batched dm_control env "
            f"(DMControlEnv / DMControlWrapper), got {type(base).__name__}"
        )
    return base._env


class ContextTransform(Transform):
    """Draws a context from a set at every reset and applies it in place, *before* the base env resets (the
    initial state already sees it); the ground truth goes under ``("context", <name>)`` (float32 ``[1]``, not
    part of the ``"observation"``) at reset and at every step.

    ``contexts`` are drawn in ``order`` (:data:`CONTEXT_ORDERS`) from the dm_control task's random state,
    which ``env.set_seed(seed)`` replaces (the same seed replays the same contexts; reseeding restarts them).
    The transform must sit directly on a non-batched dm_control env: ``ParallelEnv(n, lambda: make_env(...))``
    runs several (docs/envs.md, "ContextTransform").

    Examples:
        >>> from torchrl.envs import TransformedEnv
        >>> from torchrl.envs.libs.dm_control import DMControlEnv
        >>> from torchrl_dali.envs import ContextSet, ContextTransform
        >>> contexts = ContextSet("walker-walk", [{"gravity": 3.0}, {"gravity": 15.0}])
        >>> env = TransformedEnv(DMControlEnv("walker", "walk"), ContextTransform(contexts))
        >>> _ = env.set_seed(0)
        >>> td = env.reset()
        >>> float(td["context", "gravity"]) in (3.0, 15.0)
        True
    """

    def __init__(self, contexts: ContextSet, order: str = "cycle"):
        if not isinstance(contexts, ContextSet):
            raise TypeError(f"contexts must be a ContextSet, got {type(contexts).__name__}")
        if order not in CONTEXT_ORDERS:
            raise ValueError(f"unknown context order {order!r}; allowed orders are {list(CONTEXT_ORDERS)}")
        super().__init__(in_keys=[], out_keys=[("context", name) for name in contexts.names])
        self.contexts = contexts
        self.order = order
        self._values = contexts.as_tensor().unsqueeze(-1)  # [N, F, 1]
        self._physics: ContextualPhysics | None = None
        self._rng = None  # the task random state the sequence was drawn from
        self._queue: list[int] = []
        self._index: int | None = None
        self._current: tuple[torch.Tensor, ...] = ()

    @property
    def physics(self) -> ContextualPhysics:
        """The in-place context setter of the parent environment."""
        if self._physics is None:
            self._physics = ContextualPhysics(_dm_control_env(self), self.contexts.task)
        return self._physics

    @property
    def context(self) -> dict[str, float] | None:
        """The context of the current episode (``None`` before the first reset)."""
        return None if self._index is None else self.contexts[self._index]

    def _next_index(self) -> int:
        rng = _dm_control_env(self).task.random
        if rng is not self._rng:  # new env, or reseeded: restart the sequence
            self._rng, self._queue = rng, []
        if self.order == "uniform":
            return int(rng.randint(len(self.contexts)))
        if not self._queue:
            n = len(self.contexts)
            self._queue = list(range(n)) if self.order == "sequential" else rng.permutation(n).tolist()
        return self._queue.pop(0)

    def draw_state(self) -> dict:
        """The pending draws of this pass and whether the next reset restarts the sequence (new or reseeded
        env): with the task's random state, what the next reset draws."""
        restart = self._rng is None or self._rng is not _dm_control_env(self).task.random
        return {"queue": list(self._queue), "restart": restart}

    def load_draw_state(self, state: dict) -> None:
        """Restores :meth:`draw_state` (after the task's random state is restored)."""
        self._queue = [int(i) for i in state["queue"]]
        self._rng = None if state["restart"] else _dm_control_env(self).task.random

    @property
    def context_index(self) -> int | None:
        """The index in :attr:`contexts` of the current episode's context (``None`` before the first reset)."""
        return self._index

    def set_context_index(self, index: int) -> None:
        """Makes context ``index`` the current one and applies it (an episode restored mid-way; no draw)."""
        self._index = int(index)
        self.physics.apply(self.contexts[self._index])
        # One tensor per feature and episode, shared by all its steps.
        self._current = self._values[self._index].clone().unbind(0)

    def _reset_env_preprocess(self, tensordict: TensorDictBase | None) -> TensorDictBase | None:
        self.set_context_index(self._next_index())
        return tensordict

    def _write(self, tensordict: TensorDictBase) -> TensorDictBase:
        if self._index is None:
            raise RuntimeError("ContextTransform: the environment must be reset before it is stepped")
        for name, value in zip(self.contexts.names, self._current, strict=True):
            tensordict.set(("context", name), value)
        return tensordict

    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase) -> TensorDictBase:
        return self._write(tensordict_reset)

    def _step(self, tensordict: TensorDictBase, next_tensordict: TensorDictBase) -> TensorDictBase:
        return self._write(next_tensordict)

    def transform_observation_spec(self, observation_spec: Composite) -> Composite:
        device = observation_spec.device
        spec = {name: Unbounded(shape=(1,), dtype=torch.float32, device=device) for name in self.contexts.names}
        observation_spec["context"] = Composite(spec, device=device)
        return observation_spec

    def __repr__(self) -> str:
        task, n = self.contexts.task, len(self.contexts)
        return f"{type(self).__name__}(task={task!r}, num_contexts={n}, order={self.order!r})"


class RenderPixels(Transform):
    """Renders the dm_control scene under ``out_key`` once per agent step (after the action repeat): ``uint8``
    ``[height, width, 3]`` from ``camera_id``; ``fast``: no multisampling, shadows or reflections (~7x faster).

    Examples:
        >>> from torchrl.envs import TransformedEnv
        >>> from torchrl.envs.libs.dm_control import DMControlEnv
        >>> from torchrl_dali.envs import RenderPixels
        >>> env = TransformedEnv(DMControlEnv("ball_in_cup", "catch"), RenderPixels(64, 64))
        >>> env.reset()["pixels"].shape
        torch.Size([64, 64, 3])
    """

    def __init__(self, height: int = 64, width: int = 64, camera_id: int = 0, fast: bool = True, out_key="pixels"):
        super().__init__(in_keys=[], out_keys=[out_key])
        self.height, self.width, self.camera_id, self.fast = height, width, camera_id, fast
        self._physics = None

    def _render(self) -> torch.Tensor:
        if self._physics is None:
            self._physics = _dm_control_env(self).physics
            if self.fast:
                use_fast_rendering(self._physics)
        flags = FAST_RENDER_FLAGS if self.fast else None
        frame = self._physics.render(self.height, self.width, camera_id=self.camera_id, render_flag_overrides=flags)
        return torch.from_numpy(frame.copy())

    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase) -> TensorDictBase:
        return tensordict_reset.set(self.out_keys[0], self._render())

    def _step(self, tensordict: TensorDictBase, next_tensordict: TensorDictBase) -> TensorDictBase:
        return next_tensordict.set(self.out_keys[0], self._render())

    def transform_observation_spec(self, observation_spec: Composite) -> Composite:
        shape, device = (self.height, self.width, 3), observation_spec.device
        observation_spec[self.out_keys[0]] = Bounded(low=0, high=255, shape=shape, dtype=torch.uint8, device=device)
        return observation_spec
