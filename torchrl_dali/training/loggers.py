"""Loggers (TorchRL's CSV / TensorBoard / wandb loggers) and the progress display of a run.

- ``csv`` (default, needs nothing): TorchRL's :class:`~torchrl.record.loggers.CSVLogger`,
  one ``<run_dir>/logs/scalars/<name>.csv`` file per scalar (``step,value`` rows, the step
  being the env step). On resume, rows after the checkpoint's env step are dropped first
  (:func:`truncate_csv_logs`), so nothing logged after the checkpoint is counted twice.
- ``tensorboard``: TorchRL's :class:`~torchrl.record.loggers.TensorboardLogger` (needs
  ``tensorboard``).
- ``wandb``: TorchRL's :class:`~torchrl.record.loggers.WandbLogger`, **offline** unless
  ``online=True`` (the ``wandb`` extra: ``pip install "torchrl-dali[wandb]"``); a resumed
  run continues the same wandb run id.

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

import sys
import time
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from torchrl.record.loggers import CSVLogger, Logger

from torchrl_dali._optional import require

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
) -> Logger | None:
    """A TorchRL logger writing under ``run_dir`` (``None`` for ``kind="none"``).

    Args:
        kind: ``"csv"``, ``"tensorboard"``, ``"wandb"`` or ``"none"``.
        run_dir: the run directory.
        config: wandb only: the run's config (``run_dir/config.json`` records it for every logger).
        project: the wandb project.
        online: wandb only: sync to the server (default: offline).
        run_id: wandb only: the run id to continue (resume).

    Raises:
        ValueError: unknown kind.
        ImportError: the backend is not installed (the message says what to install).
    """
    run_dir = Path(run_dir)
    if kind == "none":
        return None
    if kind == "csv":
        logger = CSVLogger(exp_name=LOG_DIR, log_dir=str(run_dir))
    elif kind == "tensorboard":
        require("tensorboard")
        from torchrl.record.loggers import TensorboardLogger

        logger = TensorboardLogger(exp_name=LOG_DIR, log_dir=str(run_dir))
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


def truncate_csv_logs(run_dir: str | Path, step: int) -> int:
    """Drops the rows logged after env step ``step`` from every CSV scalar file; returns the rows dropped."""
    root = Path(run_dir) / LOG_DIR / "scalars"
    dropped = 0
    if not root.is_dir():
        return 0
    for path in root.rglob("*.csv"):
        rows = path.read_text().splitlines(keepends=True)
        keep = [row for row in rows if row.strip() and int(float(row.split(",", 1)[0])) <= step]
        dropped += len(rows) - len(keep)
        if len(keep) != len(rows):
            path.write_text("".join(keep))
    return dropped


class Progress:
    """A progress bar over env steps (tqdm if installed, else a plain line every ``interval`` seconds).

    Args:
        total: env steps of the run.
        initial: env steps already done (resume).
        enabled: ``False`` shows nothing.
        interval: seconds between two plain lines (without tqdm).
        stream: where plain lines go (default ``sys.stderr``).
    """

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
