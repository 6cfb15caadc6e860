"""What a resumed run may change, how the change reaches the restored optimiser, and where it is recorded.

A resume's config must equal the checkpoint's except :data:`~torchrl_dali.training.config.RESUMABLE_KEYS`: the
schedule and reporting keys and the optimiser settings (``OPTIMIZER_KEYS``: learning rates, Adam ``eps``,
gradient clips), the usual fix after a NaN / inf stop (``torchrl-dali train --run-dir runs/r --resume --set
agent.lr_world_model=3e-5``). The restored optimiser keeps its moments and step counts but takes the new
hyper-parameters (:func:`load_optimizer_state`). Every session appends a line to
``<run_dir>/config_history.jsonl`` (:func:`record_session`: session, env steps, time, the changes
``{key: [before, after]}`` and the code's provenance, :func:`~torchrl_dali.provenance.code_provenance`); a
fresh start begins a new file.

>>> import torch
>>> net = torch.nn.Linear(2, 1)
>>> saved = torch.optim.Adam(net.parameters(), lr=1e-3).state_dict()
>>> optimizer = torch.optim.Adam(net.parameters(), lr=1e-4)
>>> load_optimizer_state(optimizer, saved)
>>> optimizer.param_groups[0]["lr"]
0.0001
"""

from __future__ import annotations

import json
import os
import time
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import torch

from torchrl_dali.provenance import code_provenance
from torchrl_dali.training.faults import no_space_guard

__all__ = ["HISTORY_FILE", "STATE_KEYS", "resumed_config_changes", "load_optimizer_state", "record_session"]

HISTORY_FILE = "config_history.jsonl"
#: The entries of a training checkpoint ``Training`` needs (besides the replay list the manager checks).
STATE_KEYS = ("config", "counters", "modules", "optimizer", "schedule", "rng", "env", "log", "eval_history")


def resumed_config_changes(state: Mapping[str, Any], state_path: Path, config, run_dir: Path) -> dict[str, list]:
    """The resumable keys on which ``config`` differs from the checkpoint's config: ``{key: [saved, given]}``.

    Raises:
        ValueError: naming ``state_path``: a checkpoint without the entries of a training run, or an invalid
            saved config; or a difference in a key that may not change on resume.
    """
    from torchrl_dali.training.config import RESUMABLE_KEYS, TrainConfig

    missing = [key for key in STATE_KEYS if key not in state]
    if missing:
        raise ValueError(f"{state_path}: not a torchrl_dali training checkpoint (it lacks {missing})")
    try:
        saved = TrainConfig.from_dict(state["config"])
    except (ValueError, TypeError) as error:
        raise ValueError(f"{state_path}: invalid run config in the checkpoint: {error}") from None
    differences = saved.differences(config)
    fixed = {k: v for k, v in differences.items() if k not in RESUMABLE_KEYS}
    if fixed:
        raise ValueError(
            f"cannot resume {run_dir} with another config; differing keys (saved, given): {fixed}. "
            f"Only {sorted(RESUMABLE_KEYS)} may change on resume"
        )
    return {k: list(v) for k, v in differences.items()}


def load_optimizer_state(optimizer: torch.optim.Optimizer, state_dict: Mapping[str, Any]) -> None:
    """``optimizer.load_state_dict(state_dict)`` keeping ``optimizer``'s own hyper-parameters (``lr``, ``eps``,
    ... of each group: the resumed run's config); ``ValueError``: the saved state does not fit."""
    settings = [{k: v for k, v in group.items() if k != "params"} for group in optimizer.param_groups]
    optimizer.load_state_dict(state_dict)
    for group, own in zip(optimizer.param_groups, settings, strict=True):
        group.update(own)


def record_session(run_dir: Path, session: str, env_steps: int, changes: Mapping[str, Any]) -> Path:
    """Appends this session's line to ``run_dir/config_history.jsonl`` (``"start"``: a new file; a full disk:
    ``NoSpaceError``)."""
    path = Path(run_dir) / HISTORY_FILE
    when = time.strftime("%Y-%m-%dT%H:%M:%S%z")
    line = {
        "session": session,
        "env_steps": env_steps,
        "time": when,
        "changes": dict(changes),
        "code": code_provenance(),
    }
    with no_space_guard(path):
        path.parent.mkdir(parents=True, exist_ok=True)
        with open(path, "w" if session == "start" else "a") as handle:
            handle.write(json.dumps(line, default=str) + "\n")
            handle.flush()
            os.fsync(handle.fileno())
    return path
