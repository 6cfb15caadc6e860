"""``make_env``: a ready contextual DeepMind Control environment."""

from __future__ import annotations

from collections.abc import Iterable, Mapping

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

from torchrl_dali.envs._checks import MAX_SEED, check_int
from torchrl_dali.envs.contexts import CONTEXT_SET_NAMES, ContextSet, task_features
from torchrl_dali.envs.indexed_physics import index_physics
from torchrl_dali.envs.transforms import CONTEXT_ORDERS, ContextTransform, RenderPixels

__all__ = ["make_env", "MODALITIES", "DMC_CONTROL_STEPS"]

MODALITIES = ("featurized", "pixels")
#: Control steps of a DeepMind Control episode (every task here: 1000).
DMC_CONTROL_STEPS = 1000
# DreamerV3's cameras for the DeepMind Control suite.
_CAMERAS = {"quadruped": 2}

ContextsLike = str | ContextSet | Iterable[Mapping[str, float]]


def make_env(
    task: str,
    *,
    modality: str = "featurized",
    contexts: ContextsLike = "default",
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

    The output holds, at reset and at every step, ``"observation"`` (float32
    state vector, featurized) or ``"pixels"`` (float32 ``[3, H, W]`` in
    ``[0, 1]``, rendered directly at ``image_size`` once per agent step),
    ``("context", <name>)`` (the ground truth, not part of the observation),
    ``"is_init"``, ``"step_count"`` and ``"episode_reward"``.

    Args:
        task: ``"ball_in_cup-catch"``, ``"walker-walk"`` or ``"quadruped-walk"``.
        modality: ``"featurized"`` or ``"pixels"``.
        contexts: a set name (``"default"``, ``"single_0"``, ``"single_1"``,
            ``"double"``, ``"evaluation"``), a :class:`ContextSet`, or a list of
            (possibly partial) context mappings.
        seed: seeds the task (initial states) and the context draws; ``None``
            leaves them unseeded. ``env.set_seed`` reseeds both.
        action_repeat: physics control steps per agent step (rewards summed).
        order: how contexts are drawn at reset, see :class:`ContextTransform`.
        observe_context: append the ground-truth context to ``"observation"``
            (featurized only), for context-aware agents that read it there.
        image_size: side of the square frames (pixels only).
        fast_render: no multisampling, shadows or reflections (pixels only).
        context_seed: seed of the sampled context sets (``single_*``, ``double``).
        max_episode_steps: truncate episodes after this many agent steps (``None``: the
            task's own limit, 1000 control steps).

    Raises:
        ValueError: unknown task, modality, set name, order or context feature,
            a context value outside the feature's allowed range (see
            :data:`~torchrl_dali.envs.contexts.TASKS`), a negative or
            non-integer seed, ``context_seed``, ``image_size`` or
            ``action_repeat``, before anything is built (a too large
            ``image_size`` once the task is loaded, before any episode).
        TypeError: ``contexts`` is neither a set name, a :class:`ContextSet`
            nor a list of mappings.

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
    if order not in CONTEXT_ORDERS:
        raise ValueError(f"unknown context order {order!r}; allowed orders are {list(CONTEXT_ORDERS)}")
    if seed is not None:
        check_int("seed", seed, minimum=0, maximum=MAX_SEED)
    context_seed = check_int("context_seed", context_seed, minimum=0)
    check_int("image_size", image_size, minimum=1)
    if isinstance(action_repeat, bool) or not isinstance(action_repeat, int) or action_repeat < 1:
        raise ValueError(f"action_repeat must be a positive integer, got {action_repeat!r}")
    if max_episode_steps is not None and (
        isinstance(max_episode_steps, bool) or not isinstance(max_episode_steps, int) or max_episode_steps < 1
    ):
        raise ValueError(f"max_episode_steps must be None or a positive integer, got {max_episode_steps!r}")
    if observe_context and modality != "featurized":
        raise ValueError("observe_context=True needs modality='featurized'")
    contexts = _as_context_set(task, contexts, context_seed)

    from dm_control import suite

    domain, task_name = task.split("-")
    dm_env = suite.load(domain, task_name, task_kwargs={"random": seed})
    index_physics(dm_env.physics, domain)  # the same rewards and observations, without per-step name lookups
    if modality == "pixels":
        _check_frame_size(dm_env.physics, image_size)
    base = DMControlWrapper(dm_env, frame_skip=action_repeat)
    state_keys = list(base.observation_spec.keys())
    context_keys = [("context", name) for name in contexts.names]

    transforms = [ContextTransform(contexts, order=order)]
    if modality == "featurized":
        cat_keys = state_keys + (context_keys if observe_context else [])
        transforms += [
            CatTensors(cat_keys, out_key="observation", del_keys=False, sort=False),
            ExcludeTransform(*state_keys),
        ]
    else:
        camera = _CAMERAS.get(domain, 0)
        transforms += [
            RenderPixels(image_size, image_size, camera_id=camera, fast=fast_render),
            ExcludeTransform(*state_keys),
            ToTensorImage(in_keys=["pixels"]),
        ]
    transforms += [DoubleToFloat(), InitTracker(), StepCounter(max_steps=max_episode_steps), RewardSum()]
    env = TransformedEnv(base, Compose(*transforms))
    if seed is not None:
        env.set_seed(seed)
    return env


def _check_frame_size(physics, image_size: int) -> None:
    """MuJoCo renders offscreen into a buffer of the model's ``offwidth x offheight``: larger frames fail."""
    limit = min(int(physics.model.vis.global_.offwidth), int(physics.model.vis.global_.offheight))
    if image_size > limit:
        raise ValueError(
            f"image_size must be an integer in [1, {limit}] (the task's offscreen buffer), got {image_size}"
        )


def _as_context_set(task: str, contexts: ContextsLike, seed: int) -> ContextSet:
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
        if contexts not in CONTEXT_SET_NAMES:
            raise ValueError(f"unknown context set {contexts!r}; allowed names are {list(CONTEXT_SET_NAMES)}")
        return ContextSet.from_name(task, contexts, seed=seed)
    return ContextSet(task, contexts)
