"""Crash-safe checkpoints: one atomically replaced state file plus immutable replay chunks.

Layout of ``<run_dir>/checkpoints/``::

    state.pt                      models, optimiser, schedule, counters, RNG and env draw state,
                                  and the list of replay chunks it covers (the commit point)
    replay/chunk_<start>_<end>.pt the steps stored in [start, end), written once, never changed

Every file is written to a temporary file in the same directory, flushed,
``fsync``-ed and moved into place with ``os.replace`` (then the directory is
``fsync``-ed): a process killed at any moment leaves either the old or the new
``state.pt``, never a torn one. A checkpoint first writes the chunk of the steps
collected since the previous one, then the state that lists it; a chunk that no
state lists (the process died in between) is ignored and removed on the next load.
Replay is thus saved incrementally (each step once), and restored by extending a
fresh buffer with the chunks in order, which reproduces its storage and write cursor.

>>> import tempfile, torch
>>> from tensordict import TensorDict
>>> manager = CheckpointManager(tempfile.mkdtemp())
>>> steps = TensorDict({"x": torch.arange(4.0)}, [4])
>>> _ = manager.save({"counters": {"env_steps": 4}}, new_steps=[steps])
>>> state = manager.load()
>>> state["counters"]["env_steps"], [len(c) for c in manager.replay_chunks(state)]
(4, [4])
"""

from __future__ import annotations

import os
import tempfile
from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import Any

import torch
from tensordict import TensorDict, TensorDictBase

from torchrl_dali.training.faults import no_space_guard

__all__ = ["atomic_save", "read_file", "CheckpointError", "CheckpointManager", "FORMAT_VERSION"]

FORMAT_VERSION = 1


def _fsync_dir(directory: Path) -> None:
    try:
        fd = os.open(directory, os.O_RDONLY)
    except OSError:  # e.g. directories cannot be opened on this platform
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


class CheckpointError(ValueError):
    """A checkpoint or replay chunk that cannot be read; the message names the file and the problem."""


def atomic_save(obj: Any, path: str | Path) -> Path:
    """``torch.save(obj, path)`` atomically: temp file in the same directory, fsync, ``os.replace``.

    Raises:
        NoSpaceError: the disk is full (:mod:`~torchrl_dali.training.faults`); ``path`` is left as it was.

    Examples:
        >>> import os, tempfile
        >>> import torch
        >>> from torchrl_dali.training import atomic_save
        >>> path = atomic_save({"step": 3}, os.path.join(tempfile.mkdtemp(), "sub", "state.pt"))
        >>> torch.load(path)
        {'step': 3}
        >>> sorted(os.listdir(path.parent))  # no temporary file left behind
        ['state.pt']
    """
    path = Path(path)
    with no_space_guard(path):
        path.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
        try:
            with os.fdopen(fd, "wb") as handle:
                torch.save(obj, handle)
                handle.flush()
                os.fsync(handle.fileno())
            os.replace(tmp, path)
        except BaseException:
            if os.path.exists(tmp):
                os.unlink(tmp)
            raise
    _fsync_dir(path.parent)
    return path


def read_file(path: str | Path, what: str = "checkpoint") -> Any:
    """``torch.load(path, weights_only=True)`` onto the CPU, every failure a :class:`CheckpointError` naming ``path``.

    Raises:
        CheckpointError: a missing, truncated or foreign file (random bytes, a pickle that is not plain tensors).
    """
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"{path}: missing {what} file")
    try:
        return torch.load(path, weights_only=True, map_location="cpu")
    except Exception as error:  # truncated zip, not a torch file, unpickling refused, ...
        first = (str(error).splitlines() or [""])[0][:200]
        raise CheckpointError(
            f"{path}: unreadable {what} ({type(error).__name__}: {first}); "
            f"the file is truncated or not a torchrl_dali {what}"
        ) from None


class CheckpointManager:
    """Saves and loads the checkpoint of one run under ``directory``.

    Args:
        directory: the checkpoint directory (created on the first save).

    Examples:
        >>> import tempfile
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from torchrl_dali.training import CheckpointManager
        >>> directory = tempfile.mkdtemp()
        >>> steps = TensorDict({"observation": torch.arange(4.0).unsqueeze(-1)}, [4])
        >>> _ = CheckpointManager(directory).save({"env_steps": 4}, [steps])  # the state and the new replay steps
        >>> manager = CheckpointManager(directory)  # e.g. in the resuming process
        >>> state = manager.load()
        >>> state["env_steps"], state["replay"]["count"]
        (4, 4)
        >>> [chunk["observation"].squeeze(-1) for chunk in manager.replay_chunks(state)]
        [tensor([0., 1., 2., 3.])]
    """

    STATE = "state.pt"

    def __init__(self, directory: str | Path):
        self.directory = Path(directory)
        self.replay_dir = self.directory / "replay"
        self.chunks: list[str] = []  # committed chunk files, in write order
        self.count = 0  # steps they hold

    @property
    def state_path(self) -> Path:
        return self.directory / self.STATE

    def exists(self) -> bool:
        """Whether a committed checkpoint is there."""
        return self.state_path.is_file()

    def save(self, state: dict[str, Any], new_steps: Sequence[TensorDictBase] = ()) -> Path:
        """Commits ``state`` and the replay steps collected since the previous save (or load).

        ``state["replay"]`` is filled in: ``{"count": steps stored so far, "chunks": [file names]}``.
        """
        chunks, count = list(self.chunks), self.count
        if new_steps:
            data = torch.cat(list(new_steps), 0) if len(new_steps) > 1 else new_steps[0]
            start, end = count, count + data.shape[0]
            name = f"chunk_{start:012d}_{end:012d}.pt"
            atomic_save({"batch_size": list(data.batch_size), "data": data.to_dict()}, self.replay_dir / name)
            chunks.append(name)
            count = end
        state = dict(state, replay={"count": count, "chunks": chunks}, format_version=FORMAT_VERSION)
        path = atomic_save(state, self.state_path)
        self.chunks, self.count = chunks, count
        self._remove_orphans(set(chunks))
        return path

    def load(self) -> dict[str, Any]:
        """The committed state (``torch.load(weights_only=True)``, onto the CPU); removes orphan chunks and temp files.

        Raises:
            FileNotFoundError: no checkpoint in the directory.
            CheckpointError: an unreadable file (truncated, random bytes), or a checkpoint of another format
                version or without its replay list.
        """
        if not self.exists():
            raise FileNotFoundError(f"no checkpoint in {self.directory} (expected {self.state_path})")
        state = read_file(self.state_path)
        if not isinstance(state, dict):
            what = type(state).__name__
            raise CheckpointError(f"{self.state_path}: not a torchrl_dali checkpoint (it holds a {what})")
        version = state.get("format_version")
        if version != FORMAT_VERSION:
            raise CheckpointError(
                f"{self.state_path}: checkpoint format {version!r}, this version reads {FORMAT_VERSION}"
            )
        try:
            self.chunks, self.count = list(state["replay"]["chunks"]), int(state["replay"]["count"])
        except (KeyError, TypeError, ValueError):
            raise CheckpointError(f"{self.state_path}: the checkpoint has no valid replay list") from None
        self._remove_orphans(set(self.chunks))
        return state

    def replay_chunks(self, state: dict[str, Any]) -> Iterator[TensorDictBase]:
        """The stored steps of ``state``, chunk by chunk in write order."""
        for name in state["replay"]["chunks"]:
            path = self.replay_dir / name
            chunk = read_file(path, "replay chunk")
            try:
                yield TensorDict.from_dict(chunk["data"], batch_size=chunk["batch_size"])
            except (KeyError, TypeError, ValueError, RuntimeError) as error:
                what = f"{type(error).__name__}: {error}"
                raise CheckpointError(f"{path}: not a torchrl_dali replay chunk ({what})") from None

    # ------------------------------------------------------------------ helpers
    def _remove_orphans(self, keep: set[str]) -> None:
        for directory in (self.directory, self.replay_dir):
            if not directory.is_dir():
                continue
            for path in directory.iterdir():
                stale_tmp = path.name.startswith(".") and path.name.endswith(".tmp")
                orphan = directory == self.replay_dir and path.suffix == ".pt" and path.name not in keep
                if stale_tmp or orphan:
                    path.unlink(missing_ok=True)
