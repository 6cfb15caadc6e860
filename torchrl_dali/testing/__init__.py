"""Helpers for tests, benchmarks and examples: synthetic replay samples that need no MuJoCo, and a trained micro run."""

from __future__ import annotations

import atexit
import functools
import shutil
import tempfile
from pathlib import Path

import torch
from tensordict import TensorDict

__all__ = ["random_sequences", "trained_run"]


@functools.cache
def trained_run(variant: str = "dali-s", task: str = "ball_in_cup-catch", total_steps: int = 80) -> Path:
    """The directory of a ``test``-preset run (``variant``, ``task``, ``total_steps`` env steps: a multiple of its
    40-step episodes), trained in seconds on first use, returned again by later calls (treat it as read-only)
    and removed at exit: for examples and tests that need a trained run (:func:`~torchrl_dali.evaluation.load_run`).

    Examples:
        >>> from torchrl_dali.testing import trained_run
        >>> run_dir = trained_run()
        >>> (run_dir / "config.json").is_file(), (run_dir / "checkpoints" / "state.pt").is_file()
        (True, True)
        >>> trained_run() == run_dir  # trained once
        True
    """
    from torchrl_dali.training import Training, make_config

    root = Path(tempfile.mkdtemp(prefix="torchrl_dali_run_"))
    atexit.register(shutil.rmtree, root, ignore_errors=True)
    config = make_config(variant, task, preset="test", overrides={"total_steps": total_steps})
    run = Training(config, root / f"{task}_{variant}")
    try:
        run.run()
    finally:
        run.close()
    return root / f"{task}_{variant}"


def random_sequences(
    batch: int,
    time: int,
    *,
    obs_dim: int = 24,
    action_dim: int = 6,
    boundary: int | None = None,
    context: bool = True,
    seed: int = 0,
) -> TensorDict:
    """Random featurized walker-like sequences ``[batch, time]`` (walker-walk's 24 / 6 dims by default).

    A new episode starts at ``boundary`` (``is_init``; ``done`` the step before; ``None``: the middle);
    ``context``: with ground-truth ``("context", ...)`` entries (gravity 7, actuator strength 0.8); ``seed``:
    of the observations, actions and rewards.

    Examples:
        >>> from torchrl_dali.testing import random_sequences
        >>> sample = random_sequences(4, 16, boundary=8)
        >>> sample["observation"].shape, sample["action"].shape, sample["context", "gravity"][0, 0]
        (torch.Size([4, 16, 24]), torch.Size([4, 16, 6]), tensor([7.]))
        >>> bool(sample["next", "done"][:, 7].all()), bool(sample["is_init"][:, 8].all())
        (True, True)
    """
    g = torch.Generator().manual_seed(seed)
    boundary = time // 2 if boundary is None else boundary
    obs = torch.randn(batch, time + 1, obs_dim, generator=g)
    is_init = torch.zeros(batch, time, 1, dtype=torch.bool)
    done = torch.zeros(batch, time, 1, dtype=torch.bool)
    is_init[:, boundary], done[:, boundary - 1] = True, True
    data = {
        "observation": obs[:, :-1],
        "action": torch.rand(batch, time, action_dim, generator=g) * 2 - 1,
        "is_init": is_init,
        "next": {
            "observation": obs[:, 1:],
            "reward": torch.rand(batch, time, 1, generator=g),
            "done": done,
            "terminated": torch.zeros(batch, time, 1, dtype=torch.bool),
        },
    }
    if context:
        values = {"gravity": torch.full((batch, time, 1), 7.0), "actuator_strength": torch.full((batch, time, 1), 0.8)}
        data["context"], data["next"]["context"] = values, dict(values)
    return TensorDict(data, [batch, time])
