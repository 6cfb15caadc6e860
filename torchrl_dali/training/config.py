"""Every hyper-parameter of a training run in one dataclass, with presets per model size and task.

:func:`make_config` builds a :class:`TrainConfig` in layers, each overriding the one before:

1. the dataclass defaults: the paper's setting (DreamerV3 *small*, batch 16 x 64,
   train ratio 512, imagination horizon 15, ``K = 64``, no action repeat: 1000-step episodes, as the
   authors' CARL path, see ``_paper``);
2. the task: 200K env steps for ``ball_in_cup-catch``, 500K for ``walker-walk`` and ``quadruped-walk``;
3. the preset: ``"paper"`` (nothing more), ``"cpu"`` (a tiny model and a few thousand steps,
   minutes on a laptop CPU), ``"test"`` (a micro model and 40-step episodes, seconds);
4. ``overrides``: ``{"batch_size": 8, "agent.lr_context": 3e-4, "model.deter": 128}`` or the
   command line's ``["batch_size=8", ...]``.

The variant's own switches (context source, integration, λ_cross) come from
:func:`torchrl_dali.modules.variants.get_variant`; the world-model sizes are a
:class:`~torchrl_dali.modules.presets.ModelSize` under ``model.*``, and the
loss / optimiser settings an :class:`~torchrl_dali.agent.AgentConfig` under ``agent.*``.

Everything is validated before any work starts: an unknown variant, task, preset
or key raises a ``ValueError`` that names it and lists what is allowed.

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
    {
        "total_steps",
        "eval_every",
        "eval_episodes",
        "eval_contexts",
        "log_every",
        "checkpoint_every",
        "progress",
        "logger",
        "wandb_project",
        "wandb_online",
        "zero_shot_per_regime",
        "zero_shot_episodes",
        "env_backend",
        "probe_every",
    }
)
#: Optimiser settings that may change on resume too (e.g. a lower learning rate after a NaN / inf stop): the
#: restored optimiser takes the new values and ``config_history.jsonl`` in the run directory records the change.
OPTIMIZER_KEYS = frozenset(
    f"agent.{name}"
    for name in (
        "lr_world_model",
        "lr_context",
        "lr_actor",
        "lr_critic",
        "eps_model",
        "eps_behaviour",
        "clip_model",
        "clip_behaviour",
    )
)
RESUMABLE_KEYS = RESUMABLE_KEYS | OPTIMIZER_KEYS


@dataclass
class TrainConfig:
    """All settings of one run (env steps count agent steps, i.e. after the action repeat).

    Experiment:
        variant, task, modality (``featurized`` / ``pixels``), contexts (training set name:
        ``default``, ``single_0``, ``single_1``, ``double``), context_seed (seed of the sampled
        set), seed (env, initial states, context draws, network init, sampling), preset (recorded).
    Environment:
        action_repeat (1, as the authors' CARL path; the ``cpu`` and ``test`` presets use 2);
        max_episode_steps (``None``: the task's 1000 control steps / action_repeat; set it to
        truncate episodes, e.g. in tests); num_envs (envs collected from in lockstep by one batched
        policy, 1; env 0 is seeded ``seed``, env ``i`` a seed derived from ``(seed, i)``);
        env_backend (``serial``: TorchRL ``SerialEnv`` in this process, ``parallel``:
        ``ParallelEnv``, one worker process per env; used when ``num_envs > 1``, may change on resume).
    Model:
        model (:class:`ModelSize`, DreamerV3 *small*), window (the context history ``K``, 64),
        agent (:class:`AgentConfig`: context sizes, KL / behaviour settings, learning rates
        incl. the context encoder's ``lr_context`` = α_g, gradient clips), compile (``none``: eager;
        ``steps`` / ``update``: :meth:`Agent.compile`, opt-in; ``update`` took about 6 min to compile on a
        2-core CPU; compiled random draws differ from eager ones;
        ``update+cudagraphs``: CUDA only, the compiled update recorded as a CUDA graph).
    Schedule (Algorithm 1):
        total_steps (``None``: per task, :data:`TASK_STEPS`; a multiple of ``num_envs`` episodes),
        prefill_episodes (``S`` random-policy seed episodes, 5; with several envs rounded up to a
        multiple of ``num_envs``), frames_per_batch (env steps of all envs between two update phases;
        ``None``: ``num_envs`` times the largest divisor of the episode length up to 100; each env
        collects ``frames_per_batch / num_envs`` steps, which must divide the episode length),
        batch_size (``B`` = 16),
        sequence_length (``L`` = 64 world-model steps; a replay slice adds the K - 1 steps of
        window history, :meth:`Agent.sample_length`), train_ratio (replayed world-model steps per
        env step, 512: ``train_ratio / (B * L)`` updates per env step), pretrain_updates (an
        extra burst right after the prefill, 0).
    Replay:
        replay_capacity (``None``: total_steps, nothing is ever overwritten),
        replay_storage (``memory``: ``LazyTensorStorage``; ``memmap``: ``LazyMemmapStorage``
        under the run directory, for long runs).
    Evaluation:
        eval_every (env steps between evaluations on the training contexts; 0: never),
        eval_episodes (per context), eval_contexts (how many training contexts),
        zero_shot_per_regime / zero_shot_episodes (the final zero-shot evaluation of
        ``examples/train.py``: contexts per regime of the evaluation grid, episodes each),
        probe_every (env steps between two probes of ``ĉ`` on recent replay episodes,
        :mod:`~torchrl_dali.training.context_monitor`; ``None``: ``eval_every``, or ``log_every`` when
        that is 0, for DALI variants, off for the others; 0: off; may change on resume).
    Logging and checkpoints:
        logger (``csv``, ``tensorboard``, ``wandb``, ``none``), wandb_project,
        wandb_online (``False``: wandb runs offline unless you opt in), log_every (env steps),
        checkpoint_every (env steps; 0: only at the end), progress (progress bar), device (of the agent and
        the updates: ``cpu``, ``cuda``, ``cuda:<i>``, ``mps``; it must exist on this machine, see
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

    # ------------------------------------------------------------ derived values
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

    # ------------------------------------------------------------ (de)serialisation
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
        model = data.pop("model", None)
        agent = data.pop("agent", None)
        config = cls(**data)
        if isinstance(agent, Mapping) and "cross_context_weight" not in agent:
            # Written before the encoder study's defaults: a χ run trained with Eq. 2's weight 1 on L_cross's
            # ĉ-term and L_FD at the segment end (now 0.1 and every step by default); keep what it trained with.
            weight = agent.get("lambda_cross")
            if get_variant(config.variant).lambda_cross if weight is None else weight:
                agent = {**agent, "cross_context_weight": 1.0}
                if agent.get("fd_targets") is None:
                    agent["fd_targets"] = "end"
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
        keys = sorted(set(mine) | set(theirs))
        return {k: (mine.get(k), theirs.get(k)) for k in keys if mine.get(k) != theirs.get(k)}

    # ------------------------------------------------------------ validation
    def validate(self, *, check_device: bool = True) -> TrainConfig:
        """Checks every value (names, ranges, divisibility); returns ``self``.

        Args:
            check_device: also check that ``device`` exists on this machine
                (:func:`~torchrl_dali.devices.resolve_device`; ``False``: only that it is a device
                name, e.g. to read the config of a CUDA run on a CPU machine).

        Raises:
            ValueError: the first bad value, with what is allowed.
        """
        get_variant(self.variant)
        task_features(self.task)
        _choice("modality", self.modality, MODALITIES)
        _choice("contexts", self.contexts, CONTEXT_SET_NAMES)
        _choice("logger", self.logger, LOGGERS)
        _choice("replay_storage", self.replay_storage, REPLAY_STORAGES)
        _choice("env_backend", self.env_backend, ENV_BACKENDS)
        _choice("compile", self.compile, COMPILE_SCOPES)
        if self.preset not in PRESETS:
            _choice("preset", self.preset, tuple(PRESETS))
        if self.probe_every and not get_variant(self.variant).learns_context:  # (its range: config_checks)
            raise ValueError(
                f"probe_every={self.probe_every}: the context probe watches an inferred ĉ, which variant "
                f"{self.variant!r} does not have; use probe_every=0 (or none) with it"
            )
        if not isinstance(self.model, ModelSize):
            raise ValueError(f"model must be a ModelSize, got {type(self.model).__name__}")
        if not isinstance(self.agent, AgentConfig):
            raise ValueError(f"agent must be an AgentConfig, got {type(self.agent).__name__}")
        check_ranges(self)  # every numeric / boolean field, model.* and agent.* included
        get_preset(self.model)  # deter divisible by blocks
        _check_device(self.device, available=check_device)
        if check_device and self.compile in CUDA_COMPILE_SCOPES and not self.device.startswith("cuda"):
            raise ValueError(f"compile={self.compile!r} needs a CUDA device (CUDA graphs); device is {self.device!r}")
        if self.total_steps is None:
            self.total_steps = TASK_STEPS[self.task]
        n = self.num_envs
        if self.frames_per_batch is None:
            self.frames_per_batch = n * max(
                d for d in range(1, min(100, self.episode_length) + 1) if self.episode_length % d == 0
            )
        episode = self.episode_length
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
    # The dataclass defaults. Control rate: the paper does not state one, and the authors' CARL path has no
    # frame skip (github.com/frankroeder/DALI @ 34374fb: contextual_mbrl/dreamer/envs.py lines 307-310 send
    # `carl_*` tasks to make_carl_env, and create_wrapped_carl_env, lines 567-603, passes CARL's env, one
    # dm_control step per action, straight to dreamerv3.wrap_env, dreamerv3_compat/dreamerv3/train.py
    # lines 183-202, which repeats nothing; the `repeat: 2` of contextual_mbrl/dreamer/configs.yaml line 54
    # only reaches the plain `dmc_*` suite). Hence action_repeat = 1 and 1000-step episodes (docs/index.md).
    return {}


def _cpu(task: str) -> dict[str, Any]:
    # A tiny model and a short run: minutes on a laptop CPU (examples/train.py --preset cpu).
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
    return {
        "action_repeat": 2,
        "model": get_preset("tiny", deter=32, hidden=32, stoch=4, classes=4, cnn_depth=4, blocks=4, num_bins=41),
        "window": 4,
        "agent.encoder_hidden": 16,
        "agent.horizon": 5,
        "agent.lr_world_model": 1e-3,
        "agent.lr_context": 1e-3,
        "agent.lr_actor": 1e-3,
        "agent.lr_critic": 1e-3,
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
    get_variant(variant)
    task_features(task)
    if preset not in PRESETS:
        _choice("preset", preset, tuple(PRESETS))
    if overrides is None:
        overrides = {}
    elif not isinstance(overrides, Mapping):
        overrides = parse_overrides(overrides)
    config = TrainConfig(variant=variant, task=task, modality=modality, contexts=contexts, seed=seed, preset=preset)
    layers = [PRESETS[preset](task), dict(overrides)]
    for layer in layers:
        for key, value in layer.items():
            _set(config, key, value)
    return config.validate()


def apply_overrides(config: TrainConfig, overrides: Mapping[str, Any] | Sequence[str]) -> TrainConfig:
    """``config`` with ``overrides`` applied (in place) and validated (see :func:`make_config`)."""
    if not isinstance(overrides, Mapping):
        overrides = parse_overrides(overrides)
    for key, value in overrides.items():
        _set(config, key, value)
    return config.validate()


def load_config_file(path: str | os.PathLike, *, check_device: bool = True) -> TrainConfig:
    """The validated :class:`TrainConfig` a run directory's ``config.json`` holds (``check_device``:
    as in :meth:`TrainConfig.validate`; off to read a CUDA run's config on a CPU machine).

    Raises:
        ValueError: the message names the file: unreadable, not JSON, or not a valid config.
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
    result = {}
    for item in items:
        if "=" not in item:
            raise ValueError(f"override {item!r} must look like key=value (e.g. batch_size=8)")
        key, value = item.split("=", 1)
        result[key.strip()] = value.strip()
    return result


def _set(config: TrainConfig, key: str, value: Any) -> None:
    """Sets a (dotted) key, parsing text values by the field's type."""
    if key in ("model", "agent") and not isinstance(value, str):
        setattr(config, key, value)
        return
    if "." in key:
        head, name = key.split(".", 1)
        targets = {"model": ModelSize, "agent": AgentConfig}
        if head not in targets:
            _unknown("config key", key, TrainConfig)
        cls = targets[head]
        hints = typing.get_type_hints(cls)
        if name not in hints or name not in {f.name for f in dataclasses.fields(cls)}:
            _unknown(f"{head} key", name, cls, prefix=f"{head}.")
        parsed = _parse(key, value, hints[name])
        setattr(config, head, dataclasses.replace(getattr(config, head), **{name: parsed}))
        return
    hints = typing.get_type_hints(TrainConfig)
    if key not in {f.name for f in dataclasses.fields(TrainConfig)}:
        _unknown("config key", key, TrainConfig)
    setattr(config, key, _parse(key, value, hints[key]))


def _parse(key: str, value: Any, hint: Any) -> Any:
    if not isinstance(value, str):
        return value
    args = typing.get_args(hint) or (hint,)
    text = value.strip()
    if type(None) in args and text.lower() in ("none", "null"):
        return None
    for kind in args:
        if kind is bool:
            if text.lower() in ("true", "1", "yes", "on"):
                return True
            if text.lower() in ("false", "0", "no", "off"):
                return False
        elif kind is int:
            try:
                return int(text.replace("_", ""))
            except ValueError:
                continue
        elif kind is float:
            try:
                return float(text)
            except ValueError:
                continue
        elif kind is str:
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
        if isinstance(value, Mapping):
            flat.update(_flatten(value, f"{prefix}{key}."))
        else:
            flat[prefix + key] = value
    return flat


def _check_device(device: Any, *, available: bool) -> None:
    from torchrl_dali.devices import resolve_device

    if not isinstance(device, str):
        raise ValueError(f"device must be a string such as 'cpu' or 'cuda', got {device!r}")
    if available:
        resolve_device(device)
    else:
        import torch

        try:
            torch.device(device)
        except RuntimeError as error:
            raise ValueError(f"invalid device {device!r}: {error}") from None
