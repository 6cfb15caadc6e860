"""Contextual DeepMind Control environments (CARL semantics, applied in place).

A context (gravity, string length, actuator strength) is drawn at every reset and written into the live MuJoCo
model; the ground truth travels under ``("context", <name>)`` (docs/envs.md). :func:`run_batched_episodes` runs
whole episodes, many at once, for evaluations and analyses.

Examples:
    >>> from torchrl_dali.envs import make_env
    >>> env = make_env("walker-walk", contexts="double", seed=0)
    >>> td = env.rollout(3)
    >>> td["observation"].shape, td["context", "gravity"].shape
    (torch.Size([3, 24]), torch.Size([3, 1]))
"""

from torchrl_dali.envs import _headless  # noqa: F401  (must precede dm_control)
from torchrl_dali.envs.contexts import (
    CONTEXT_SET_NAMES,
    REGIMES,
    TASKS,
    ContextFeature,
    ContextSet,
    default_context,
    feature_names,
    normalize_context,
    regime,
    task_features,
    validate_context,
)
from torchrl_dali.envs.episodes import EpisodeJob, run_batched_episodes, run_batched_trajectories
from torchrl_dali.envs.factory import DMC_CONTROL_STEPS, MODALITIES, EpisodeEnv, make_env
from torchrl_dali.envs.transforms import CONTEXT_ORDERS, ContextTransform, RenderPixels

__all__ = [
    "CONTEXT_ORDERS",
    "CONTEXT_SET_NAMES",
    "DMC_CONTROL_STEPS",
    "MODALITIES",
    "REGIMES",
    "TASKS",
    "ContextFeature",
    "ContextSet",
    "ContextTransform",
    "EpisodeEnv",
    "EpisodeJob",
    "RenderPixels",
    "default_context",
    "feature_names",
    "make_env",
    "normalize_context",
    "regime",
    "run_batched_episodes",
    "run_batched_trajectories",
    "task_features",
    "validate_context",
]
