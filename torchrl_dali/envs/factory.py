"""``make_env``: a ready contextual DeepMind Control environment."""

from __future__ import annotations

from collections.abc import Iterable, Mapping

import numpy as np
import torch
from tensordict import TensorDictBase
from torchrl.envs import (
    CatTensors,
    Compose,
    DoubleToFloat,
    ExcludeTransform,
    InitTracker,
    RewardSum,
    StepCounter,
    ToTensorImage,
    TransformedEnv,
)
from torchrl.envs.libs.dm_control import DMControlWrapper

from torchrl_dali import _constants
from torchrl_dali.envs.contexts import CONTEXT_SET_NAMES, MAX_SEED, ContextSet, check_int, check_positive, task_features
from torchrl_dali.envs.indexed_physics import index_physics
from torchrl_dali.envs.transforms import ContextTransform, RenderPixels

__all__ = ["make_env", "EpisodeEnv", "MODALITIES", "DMC_CONTROL_STEPS"]

MODALITIES = _constants.MODALITIES
"""The observation modalities of :func:`make_env`: ``"featurized"`` (dm_control's state vector under
``"observation"``) or ``"pixels"`` (a ``[3, H, W]`` frame in [0, 1] under ``"pixels"``).

Examples:
    >>> from torchrl_dali.envs import MODALITIES
    >>> MODALITIES
    ('featurized', 'pixels')
"""
DMC_CONTROL_STEPS = 1000
"""The control steps of a DeepMind Control episode (every task here has 1000; ``// action_repeat`` agent steps).

Examples:
    >>> from torchrl_dali.envs import DMC_CONTROL_STEPS
    >>> DMC_CONTROL_STEPS, DMC_CONTROL_STEPS // 2  # agent steps at the default action repeat 2
    (1000, 500)
"""
# DreamerV3's cameras for the DeepMind Control suite.
_CAMERAS = {"quadruped": 2}


def make_env(
    task: str,
    *,
    modality: str = "featurized",
    contexts: str | ContextSet | Iterable[Mapping[str, float]] = "default",
    seed: int | None = None,
    action_repeat: int = 2,
    order: str = "cycle",
    observe_context: bool = False,
    image_size: int = 64,
    fast_render: bool = True,
    context_seed: int = 0,
    max_episode_steps: int | None = None,
) -> TransformedEnv:
    """Builds a contextual dm_control environment as a TorchRL ``TransformedEnv``.

    Its entries, ``"observation"`` or ``"pixels"`` and the ground truth ``("context", <name>)`` among them:
    docs/envs.md, "What make_env returns".

    Args:
        task: ``"ball_in_cup-catch"``, ``"walker-walk"`` or ``"quadruped-walk"``.
        modality: ``"featurized"`` or ``"pixels"``.
        contexts: a set name (:data:`~torchrl_dali.envs.contexts.CONTEXT_SET_NAMES`), a :class:`ContextSet`,
            or a list of (possibly partial) context mappings.
        seed: seeds the task (initial states) and the context draws (``None``: unseeded); ``env.set_seed``
            reseeds both.
        action_repeat: physics control steps per agent step (rewards summed).
        order: how contexts are drawn at reset, see :class:`ContextTransform`.
        observe_context: append the ground-truth context to ``"observation"`` (featurized only).
        image_size: side of the square frames (pixels only).
        fast_render: no multisampling, shadows or reflections (pixels only).
        context_seed: seed of the sampled context sets (``single_*``, ``double``).
        max_episode_steps: truncate episodes after this many agent steps (``None``: the task's 1000
            control steps).

    Raises:
        ValueError: an unknown name or feature, a context value outside its allowed range
            (:data:`~torchrl_dali.envs.contexts.TASKS`) or a bad integer, before the task is loaded.
        TypeError: ``contexts`` is neither a set name, a :class:`ContextSet` nor a list of mappings.

    Examples:
        >>> from torchrl_dali.envs import make_env
        >>> env = make_env("ball_in_cup-catch", contexts="double", seed=0)
        >>> td = env.rollout(3)
        >>> td["next", "observation"].shape, td["next", "observation"].dtype
        (torch.Size([3, 8]), torch.float32)
        >>> sorted(td["context"].keys())
        ['gravity', 'string_length']
    """
    task_features(task)  # validates the task name
    if modality not in MODALITIES:
        raise ValueError(f"unknown modality {modality!r}; allowed modalities are {list(MODALITIES)}")
    if seed is not None:
        check_int("seed", seed, minimum=0, maximum=MAX_SEED)
    context_seed = check_int("context_seed", context_seed, minimum=0)
    check_int("image_size", image_size, minimum=1)
    check_positive("action_repeat", action_repeat)
    check_positive("max_episode_steps", max_episode_steps, optional=True)
    if observe_context and modality != "featurized":
        raise ValueError("observe_context=True needs modality='featurized'")
    context = ContextTransform(_as_context_set(task, contexts, context_seed), order=order)

    from dm_control import suite

    domain, task_name = task.split("-")
    dm_env = suite.load(domain, task_name, task_kwargs={"random": seed})
    index_physics(dm_env.physics, domain)  # the same rewards and observations, without per-step name lookups
    if modality == "pixels":
        # MuJoCo renders offscreen into a buffer of the model's offwidth x offheight: larger frames fail
        limit = min(int(dm_env.physics.model.vis.global_.offwidth), int(dm_env.physics.model.vis.global_.offheight))
        if image_size > limit:
            raise ValueError(
                f"image_size must be an integer in [1, {limit}] (the task's offscreen buffer), got {image_size}"
            )
    base = DMControlWrapper(dm_env, frame_skip=action_repeat)
    state_keys = list(base.observation_spec.keys())
    # EpisodeEnv steps this pipeline by hand: keep the two in step
    if modality == "featurized":
        context_keys = [("context", name) for name in context.contexts.names] if observe_context else []
        cat = CatTensors(state_keys + context_keys, out_key="observation", del_keys=False, sort=False)
        transforms = [context, cat, ExcludeTransform(*state_keys)]
    else:
        render = RenderPixels(image_size, image_size, camera_id=_CAMERAS.get(domain, 0), fast=fast_render)
        transforms = [context, render, ExcludeTransform(*state_keys), ToTensorImage(in_keys=["pixels"])]
    transforms += [DoubleToFloat(), InitTracker(), StepCounter(max_steps=max_episode_steps), RewardSum()]
    env = TransformedEnv(base, Compose(*transforms))
    if seed is not None:
        env.set_seed(seed)
    return env


class EpisodeEnv:
    """A :func:`make_env` env for whole episodes: reset through TorchRL, stepped by hand as its transforms would.

    :meth:`start` resets into a context of the set (not drawn); :meth:`step` repeats an action on the
    dm_control env as ``DMControlWrapper`` does and assembles the observation as :func:`make_env`'s
    transforms do: bit for bit the TorchRL env's, at a fraction of its per-step cost (the slots of
    :func:`~torchrl_dali.envs.episodes.run_batched_episodes`).

    Args:
        task, modality, action_repeat, max_episode_steps, image_size: as :func:`make_env`.
        contexts: the contexts :meth:`start` picks from (by index).
        seed: seeds the env once at construction (``None``: unseeded).

    Examples:
        >>> import numpy as np
        >>> from torchrl_dali.envs import ContextSet, EpisodeEnv
        >>> env = EpisodeEnv("walker-walk", ContextSet("walker-walk", [{}, {"gravity": 2.45}]), max_episode_steps=3)
        >>> first = env.start(1, seed=7)
        >>> round(float(first["context", "gravity"]), 4), float(-env.physics.model.opt.gravity[2])
        (2.45, 2.45)
        >>> [env.step(np.zeros(6))[1] for _ in range(3)]  # (observation, last): the episode ends at the cap
        [False, False, True]
        >>> env.close()
    """

    def __init__(
        self,
        task: str,
        contexts: ContextSet,
        *,
        modality: str = "featurized",
        action_repeat: int = 2,
        max_episode_steps: int | None = None,
        image_size: int = 64,
        seed: int | None = None,
    ):
        if not isinstance(contexts, ContextSet):
            raise TypeError(f"contexts must be a ContextSet, got {type(contexts).__name__}")
        self.env = make_env(
            task,
            modality=modality,
            contexts=contexts,
            seed=seed,
            action_repeat=action_repeat,
            order="sequential",
            image_size=image_size,
            max_episode_steps=max_episode_steps,
        )
        self.contexts, self.action_repeat, self.max_episode_steps = contexts, action_repeat, max_episode_steps
        self.obs_key = "observation" if modality == "featurized" else "pixels"
        transforms = self.env.transform  # make_env's: [context, cat or render, exclude, (to image,) ...]
        self._context, self._dm_env = transforms[0], self.env.base_env._env
        self._state_keys = list(self.env.base_env.observation_spec.keys())
        self._render, self._to_image = (transforms[1], transforms[3]) if modality == "pixels" else (None, None)
        self.rewards: list[float] = []
        self.steps = 0
        self._running = False  # an episode was started and has not ended

    @property
    def action_spec(self):
        return self.env.action_spec

    @property
    def physics(self):
        """The dm_control physics the episodes run on (the context is applied to its model in place)."""
        return self._dm_env.physics

    def start(self, index: int, seed: int | None = None) -> TensorDictBase:
        """Resets into context ``index`` of :attr:`contexts`; ``seed``: reseed the env first (a TorchRL ``set_seed``).

        Raises:
            ValueError: ``index`` is not a position in :attr:`contexts`.
        """
        if isinstance(index, bool) or not isinstance(index, (int, np.integer)) or not 0 <= index < len(self.contexts):
            # (a negative index would pick from the end: refused)
            raise ValueError(
                f"index must be an integer in [0, {len(self.contexts)}) (a context of the set), got {index!r}"
            )
        if seed is not None:
            # set_seed resets the base env at once: give that reset the episode's physics too
            self._context.physics.apply(self.contexts[int(index)])
            self.env.set_seed(seed)
        self._context.load_draw_state({"queue": [int(index)], "restart": False})
        self.rewards, self.steps, self._running = [], 0, True
        return self.env.reset()

    def step(self, action: np.ndarray) -> tuple[np.ndarray | torch.Tensor, bool]:
        """Steps ``action`` (float64) ``action_repeat`` times; returns the observation (float32: a NumPy state vector
        or a ``[3, H, W]`` frame tensor) and whether the episode ended; the reward goes to :attr:`rewards`.

        Raises:
            RuntimeError: no episode running (none started, or it ended: :meth:`start` the next one).
        """
        if not self._running:
            raise RuntimeError("no episode is running: start() one before stepping (and after each episode ends)")
        reward, last = 0, False
        for _ in range(self.action_repeat):
            timestep = self._dm_env.step(action)
            if timestep.reward is not None:
                reward = reward + timestep.reward
            if timestep.last():
                last = True
                break
        self.rewards.append(reward)
        self.steps += 1
        if self._render is None:
            parts = [np.asarray(timestep.observation[k], np.float64).reshape(-1) for k in self._state_keys]
            obs = np.concatenate(parts).astype(np.float32)
        else:
            obs = self._to_image._apply_transform(self._render._render())
        last = last or (self.max_episode_steps is not None and self.steps >= self.max_episode_steps)
        self._running = not last
        return obs, last

    def episode_return(self) -> float:
        """The sum of the episode's rewards, as the TorchRL env's: float64 per step, float32 after ``DoubleToFloat``."""
        return float(torch.tensor(self.rewards, dtype=torch.float64).float().reshape(-1, 1).sum())

    def close(self) -> None:
        self.env.close()


def _as_context_set(task: str, contexts, seed: int) -> ContextSet:
    if not isinstance(contexts, (str, ContextSet, Iterable)):
        raise TypeError(
            f"contexts must be a set name {list(CONTEXT_SET_NAMES)}, a ContextSet or a list of "
            f"{{feature: value}} mappings (e.g. [{{'gravity': 3.0}}]), got {contexts!r}"
        )
    if isinstance(contexts, ContextSet):
        if contexts.task != task:
            raise ValueError(f"the context set is for task {contexts.task!r}, not {task!r}")
        return contexts
    if isinstance(contexts, str):
        return ContextSet.from_name(task, contexts, seed=seed)
    return ContextSet(task, contexts)
