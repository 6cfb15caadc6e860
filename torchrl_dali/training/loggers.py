"""Loggers (TorchRL's CSV / TensorBoard / wandb loggers) and the progress display of a run.

- ``csv`` (default): TorchRL's :class:`~torchrl.record.loggers.CSVLogger`, ``<run_dir>/logs/scalars/<name>.csv``
  (``step,value`` rows, the env step). Every start drops the rows after the step it starts from
  (:func:`truncate_csv_logs`) and any torn row, so the logs read as one uninterrupted run; a full disk raises
  :class:`~torchrl_dali.training.faults.NoSpaceError` naming the file.
- ``tensorboard``: TorchRL's ``TensorboardLogger``; ``resume_step`` becomes the ``SummaryWriter``'s ``purge_step``.
- ``wandb``: TorchRL's ``WandbLogger``, **offline** unless ``online=True`` (``pip install "torchrl-dali[wandb]"``);
  a resumed run continues the same wandb run id.

>>> import tempfile
>>> run_dir = tempfile.mkdtemp()
>>> logger = make_logger("csv", run_dir)
>>> logger.log_scalar("train/return", 1.0, step=100); logger.log_scalar("train/return", 2.0, step=200)
>>> truncate_csv_logs(run_dir, 150)
1
>>> open(f"{run_dir}/logs/scalars/train/return.csv").read()
'100,1.0\\n'
"""

from __future__ import annotations

import os
import sys
import time
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from torchrl.record.loggers import CSVLogger, Logger, TensorboardLogger

from torchrl_dali._optional import require
from torchrl_dali.training.faults import no_space_guard

__all__ = ["make_logger", "truncate_csv_logs", "Progress", "LOG_DIR"]

LOG_DIR = "logs"


def make_logger(
    kind: str,
    run_dir: str | Path,
    *,
    config: Mapping[str, Any] | None = None,
    project: str = "torchrl_dali",
    online: bool = False,
    run_id: str | None = None,
    resume_step: int | None = None,
) -> Logger | None:
    """A TorchRL logger writing under ``run_dir`` (``None`` for ``kind="none"``).

    Args:
        kind: ``"csv"``, ``"tensorboard"``, ``"wandb"`` or ``"none"``.
        run_dir: the run directory.
        config, project, online, run_id: wandb only: the run's config, the project, sync to the server
            (default: offline), the run id to continue.
        resume_step: tensorboard only: the env step the run continues from; later events are purged.

    Raises:
        ValueError: unknown kind.
        ImportError: the backend is not installed (the message says what to install).
    """
    run_dir = Path(run_dir)
    if kind == "none":
        return None
    if kind == "csv":
        logger = _CSVLogger(exp_name=LOG_DIR, log_dir=str(run_dir))
    elif kind == "tensorboard":
        require("tensorboard")
        purge = None if resume_step is None else resume_step + 1  # (SummaryWriter purges steps >= purge_step)
        logger = _TensorboardLogger(exp_name=LOG_DIR, log_dir=str(run_dir), purge_step=purge)
    elif kind == "wandb":
        require("wandb")
        from torchrl.record.loggers import WandbLogger

        logger = WandbLogger(
            exp_name=run_dir.name,
            offline=not online,
            save_dir=str(run_dir),
            id=run_id,
            project=project,
            resume="allow",
            config=dict(config or {}),
        )
    else:
        raise ValueError(f"unknown logger {kind!r}; allowed values are ['csv', 'tensorboard', 'wandb', 'none']")
    return logger


class _CSVLogger(CSVLogger):
    """TorchRL's CSV logger; a full disk raises :class:`~torchrl_dali.training.faults.NoSpaceError` naming the file."""

    def log_scalar(self, name: str, value: float, step: int | None = None) -> None:
        with no_space_guard(Path(self.experiment.log_dir) / "scalars" / f"{name}.csv"):
            super().log_scalar(name, value, step=step)


class _TensorboardLogger(TensorboardLogger):
    """TorchRL's TensorBoard logger with the ``SummaryWriter``'s ``purge_step`` (a resumed run)."""

    def __init__(self, exp_name: str, log_dir: str, purge_step: int | None = None):
        self._purge_step = purge_step
        super().__init__(exp_name=exp_name, log_dir=log_dir)

    def _create_experiment(self):
        from torch.utils.tensorboard import SummaryWriter

        return SummaryWriter(log_dir=os.path.join(self.log_dir, self.exp_name), purge_step=self._purge_step)


def _row_step(row: str) -> int | None:
    """The step of a complete ``step,value`` row; ``None`` for a torn or foreign one (no newline, bad digits)."""
    parts = row.rstrip("\n").split(",")
    if not row.endswith("\n") or len(parts) != 2:
        return None
    try:
        float(parts[1])
        return int(parts[0])
    except ValueError:
        return None


def truncate_csv_logs(run_dir: str | Path, step: int | None) -> int:
    """Drops the rows logged after env step ``step`` (``None``: every row) from every CSV scalar file, and any
    torn row (a full disk or a kill mid-write); returns the rows dropped.

    Raises:
        NoSpaceError: the disk is full (the files are rewritten atomically: each keeps its old rows or the new).
    """
    root = Path(run_dir) / LOG_DIR / "scalars"
    dropped = 0
    if not root.is_dir():
        return 0
    for path in root.rglob("*.csv"):
        rows = path.read_text(errors="replace").splitlines(keepends=True)
        keep = [
            row for row in rows if step is not None and (row_step := _row_step(row)) is not None and row_step <= step
        ]
        dropped += len(rows) - len(keep)
        if len(keep) != len(rows):
            tmp = path.with_name(f".{path.name}.tmp")
            with no_space_guard(path):
                tmp.write_text("".join(keep))
                os.replace(tmp, path)
    return dropped


class Progress:
    """A progress bar over ``total`` env steps from ``initial`` (tqdm if installed, else a plain line to
    ``stream``, default ``sys.stderr``, every ``interval`` seconds); ``enabled=False`` shows nothing."""

    def __init__(self, total: int, initial: int = 0, *, enabled: bool = True, interval: float = 10.0, stream=None):
        self.total, self.enabled, self.interval = total, enabled, interval
        self.stream = stream if stream is not None else sys.stderr
        self._bar = None
        self._last_line = 0.0
        self._steps = initial
        if enabled:
            try:
                from tqdm.auto import tqdm
            except ImportError:
                tqdm = None
            if tqdm is not None:
                self._bar = tqdm(total=total, initial=initial, unit="step", dynamic_ncols=True, file=self.stream)

    def update(self, env_steps: int, fields: Mapping[str, Any]) -> None:
        """Moves to ``env_steps`` and shows ``fields`` (already formatted or numbers)."""
        if not self.enabled:
            return
        text = {k: (f"{v:.3g}" if isinstance(v, float) else str(v)) for k, v in fields.items()}
        if self._bar is not None:
            self._bar.update(env_steps - self._steps)
            self._bar.set_postfix(text, refresh=False)
        elif time.monotonic() - self._last_line >= self.interval or env_steps >= self.total:
            self._last_line = time.monotonic()
            body = " ".join(f"{k}={v}" for k, v in text.items())
            self.stream.write(f"[{env_steps}/{self.total}] {body}\n")
            self.stream.flush()
        self._steps = env_steps

    def write(self, line: str) -> None:
        """A message line that does not break the bar."""
        if not self.enabled:
            return
        if self._bar is not None:
            self._bar.write(line, file=self.stream)
        else:
            self.stream.write(line + "\n")
            self.stream.flush()

    def close(self) -> None:
        if self._bar is not None:
            self._bar.close()
            self._bar = None
