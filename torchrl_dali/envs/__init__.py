"""Contextual DeepMind Control environments (CARL semantics, applied in place)."""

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
from torchrl_dali.envs.factory import DMC_CONTROL_STEPS, MODALITIES, make_env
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
    "RenderPixels",
    "default_context",
    "feature_names",
    "make_env",
    "normalize_context",
    "regime",
    "task_features",
    "validate_context",
]
