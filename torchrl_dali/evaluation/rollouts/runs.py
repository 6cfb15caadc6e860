"""Loading trained runs for evaluation: the agent of a run directory or checkpoint, validated before any episode.

A run directory (``config.json`` + ``checkpoints/state.pt``), its ``checkpoints/`` folder or a ``state.pt``
itself (its stored config is used); every problem is a :class:`RunLoadError` naming the file.
"""

from __future__ import annotations

import hashlib
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch
from torch import nn

from torchrl_dali._constants import CHECKPOINT_DIR, STATE_FILES

__all__ = [
    "RunLoadError",
    "LoadedRun",
    "load_run",
    "resolve_run_paths",
    "training_logs",
    "weights_digest",
    "initial_agent",
    "initial_context_group",
    "initial_context_encoder",
]

CONFIG_FILE = "config.json"
STATE_FILE, PREVIOUS_FILE = STATE_FILES


class RunLoadError(ValueError):
    """A run or checkpoint that cannot be evaluated; the message names the file and the problem.

    Examples:
        >>> from torchrl_dali.evaluation import RunLoadError, load_run
        >>> try:
        ...     load_run("runs/no-such-run")
        ... except RunLoadError as error:  # a ValueError
        ...     print(error)
        runs/no-such-run: no such run directory or checkpoint file
    """


@dataclass
class LoadedRun:
    """A trained agent (``agent``, its ``config``) and where it came from (``path``, the run directory; the
    ``state_path`` loaded), its ``label`` in the results table and the checkpoint's progress ``counters``.

    Examples:
        >>> from torchrl_dali.evaluation import load_run
        >>> from torchrl_dali.testing import trained_run
        >>> run = load_run(trained_run(), label="mine")
        >>> run.variant, run.task, run.modality, run.env_steps, run.label, run.state_path.name
        ('dali-s', 'ball_in_cup-catch', 'featurized', 80, 'mine', 'state.pt')
    """

    path: Path
    state_path: Path
    config: Any
    agent: Any
    label: str
    counters: dict[str, Any] = field(default_factory=dict)

    @property
    def variant(self) -> str:
        return self.config.variant

    @property
    def task(self) -> str:
        return self.config.task

    @property
    def modality(self) -> str:
        return self.config.modality

    @property
    def seed(self) -> int:
        return int(self.config.seed)

    @property
    def env_steps(self) -> int:
        return int(self.counters.get("env_steps", 0))


def initial_agent(run: LoadedRun):
    """A new agent of ``run``'s config at the weights a new run starts from (built and seeded as
    :class:`~torchrl_dali.training.Training` does), on the run's device; the caller's random states are kept."""
    import random

    import numpy as np

    from torchrl_dali.training.loop import seeded_env_and_agent

    states = random.getstate(), np.random.get_state()
    try:
        with torch.random.fork_rng(devices=[]):
            env, agent = seeded_env_and_agent(run.config, device=run.agent.device)
            env.close()
    finally:
        random.setstate(states[0])
        np.random.set_state(states[1])
    return agent


def initial_context_group(run: LoadedRun):
    """``(context source, forward model)`` of ``run`` at the weights a new run of its config starts from.

    The parameters are :func:`initial_agent`'s; the buffers (the moving statistics of the encoder's tokens and
    of the forward model's inputs and targets, which no gradient trains) are the run's, so only what training φ
    learnt is undone (a run with ``agent.freeze_context`` gets its own group back). In eval mode; the caller's
    random states are kept. Raises a ``ValueError`` for a variant that infers no context.
    """
    agent = run.agent
    if agent.forward_model is None or not hasattr(agent.context, "encoder"):
        raise ValueError(f"variant {run.variant!r} infers no context: it has no context encoder")
    initial = initial_agent(run)
    with torch.no_grad():
        for own_module, trained_module in (
            (initial.context, agent.context),
            (initial.forward_model, agent.forward_model),
        ):
            for own, trained in zip(own_module.buffers(), trained_module.buffers(), strict=True):
                own.copy_(trained)
    return initial.context.eval(), initial.forward_model.eval()


def initial_context_encoder(run: LoadedRun):
    """The context encoder of :func:`initial_context_group`: probing its ĉ on the trained agent's episodes is the
    baseline of an identification claim (``torchrl-dali analyse probe --initial-encoder``)."""
    return initial_context_group(run)[0].encoder


def resolve_run_paths(path: str | os.PathLike) -> tuple[Path, Path, Path | None]:
    """``(run_dir, state_path, config_path or None)`` of a run directory, its checkpoint folder or a ``state.pt``."""
    path = Path(path)
    if not path.exists():
        raise RunLoadError(f"{path}: no such run directory or checkpoint file")
    if path.is_file():
        if path.suffix != ".pt":
            raise RunLoadError(f"{path}: not a checkpoint; pass a run directory or its checkpoints/state.pt")
        return path.parent, path, None
    if path.name == CHECKPOINT_DIR and (path / STATE_FILE).exists() and not (path / CONFIG_FILE).exists():
        path = path.parent
    state_path = path / CHECKPOINT_DIR / STATE_FILE
    config_path = path / CONFIG_FILE
    if not config_path.is_file():
        hint = (
            f"; pass {state_path} itself to use the config stored in the checkpoint"
            if state_path.is_file()
            else " (is this a run directory written by examples/train.py?)"
        )
        raise RunLoadError(f"{path}: incomplete run directory, missing {CONFIG_FILE}{hint}")
    if not state_path.is_file():
        hint = _previous_hint(state_path) or (
            "(the run wrote none yet: train it longer, or until its first checkpoint_every)"
        )
        raise RunLoadError(f"{path}: no checkpoint, missing {CHECKPOINT_DIR}/{STATE_FILE} {hint}")
    return path, state_path, config_path


def _previous_hint(state_path: Path) -> str:
    """Where ``state.pt`` is missing or bad but the previous generation is there: how to evaluate that one instead.

    Not taken on its own (training's resume does): an evaluation of an older agent than the one asked for would
    look like the final agent's.
    """
    previous = state_path.with_name(PREVIOUS_FILE)
    if state_path.name != STATE_FILE or not previous.is_file():
        return ""
    return f"(the previous generation {previous} is there: pass it to evaluate that one)"


def _read_state(state_path: Path) -> dict[str, Any]:
    from torchrl_dali.training.checkpoint import READABLE_FORMATS, CheckpointError, read_file

    try:
        state = read_file(state_path)  # (training's --resume reports unreadable files with the same message)
    except CheckpointError as error:
        raise RunLoadError(f"{error} {_previous_hint(state_path)}".rstrip()) from None
    if not isinstance(state, dict) or "modules" not in state or "config" not in state:
        keys = sorted(state)[:8] if isinstance(state, dict) else type(state).__name__
        raise RunLoadError(f"{state_path}: not a torchrl_dali training checkpoint (it holds {keys})")
    if state.get("format_version") not in READABLE_FORMATS:
        raise RunLoadError(
            f"{state_path}: checkpoint format {state.get('format_version')!r}, "
            f"this version reads {list(READABLE_FORMATS)}"
        )
    return state


def _read_config(config_path: Path | None, state: dict[str, Any], state_path: Path):
    from torchrl_dali.training.config import RESUMABLE_KEYS, TrainConfig, load_config_file

    try:
        saved = TrainConfig.from_dict(state["config"], check_device=False)  # (a CUDA run loads on a CPU machine)
    except (ValueError, TypeError) as error:
        raise RunLoadError(f"{state_path}: invalid run config: {error}") from None
    if config_path is None:
        return saved, state_path
    try:
        config = load_config_file(config_path, check_device=False)
    except ValueError as error:  # (the message names the file)
        raise RunLoadError(str(error)) from None
    differ = {k: v for k, v in saved.differences(config).items() if k not in RESUMABLE_KEYS}
    if differ:
        raise RunLoadError(
            f"{config_path} and {state_path} describe different runs (checkpoint, config.json): {differ}"
        )
    return config, config_path


def _checkpointed_modules(agent) -> nn.ModuleDict:
    """The modules whose weights a checkpoint's ``"modules"`` entry holds (every trained network, once)."""
    return nn.ModuleDict(
        {"world_model_loss": agent.world_model_loss, "actor_loss": agent.actor_loss, "value_loss": agent.value_loss}
    )


def weights_digest(agent) -> str:
    """The first 16 hex digits of the SHA-256 of an agent's checkpointed tensors (name, dtype, shape, bytes).

    The same trained agent gives the same digest wherever its checkpoint lies; any other weights give another.
    Resumed evaluations use it to refuse mixing two agents under one label.
    """
    digest = hashlib.sha256()
    for name, tensor in sorted(_checkpointed_modules(agent).state_dict().items()):
        flat = tensor.detach().to("cpu").contiguous().reshape(-1)
        digest.update(f"{name}|{flat.dtype}|{tuple(tensor.shape)}|".encode())
        digest.update(flat.view(torch.uint8).numpy().tobytes())
    return digest.hexdigest()[:16]


def load_run(
    path: str | os.PathLike,
    *,
    task: str | None = None,
    modality: str | None = None,
    variant: str | None = None,
    label: str | None = None,
    device: str | torch.device = "cpu",
) -> LoadedRun:
    """The trained agent of a run directory, checkpoint folder or ``state.pt`` (see the module docstring).

    ``task``, ``modality``, ``variant``: what the evaluation expects (``None``: anything); ``label``: the run's
    name in the results table (default: its variant); ``device``: where the agent goes (default the CPU).

    Examples:
        >>> from torchrl_dali.evaluation import load_run
        >>> from torchrl_dali.testing import trained_run
        >>> run = load_run(trained_run(), task="ball_in_cup-catch")  # the test preset's micro DALI-S
        >>> run.agent.policy.inferred, run.config.preset
        (True, 'test')
        >>> load_run(trained_run(), variant="dreamer-dr")
        Traceback (most recent call last):
        ...
        torchrl_dali.evaluation.rollouts.runs.RunLoadError: ...
    """
    from torchrl_dali.devices import resolve_device
    from torchrl_dali.training.loop import build_agent, build_env

    device = resolve_device(device)
    run_dir, state_path, config_path = resolve_run_paths(path)
    state = _read_state(state_path)
    config, where = _read_config(config_path, state, state_path)
    for name, asked in (("task", task), ("modality", modality), ("variant", variant)):
        if asked is not None and getattr(config, name) != asked:
            raise RunLoadError(
                f"{where}: the run was trained on {name} {getattr(config, name)!r}, but the evaluation asks for "
                f"{name} {asked!r}"
            )
    env = build_env(config)
    try:
        agent = build_agent(config, env, device=device, compile=False)
    finally:
        env.close()
    try:
        _checkpointed_modules(agent).load_state_dict(state["modules"])
    except (RuntimeError, KeyError) as error:
        first = str(error).splitlines()[0][:300]
        raise RunLoadError(f"{state_path}: the weights do not fit the agent its config builds: {first}") from None
    for module in (agent.policy, agent.world_model_loss, agent.actor_loss, agent.value_loss):
        module.eval()
    return LoadedRun(run_dir, state_path, config, agent, label or config.variant, dict(state.get("counters", {})))


def training_logs(run: LoadedRun | str | os.PathLike, name: str = "train/episode_return") -> Path | None:
    """The CSV logger file of a scalar under the run directory (``logs/scalars/<name>.csv``), or ``None``."""
    run_dir = run.path if isinstance(run, LoadedRun) else Path(run)
    path = run_dir / "logs" / "scalars" / f"{name}.csv"
    return path if path.is_file() and path.stat().st_size > 0 else None
