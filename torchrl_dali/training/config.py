"""Every hyper-parameter of a training run in one dataclass, with presets per model size.

:func:`make_config` builds a :class:`TrainConfig` in layers, each overriding the one before: the
dataclass defaults (the paper's setting: DreamerV3 *small*, batch 16 x 64, train ratio 512, ``K = 64``,
1000-step episodes), the task's budget (:data:`TASK_STEPS`), the preset (``"paper"``: nothing more,
``"cpu"``: a tiny model, minutes on a laptop CPU, ``"test"``: a micro model, seconds) and ``overrides``
(``{"batch_size": 8, "agent.lr_context": 3e-4}`` or the command line's ``["batch_size=8", ...]``).
The world-model sizes are a :class:`~torchrl_dali.modules.presets.ModelSize` under ``model.*``, the
loss / optimiser settings an :class:`~torchrl_dali.agent.AgentConfig` under ``agent.*``. Everything is
validated before any work: an unknown name or a bad value raises a ``ValueError`` naming it and what is allowed.

>>> from torchrl_dali.training.config import make_config
>>> cfg = make_config("dali-s-x", "walker-walk", preset="cpu", overrides=["batch_size=8", "agent.horizon=10"])
>>> cfg.batch_size, cfg.agent.horizon, cfg.model.deter, cfg.total_steps
(8, 10, 64, 2500)
>>> cfg.updates_per_env_step  # train_ratio / (batch_size * sequence_length)
0.5
>>> make_config("dali-s-x", "walker-walk", overrides=["batch_sise=8"])
Traceback (most recent call last):
...
ValueError: unknown config key 'batch_sise'; allowed keys are ...
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import typing
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from torchrl_dali._constants import TRAIN_PRESETS
from torchrl_dali.agent import AgentConfig
from torchrl_dali.envs.contexts import CONTEXT_SET_NAMES, task_features
from torchrl_dali.envs.factory import DMC_CONTROL_STEPS, MODALITIES
from torchrl_dali.modules.presets import ModelSize, get_preset
from torchrl_dali.modules.variants import get_variant
from torchrl_dali.training.config_checks import check_ranges

__all__ = [
    "TrainConfig",
    "PRESETS",
    "TASK_STEPS",
    "LOGGERS",
    "make_config",
    "parse_overrides",
    "apply_overrides",
    "DMC_CONTROL_STEPS",
    "RESUMABLE_KEYS",
    "OPTIMIZER_KEYS",
    "load_config_file",
]

#: Env steps of a full training run per task (the paper's budgets; quadruped as walker).
TASK_STEPS = {"ball_in_cup-catch": 200_000, "walker-walk": 500_000, "quadruped-walk": 500_000}
LOGGERS = ("csv", "tensorboard", "wandb", "none")
REPLAY_STORAGES = ("memory", "memmap")
#: How ``num_envs > 1`` envs run: in turn in this process (TorchRL ``SerialEnv``) or one worker process each
#: (``ParallelEnv``); both feed one batched policy through one ``Collector`` and give the same data.
ENV_BACKENDS = ("serial", "parallel")
#: ``Agent.compile`` scopes a run may use ("none": eager; "update+cudagraphs": CUDA only).
COMPILE_SCOPES = ("none", "steps", "update", "update+cudagraphs")
CUDA_COMPILE_SCOPES = ("update+cudagraphs",)
#: Keys that may change when a run is resumed (everything else must match the saved config).
RESUMABLE_KEYS = frozenset(
    "total_steps eval_every eval_episodes eval_contexts log_every checkpoint_every progress logger wandb_project "
    "wandb_online zero_shot_per_regime zero_shot_episodes env_backend probe_every".split()
)
#: Optimiser settings that may change on resume too (e.g. a lower learning rate after a NaN / inf stop): the
#: restored optimiser takes the new values and ``config_history.jsonl`` in the run directory records the change.
OPTIMIZER_KEYS = frozenset(
    f"agent.{name}"
    for name in "lr_world_model lr_context lr_actor lr_critic eps_model eps_behaviour clip_model clip_behaviour".split()
)
RESUMABLE_KEYS = RESUMABLE_KEYS | OPTIMIZER_KEYS


@dataclass
class TrainConfig:
    """All settings of one run (env steps count agent steps, i.e. after the action repeat).

    Experiment:
        variant, task, modality (``featurized`` / ``pixels``), contexts (training set: ``default``,
        ``single_0``, ``single_1``, ``double``), context_seed (of the sampled set), seed (env, initial
        states, context draws, network init, sampling), preset (recorded).
    Environment:
        action_repeat (1, as the authors' CARL path; ``cpu`` / ``test``: 2); max_episode_steps (``None``: the
        task's 1000 control steps / action_repeat); num_envs (envs collected in lockstep by one batched policy;
        env ``i > 0`` gets a seed derived from ``(seed, i)``); env_backend (``serial``: TorchRL ``SerialEnv``,
        ``parallel``: ``ParallelEnv``, a worker process per env; may change on resume).
    Model:
        model (:class:`ModelSize`, DreamerV3 *small*), window (the context history ``K``, 64), agent
        (:class:`AgentConfig`: context sizes, KL / behaviour settings, learning rates incl. ``lr_context`` = α_g,
        gradient clips), compile (``none``: eager; ``steps`` / ``update``: :meth:`Agent.compile`, opt-in, slow to
        compile on a CPU, compiled random draws differ from eager ones; ``update+cudagraphs``: CUDA only).
    Schedule (Algorithm 1):
        total_steps (``None``: :data:`TASK_STEPS`; a multiple of ``num_envs`` episodes), prefill_episodes (``S``
        random-policy episodes, 5, rounded up to a multiple of ``num_envs``), frames_per_batch (env steps of all
        envs between two update phases; ``None``: ``num_envs`` times the largest divisor of the episode length up
        to 100; ``frames_per_batch / num_envs`` must divide the episode length), batch_size (``B`` = 16),
        sequence_length (``L`` = 64 world-model steps; a slice adds the K - 1 steps of window history),
        train_ratio (replayed world-model steps per env step, 512), pretrain_updates (a burst after the prefill, 0).
    Replay:
        replay_capacity (``None``: total_steps), replay_storage (``memory`` or ``memmap`` under the run directory).
    Evaluation:
        eval_every (env steps between evaluations on the training contexts; 0: never), eval_episodes (per
        context), eval_contexts (how many), zero_shot_per_regime / zero_shot_episodes (the final zero-shot
        evaluation of ``torchrl-dali train``), probe_every (env steps between probes of ``ĉ``,
        :mod:`~torchrl_dali.training.context_monitor`; ``None``: ``eval_every``, or ``log_every`` when that is 0,
        for DALI variants, off for the others; 0: off; may change on resume).
    Logging and checkpoints:
        logger (``csv``, ``tensorboard``, ``wandb``, ``none``), wandb_project, wandb_online (``False``: offline),
        log_every (env steps), checkpoint_every (env steps; 0: only at the end), progress (progress bar), device
        (of the agent and updates: ``cpu``, ``cuda``, ``cuda:<i>``, ``mps``; it must exist here,
        :func:`~torchrl_dali.devices.resolve_device`; envs and replay stay on the CPU).

    Examples:
        Build one with :func:`make_config` (it validates); the dataclass defaults are the paper's:

        >>> from torchrl_dali.training import TrainConfig, make_config
        >>> paper = TrainConfig()
        >>> paper.batch_size, paper.sequence_length, paper.train_ratio, paper.updates_per_env_step
        (16, 64, 512.0, 0.5)
        >>> cpu = make_config("dali-s-x", "walker-walk", preset="cpu")
        >>> cpu.model.deter, cpu.window, cpu.updates_per_env_step, cpu.total_steps
        (64, 32, 0.25, 2500)
        >>> TrainConfig.from_dict(cpu.to_dict()) == cpu  # what config.json holds
        True
    """

    variant: str = "dali-s-x"
    task: str = "ball_in_cup-catch"
    modality: str = "featurized"
    contexts: str = "double"
    context_seed: int = 0
    seed: int = 0
    preset: str = "paper"
    action_repeat: int = 1
    max_episode_steps: int | None = None
    num_envs: int = 1
    env_backend: str = "serial"
    model: ModelSize = field(default_factory=lambda: get_preset("small"))
    window: int = 64
    agent: AgentConfig = field(default_factory=AgentConfig)
    compile: str = "none"
    total_steps: int | None = None
    prefill_episodes: int = 5
    frames_per_batch: int | None = None
    batch_size: int = 16
    sequence_length: int = 64
    train_ratio: float = 512.0
    pretrain_updates: int = 0
    replay_capacity: int | None = None
    replay_storage: str = "memory"
    eval_every: int = 10_000
    eval_episodes: int = 1
    eval_contexts: int = 5
    zero_shot_per_regime: int = 3
    zero_shot_episodes: int = 2
    probe_every: int | None = None
    logger: str = "csv"
    wandb_project: str = "torchrl_dali"
    wandb_online: bool = False
    log_every: int = 2_000
    checkpoint_every: int = 10_000
    progress: bool = True
    device: str = "cpu"

    @property
    def episode_length(self) -> int:
        """Env steps of one episode (the task's time limit, or ``max_episode_steps``)."""
        full = math.ceil(DMC_CONTROL_STEPS / self.action_repeat)
        return full if self.max_episode_steps is None else min(full, self.max_episode_steps)

    @property
    def prefill_steps(self) -> int:
        """Env steps of the random-policy seed episodes (whole rounds of ``num_envs`` episodes)."""
        return -(-self.prefill_episodes // self.num_envs) * self.num_envs * self.episode_length

    @property
    def probe_interval(self) -> int:
        """Env steps between two probes of ``ĉ`` (``probe_every`` resolved; 0: off)."""
        if self.probe_every is not None:
            return self.probe_every
        return (self.eval_every or self.log_every) if get_variant(self.variant).learns_context else 0

    @property
    def updates_per_env_step(self) -> float:
        """``train_ratio / (batch_size * sequence_length)`` (paper: 512 / (16 * 64) = 0.5)."""
        return self.train_ratio / (self.batch_size * self.sequence_length)

    def to_dict(self) -> dict[str, Any]:
        """A JSON-friendly nested dict (``model`` and ``agent`` as dicts)."""
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, data: Mapping[str, Any], *, check_device: bool = True) -> TrainConfig:
        """The inverse of :meth:`to_dict` (validated; ``check_device``: as in :meth:`validate`).

        Raises:
            ValueError: an unknown key at any level, a part that is not a mapping, or a bad value.
        """
        if not isinstance(data, Mapping):
            raise ValueError(f"a run config must be a mapping of keys to values, got {type(data).__name__}")
        data = dict(data)
        _check_keys("config key", data, cls)
        model, agent = data.pop("model", None), data.pop("agent", None)
        config = cls(**data)
        if isinstance(agent, Mapping) and "cross_context_weight" not in agent:
            # Written before the encoder study's defaults: a χ run trained with Eq. 2's weight 1 on L_cross's
            # ĉ-term and L_FD at the segment end (now 0.1 and every step by default); keep what it trained with.
            weight = agent.get("lambda_cross")
            if get_variant(config.variant).lambda_cross if weight is None else weight:
                agent = {**agent, "cross_context_weight": 1.0}
                if agent.get("fd_targets") is None:
                    agent["fd_targets"] = "end"
        if isinstance(agent, Mapping) and "fd_context" not in agent and get_variant(config.variant).learns_context:
            # Written before the held-ĉ default: its L_FD read each transition's own window (Eq. 1).
            agent = {**agent, "fd_context": "window"}
        if isinstance(agent, Mapping) and "cross_context" not in agent:
            # Written before the held-ĉ L_cross default: its L_cross paired each step's own ĉ with z (Eq. 2).
            weight = agent.get("lambda_cross")
            if get_variant(config.variant).lambda_cross if weight is None else weight:
                agent = {**agent, "cross_context": "window"}
        if isinstance(agent, Mapping) and "lean" in agent:
            # Written before the lean stack was retired (issue 27): it computed TorchRL's path's values.
            agent = {key: value for key, value in agent.items() if key != "lean"}
        for key, part, part_cls in (("model", model, ModelSize), ("agent", agent, AgentConfig)):
            if part is None:
                continue
            if not isinstance(part, Mapping):
                raise ValueError(f"{key} must be a mapping of {key}.<field> values, got {part!r}")
            _check_keys(f"{key} key", part, part_cls)
            setattr(config, key, part_cls(**part))
        return config.validate(check_device=check_device)

    def differences(self, other: TrainConfig) -> dict[str, tuple[Any, Any]]:
        """``{dotted key: (self's value, other's value)}`` where the two configs differ."""
        mine, theirs = _flatten(self.to_dict()), _flatten(other.to_dict())
        return {
            k: (mine.get(k), theirs.get(k)) for k in sorted(set(mine) | set(theirs)) if mine.get(k) != theirs.get(k)
        }

    def validate(self, *, check_device: bool = True) -> TrainConfig:
        """Checks every value (names, ranges, divisibility); fills in the ``None`` defaults; returns ``self``.

        Args:
            check_device: also check that ``device`` exists on this machine (``False``: only that it is a
                device name, e.g. to read the config of a CUDA run on a CPU machine).

        Raises:
            ValueError: the first bad value, with what is allowed.
        """
        get_variant(self.variant)
        task_features(self.task)
        for name, allowed in (("modality", MODALITIES), ("contexts", CONTEXT_SET_NAMES), ("logger", LOGGERS),
                              ("replay_storage", REPLAY_STORAGES), ("env_backend", ENV_BACKENDS),
                              ("compile", COMPILE_SCOPES), ("preset", tuple(PRESETS))):  # fmt: skip
            _choice(name, getattr(self, name), allowed)
        if self.probe_every and not get_variant(self.variant).learns_context:  # (its range: config_checks)
            raise ValueError(
                f"probe_every={self.probe_every}: the context probe watches an inferred ĉ, which variant "
                f"{self.variant!r} does not have; use probe_every=0 (or none) with it"
            )
        for name, kind in (("model", ModelSize), ("agent", AgentConfig)):
            if not isinstance(getattr(self, name), kind):
                raise ValueError(f"{name} must be a {kind.__name__}, got {type(getattr(self, name)).__name__}")
        check_ranges(self)  # every numeric / boolean field, model.* and agent.* included
        get_preset(self.model)  # deter divisible by blocks
        _check_device(self.device, available=check_device)
        if check_device and self.compile in CUDA_COMPILE_SCOPES and not self.device.startswith("cuda"):
            raise ValueError(f"compile={self.compile!r} needs a CUDA device (CUDA graphs); device is {self.device!r}")
        if self.total_steps is None:
            self.total_steps = TASK_STEPS[self.task]
        n, episode = self.num_envs, self.episode_length
        if self.frames_per_batch is None:
            self.frames_per_batch = n * max(d for d in range(1, min(100, episode) + 1) if episode % d == 0)
        if self.frames_per_batch % n:
            raise ValueError(
                f"frames_per_batch={self.frames_per_batch} must be a multiple of num_envs={n} "
                f"(each env collects frames_per_batch / num_envs steps per batch)"
            )
        if episode % (self.frames_per_batch // n):
            per_env = "" if n == 1 else f" / num_envs={n} = {self.frames_per_batch // n}"
            raise ValueError(
                f"frames_per_batch={self.frames_per_batch}{per_env} must divide the episode length {episode} "
                f"(checkpoints and the prefill end on episode boundaries)"
            )
        if self.total_steps % (n * episode):
            what = f"the episode length {episode}" if n == 1 else f"num_envs={n} episodes of {episode} steps"
            raise ValueError(f"total_steps={self.total_steps} must be a multiple of {what}")
        if self.total_steps <= self.prefill_steps:
            raise ValueError(
                f"total_steps={self.total_steps} must exceed the prefill of {self.prefill_episodes} episodes "
                f"({self.prefill_steps} steps)"
            )
        if self.replay_capacity is not None and self.replay_capacity < self.prefill_steps:
            raise ValueError(
                f"replay_capacity={self.replay_capacity} cannot hold the {self.prefill_steps} prefill steps"
            )
        return self


# ---------------------------------------------------------------- presets
def _paper(task: str) -> dict[str, Any]:
    # The dataclass defaults: action repeat 1, as the authors' CARL path (no frame skip there: docs/index.md).
    return {}


def _cpu(task: str) -> dict[str, Any]:
    # A tiny model and a short run: minutes on a laptop CPU (torchrl-dali train --preset cpu).
    return {
        "action_repeat": 2,  # kept from before the paper preset's change to 1: not yet measured per CPU-second
        "model": get_preset("tiny"),
        "window": 32,
        "agent.encoder_hidden": 64,
        "agent.lr_world_model": 3e-4,
        "agent.lr_context": 1e-3,  # the encoder study (docs/results/encoder_learning/README.md)
        "agent.lr_actor": 1e-4,
        "agent.lr_critic": 1e-4,
        "agent.imagination_starts": 128,  # of the 16 x 32 posterior states: ~1.9x faster updates
        "batch_size": 16,
        "sequence_length": 32,
        "train_ratio": 128.0,  # 0.25 updates per env step: more data per update (bench_learning)
        "total_steps": 2_500,
        "prefill_episodes": 2,
        "frames_per_batch": 100,
        "eval_every": 0,
        "eval_contexts": 2,
        "log_every": 500,
        "checkpoint_every": 1_000,
        "zero_shot_per_regime": 2,
        "zero_shot_episodes": 1,
    }


def _test(task: str) -> dict[str, Any]:
    # A micro model on 40-step episodes: a few seconds per run (tests).
    rates = {f"agent.lr_{name}": 1e-3 for name in ("world_model", "context", "actor", "critic")}
    return {
        "action_repeat": 2,
        "model": get_preset("tiny", deter=32, hidden=32, stoch=4, classes=4, cnn_depth=4, blocks=4, num_bins=41),
        "window": 4,
        "agent.encoder_hidden": 16,
        "agent.horizon": 5,
        **rates,
        "max_episode_steps": 40,
        "batch_size": 4,
        "sequence_length": 8,
        "train_ratio": 16.0,
        "total_steps": 200,
        "prefill_episodes": 1,
        "frames_per_batch": 20,
        "eval_every": 0,
        "eval_contexts": 1,
        "log_every": 40,
        "checkpoint_every": 80,
        "logger": "none",
        "progress": False,
        "zero_shot_per_regime": 1,
        "zero_shot_episodes": 1,
    }


#: preset name -> function of the task giving overrides.
PRESETS: dict[str, Callable[[str], dict[str, Any]]] = dict(zip(TRAIN_PRESETS, (_paper, _cpu, _test), strict=True))


# ---------------------------------------------------------------- building
def make_config(
    variant: str = "dali-s-x",
    task: str = "ball_in_cup-catch",
    *,
    modality: str = "featurized",
    contexts: str = "double",
    preset: str = "paper",
    seed: int = 0,
    overrides: Mapping[str, Any] | Sequence[str] | None = None,
) -> TrainConfig:
    """The validated config of a run: defaults, then task, preset, the arguments and ``overrides``.

    Args:
        variant, task, modality, contexts, seed: as in :class:`TrainConfig`.
        preset: ``"paper"``, ``"cpu"`` or ``"test"``.
        overrides: ``{"dotted.key": value}`` or ``["dotted.key=value", ...]`` (values parsed from
            text by the field's type: ``none``, ``true`` / ``false``, numbers).

    Raises:
        ValueError: unknown variant, task, preset, modality, context set or key, or a bad value.

    Examples:
        >>> from torchrl_dali.training import make_config
        >>> cfg = make_config("dali-d-x", "walker-walk", preset="test", overrides={"batch_size": 2, "agent.horizon": 3})
        >>> cfg.variant, cfg.batch_size, cfg.agent.horizon, cfg.total_steps
        ('dali-d-x', 2, 3, 200)
        >>> make_config("dali-s-x", "walker-walk", overrides=["agent.gamma=2"])
        Traceback (most recent call last):
        ...
        ValueError: agent.gamma must be a number in (0, 1] ...
    """
    _choice("preset", preset, tuple(PRESETS))  # (the rest: validate, at the end)
    config = TrainConfig(variant=variant, task=task, modality=modality, contexts=contexts, seed=seed, preset=preset)
    for key, value in PRESETS[preset](task).items():
        _set(config, key, value)
    return apply_overrides(config, overrides or {})


def apply_overrides(config: TrainConfig, overrides: Mapping[str, Any] | Sequence[str]) -> TrainConfig:
    """``config`` with ``overrides`` applied (in place) and validated (see :func:`make_config`)."""
    for key, value in (overrides if isinstance(overrides, Mapping) else parse_overrides(overrides)).items():
        _set(config, key, value)
    return config.validate()


def load_config_file(path: str | os.PathLike, *, check_device: bool = True) -> TrainConfig:
    """The validated :class:`TrainConfig` of a run directory's ``config.json`` (``check_device``: as in
    :meth:`TrainConfig.validate`).

    Raises:
        ValueError: naming the file: unreadable, not JSON, or not a valid config.
    """
    path = Path(path)
    try:
        data = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as error:
        raise ValueError(f"{path}: unreadable config ({error})") from None
    try:
        return TrainConfig.from_dict(data, check_device=check_device)
    except (ValueError, TypeError) as error:
        raise ValueError(f"{path}: invalid run config: {error}") from None


def parse_overrides(items: Sequence[str]) -> dict[str, Any]:
    """``["a=1", "agent.horizon=10"]`` -> ``{"a": "1", "agent.horizon": "10"}`` (values parsed later).

    Raises:
        ValueError: an item without ``=``.
    """
    if bad := [item for item in items if "=" not in item]:
        raise ValueError(f"override {bad[0]!r} must look like key=value (e.g. batch_size=8)")
    return {key.strip(): value.strip() for key, value in (item.split("=", 1) for item in items)}


def _set(config: TrainConfig, key: str, value: Any) -> None:
    """Sets a (dotted) key, parsing text values by the field's type."""
    if key in ("model", "agent") and not isinstance(value, str):
        setattr(config, key, value)
        return
    head, name = key.split(".", 1) if "." in key else ("", key)
    cls = {"": TrainConfig, "model": ModelSize, "agent": AgentConfig}.get(head)
    if cls is None or (not head and name not in {f.name for f in dataclasses.fields(cls)}):
        _unknown("config key", key, TrainConfig)
    if name not in {f.name for f in dataclasses.fields(cls)}:
        _unknown(f"{head} key", name, cls, prefix=f"{head}.")
    parsed = _parse(key, value, typing.get_type_hints(cls)[name])
    if head:
        setattr(config, head, dataclasses.replace(getattr(config, head), **{name: parsed}))
    else:
        setattr(config, key, parsed)


def _parse(key: str, value: Any, hint: Any) -> Any:
    if not isinstance(value, str):
        return value
    args = typing.get_args(hint) or (hint,)
    text = value.strip()
    if type(None) in args and text.lower() in ("none", "null"):
        return None
    for kind in args:
        if kind is bool and text.lower() in ("true", "1", "yes", "on", "false", "0", "no", "off"):
            return text.lower() in ("true", "1", "yes", "on")
        if kind in (int, float):
            try:
                return int(text.replace("_", "")) if kind is int else float(text)
            except ValueError:
                continue
        if kind is str:
            return text
    names = [getattr(a, "__name__", str(a)) for a in args]
    raise ValueError(f"cannot parse {key}={value!r}: expected {' or '.join(names)}")


def _unknown(what: str, key: str, cls, prefix: str = "") -> None:
    allowed = [prefix + f.name for f in dataclasses.fields(cls)]
    if cls is TrainConfig:
        allowed += ["model.<field>", "agent.<field>"]
    raise ValueError(f"unknown {what} {key!r}; allowed keys are {allowed}")


def _check_keys(what: str, data: Mapping[str, Any], cls) -> None:
    fields = {f.name for f in dataclasses.fields(cls)}
    for key in data:
        if key not in fields:
            _unknown(what, key, cls)


def _choice(name: str, value: Any, allowed: Sequence[str]) -> None:
    if value not in allowed:
        raise ValueError(f"unknown {name} {value!r}; allowed values are {list(allowed)}")


def _flatten(data: Mapping[str, Any], prefix: str = "") -> dict[str, Any]:
    flat = {}
    for key, value in data.items():
        flat.update(_flatten(value, f"{prefix}{key}.") if isinstance(value, Mapping) else {prefix + key: value})
    return flat


def _check_device(device: Any, *, available: bool) -> None:
    from torchrl_dali.devices import resolve_device

    if not isinstance(device, str):
        raise ValueError(f"device must be a string such as 'cpu' or 'cuda', got {device!r}")
    if available:
        resolve_device(device)
        return
    import torch

    try:
        torch.device(device)
    except RuntimeError as error:
        raise ValueError(f"invalid device {device!r}: {error}") from None
