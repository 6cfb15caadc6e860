"""The allowed range of every numeric and boolean setting of a run, checked before any work.

:meth:`TrainConfig.validate <torchrl_dali.training.config.TrainConfig.validate>` calls :func:`check_ranges`; a
value out of range raises a ``ValueError`` naming the key, the allowed range and the value. The bounds, where
not obvious: seeds in [0, 2**31 - 1] (NumPy's limit, less the evaluation seeds' offsets); ``action_repeat`` in
[1, 1000] (a DMC episode's control steps); ``agent.gamma`` in (0, 1]; ``agent.unimix`` in [0, 1) (1: a uniform,
untrainable latent); learning rates in (0, 1] (above 1 training diverges at once); Adam ``eps_*`` in (0, 1]
(0 divides 0 by 0 for a parameter without gradient); gradient clips > 0, ``inf`` for none; ``model.num_bins``
>= 2 (two-hot needs two bins).

>>> from torchrl_dali.training.config import make_config
>>> make_config("dali-s", "walker-walk", preset="test", overrides=["agent.gamma=2"])
Traceback (most recent call last):
...
ValueError: agent.gamma must be a number in (0, 1] (the discount factor), got 2.0
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import Any

__all__ = ["Bound", "TRAIN_BOUNDS", "AGENT_BOUNDS", "MODEL_BOUNDS", "check_ranges"]

SEED_MAX = 2**31 - 1


@dataclass(frozen=True)
class Bound:
    """``low <= value <= high`` (``<`` where open; ``None``: unbounded, but a float stays finite unless
    ``high`` is ``inf``) for an ``int``, ``float`` (ints accepted) or ``bool`` setting, ``None`` too if
    ``optional``; ``note`` says what the setting is."""

    kind: type
    low: float | None = None
    high: float | None = None
    low_open: bool = False
    high_open: bool = False
    optional: bool = False
    note: str = ""

    def describe(self) -> str:
        """``"a positive integer"``, ``"a number in (0, 1]"``, ..."""
        low, high = self.low, self.high
        if self.kind is bool:
            text = "true or false"
        elif self.kind is int and high is None:
            text = {0: "a non-negative integer", 1: "a positive integer"}.get(low, f"an integer >= {low}")
        elif self.kind is int:
            text = f"an integer in [{low}, {high}]"
        elif high is None:
            text = f"a finite number {'>' if self.low_open else '>='} {low:g}"
        else:
            high = "inf" if high == math.inf else f"{high:g}"
            text = f"a number in {'(' if self.low_open else '['}{low:g}, {high}{')' if self.high_open else ']'}"
        text = f"None or {text}" if self.optional else text
        return f"{text} ({self.note})" if self.note else text

    def allows(self, value: Any) -> bool:
        if value is None:
            return self.optional
        if self.kind is bool:
            return isinstance(value, bool)
        if isinstance(value, bool) or not isinstance(value, (int, float) if self.kind is float else int):
            return False
        if math.isnan(value) or (value == math.inf and self.high != math.inf) or value == -math.inf:
            return False
        if self.low is not None and (value <= self.low if self.low_open else value < self.low):
            return False
        return self.high is None or (value < self.high if self.high_open else value <= self.high)

    def check(self, name: str, value: Any) -> None:
        """Raises ``ValueError`` naming ``name``, the allowed range and ``value`` if ``value`` is out of it."""
        if not self.allows(value):
            raise ValueError(f"{name} must be {self.describe()}, got {value!r}")


def _int(low: int, high: int | None = None, **kwargs) -> Bound:
    return Bound(int, low, high, **kwargs)


def _float(low: float, high: float | None = None, **kwargs) -> Bound:
    return Bound(float, low, high, **kwargs)


_WEIGHT = _float(0, note="a loss weight")


def _each(names: str, bound: Bound) -> dict[str, Bound]:
    return dict.fromkeys(names.split(), bound)


#: Bounds of the top-level :class:`~torchrl_dali.training.config.TrainConfig` fields.
TRAIN_BOUNDS: dict[str, Bound] = {
    **_each("context_seed seed", _int(0, SEED_MAX)),
    "action_repeat": _int(1, 1000),
    **_each("num_envs window prefill_episodes batch_size sequence_length eval_episodes eval_contexts", _int(1)),
    **_each("max_episode_steps total_steps frames_per_batch replay_capacity", _int(1, optional=True)),
    "train_ratio": _float(0, low_open=True),
    **_each("pretrain_updates eval_every zero_shot_per_regime zero_shot_episodes log_every checkpoint_every", _int(0)),
    "probe_every": _int(0, optional=True),
    **_each("wandb_online progress", Bound(bool)),
}

#: Bounds of the :class:`~torchrl_dali.agent.AgentConfig` fields (``agent.*``).
AGENT_BOUNDS: dict[str, Bound] = {
    **_each("context_dim forward_layers horizon", _int(1)),
    **_each("encoder_hidden forward_hidden imagination_starts", _int(1, optional=True)),
    "history": _int(0, optional=True),
    "lambda_cross": _float(0, optional=True, note="the weight of L_cross"),
    "cross_context_weight": _float(0, optional=True, note="the weight of L_cross's ĉ-term"),
    **_each("posterior_context_gradient freeze_context use_reinforce", Bound(bool)),
    "unimix": _float(0, 1, high_open=True),
    **_each("free_bits entropy_bonus", _float(0)),
    **_each("lambda_dynamic lambda_representation slow_critic_regularization", _WEIGHT),
    "gamma": _float(0, 1, low_open=True, note="the discount factor"),
    "lmbda": _float(0, 1, note="the lambda of the lambda-returns"),
    "slow_critic_tau": _float(0, 1, low_open=True),
    **_each("lr_world_model lr_context lr_actor lr_critic", _float(0, 1, low_open=True, note="a learning rate")),
    **_each("eps_model eps_behaviour", _float(0, 1, low_open=True, note="Adam's epsilon")),
    **_each("clip_model clip_behaviour", _float(0, math.inf, low_open=True, note="a gradient-norm clip, inf for none")),
}

#: Bounds of the :class:`~torchrl_dali.modules.presets.ModelSize` fields (``model.*``).
MODEL_BOUNDS: dict[str, Bound] = {
    **_each("deter hidden layers stoch classes cnn_depth blocks dyn_layers context_hidden forward_hidden", _int(1)),
    "posterior_layers": _int(0),
    "num_bins": _int(2, note="two-hot bins"),
}


def check_ranges(config) -> None:
    """Checks every field of ``config`` (a ``TrainConfig``) that has a :class:`Bound`, then the agent's choices
    and their fit to the variant (:func:`~torchrl_dali.agent.check_agent_options`, which ``make_agent`` runs too).

    Raises:
        ValueError: the first value out of its range, e.g. ``agent.gamma must be a number in (0, 1] ..., got 2``.
    """
    for name, bound in TRAIN_BOUNDS.items():
        bound.check(name, getattr(config, name))
    for prefix, part, bounds in (("agent.", config.agent, AGENT_BOUNDS), ("model.", config.model, MODEL_BOUNDS)):
        for name, bound in bounds.items() if dataclasses.is_dataclass(part) else ():  # (else validate names the type)
            bound.check(prefix + name, getattr(part, name))
    from torchrl_dali.agent import AgentConfig, check_agent_options  # (here: the agent imports torch)

    if isinstance(config.agent, AgentConfig):  # (TrainConfig.validate names another type)
        check_agent_options(config.variant, config.agent, prefix="agent.")
