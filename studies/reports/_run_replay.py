"""The ĉ of a trained run's stored replay, for the study reports that read it (a copy of the run is opened).

from _run_replay import opened_run, replay_features   # studies/reports/ is on sys.path when a script there runs
"""

from __future__ import annotations

import shutil
import tempfile
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path

import torch

from torchrl_dali.evaluation.rollouts.zero_shot import evaluate
from torchrl_dali.training.config import load_config_file
from torchrl_dali.training.loop import Training


@dataclass
class ReplayFeatures:
    """ĉ ``[E, T, d]`` and the normalised true context ``[E, T, F]`` of the last ``E`` whole episodes."""

    names: list[str]
    features: torch.Tensor
    contexts: torch.Tensor
    env_steps: int

    def describe(self, run_dir: Path) -> str:
        distinct = len(torch.unique(self.contexts[:, 0].round(decimals=6), dim=0))
        episodes, steps = self.features.shape[:2]
        return (
            f"{run_dir.name}: {episodes} episodes x {steps} steps at {self.env_steps} env steps, "
            f"{distinct} distinct contexts"
        )


@contextmanager
def opened_run(run_dir: Path) -> Iterator[Training]:
    """The run resumed from a temporary copy of ``run_dir`` (its agent, replay and counters); the run is not touched."""
    with tempfile.TemporaryDirectory(prefix="run_replay_") as tmp:
        copy = Path(tmp) / run_dir.name
        shutil.copytree(run_dir, copy, ignore=shutil.ignore_patterns("logs", "stdout.log"))
        run = Training(load_config_file(copy / "config.json"), copy, resume=True, evaluate=evaluate)
        try:
            yield run
        finally:
            run.close()


def replay_features(run_dir: Path, max_episodes: int) -> ReplayFeatures:
    """:meth:`~torchrl_dali.training.context_monitor.ContextMonitor.features` of the run's last
    ``max_episodes`` whole episodes, with its trained encoder; the run directory is not touched."""
    with opened_run(run_dir) as run:
        monitor = run.monitor
        episodes = monitor.replay_episodes(run.replay, run.counters.env_steps, run.config, max_episodes)
        features, contexts = monitor.features(episodes)
        return ReplayFeatures(list(monitor.names), features, contexts, run.counters.env_steps)
