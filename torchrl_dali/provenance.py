"""Where a result came from: this package's version and commit, the libraries, the machine.

Training records :func:`code_provenance` in ``config_history.jsonl``; ``evaluate`` and ``analyse`` append a
line per invocation to ``<out>/provenance.jsonl`` (:func:`append_provenance`). ``commit`` and ``dirty`` (tracked
files differ from it) come from git in a checkout of this package, else ``None`` (an installed wheel).

>>> record = code_provenance()
>>> sorted(record) == sorted(PROVENANCE_KEYS), record["commit"] is None or len(record["commit"]) == 40
(True, True)
"""

from __future__ import annotations

import json
import os
import platform
import subprocess
import time
from pathlib import Path
from typing import Any

__all__ = ["PROVENANCE_KEYS", "PROVENANCE_FILE", "append_provenance", "code_provenance", "git_state"]

PROVENANCE_FILE = "provenance.jsonl"
#: the keys of :func:`code_provenance`'s record
PROVENANCE_KEYS = tuple(
    "torchrl_dali commit dirty python torch torchrl tensordict platform cpus torch_threads cuda_device".split()
)
#: the checkout this package is imported from, if it is one (``<root>/torchrl_dali/__init__.py``)
_SOURCE_ROOT = Path(__file__).resolve().parents[1]


def git_state(root: str | os.PathLike) -> tuple[str | None, bool | None]:
    """``(commit, dirty)`` of the git checkout at ``root`` itself (not a repository above it), else ``(None, None)``;
    ``dirty``: tracked files differ from the commit."""
    root = Path(root)
    if not (root / ".git").exists():
        return None, None

    def git(*args: str) -> str:
        done = subprocess.run(["git", "-C", str(root), *args], capture_output=True, text=True, timeout=20, check=True)
        return done.stdout.strip()

    try:
        commit = git("rev-parse", "HEAD")
        dirty = bool(git("status", "--porcelain", "--untracked-files=no"))
    except (OSError, subprocess.SubprocessError):  # no git, a broken checkout, a hung call
        return None, None
    return commit, dirty


def code_provenance() -> dict[str, Any]:
    """This process's code and machine (the keys of :data:`PROVENANCE_KEYS`)."""
    import tensordict
    import torch
    import torchrl

    from torchrl_dali import __version__  # (the root's constant; its lazy names sit above this leaf)

    commit, dirty = git_state(_SOURCE_ROOT) if (_SOURCE_ROOT / "pyproject.toml").exists() else (None, None)
    cuda = torch.cuda.get_device_name() if torch.cuda.is_available() else None
    return {
        "torchrl_dali": __version__,
        "commit": commit,
        "dirty": dirty,
        "python": platform.python_version(),
        "torch": torch.__version__,
        "torchrl": torchrl.__version__,
        "tensordict": tensordict.__version__,
        "platform": platform.platform(),
        "cpus": os.cpu_count(),
        "torch_threads": torch.get_num_threads(),
        "cuda_device": cuda,
    }


def append_provenance(out_dir: str | os.PathLike, command: str, **details: Any) -> Path:
    """Appends ``{"command", "time", **details, "code": code_provenance()}`` to ``out_dir/provenance.jsonl``."""
    path = Path(out_dir) / PROVENANCE_FILE
    line = {"command": command, "time": time.strftime("%Y-%m-%dT%H:%M:%S%z"), **details, "code": code_provenance()}
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "a") as handle:
        handle.write(json.dumps(line, default=str) + "\n")
    return path
