"""Crash-safe checkpoints: two generations of an atomically replaced state file plus immutable replay chunks.

Layout of ``<run_dir>/checkpoints/``: ``state.pt`` (the newest generation: models, optimiser, schedule,
counters, random and env states, and the replay chunks it covers: the commit point), ``state.prev.pt`` (the
generation before it) and ``replay/chunk_<start>_<end>.pt`` (the steps stored in [start, end), written once).
Every file is written to a temporary file beside it, fsync-ed and moved into place with ``os.replace``; a save
writes the new chunk, then the new state, and only then rotates ``state.pt`` to ``state.prev.pt``, so a
process killed at any moment leaves one complete generation. An unreadable ``state.pt`` makes
:meth:`CheckpointManager.load` warn and fall back to ``state.prev.pt`` (whose chunks are a prefix of the
newer one's); chunks no kept generation lists are removed on load. See docs/training.md, "Checkpoint and resume".

>>> import tempfile, torch
>>> from tensordict import TensorDict
>>> manager = CheckpointManager(tempfile.mkdtemp())
>>> steps = TensorDict({"x": torch.arange(4.0)}, [4])
>>> _ = manager.save({"counters": {"env_steps": 4}}, new_steps=[steps])
>>> state = manager.load()
>>> state["counters"]["env_steps"], [len(c) for c in manager.replay_chunks(state)]
(4, [4])
>>> _ = manager.save({"counters": {"env_steps": 8}}, new_steps=[steps])
>>> _ = manager.state_path.write_bytes(b"")  # the newest generation torn (zero bytes)
>>> import warnings
>>> with warnings.catch_warnings(record=True) as caught:
...     warnings.simplefilter("always")
...     manager.load()["counters"]["env_steps"], manager.loaded_path.name
(4, 'state.prev.pt')
>>> "resuming from the previous checkpoint" in str(caught[0].message)
True
"""

from __future__ import annotations

import contextlib
import os
import tempfile
import warnings
from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import Any

import torch
from tensordict import TensorDict, TensorDictBase

from torchrl_dali._constants import STATE_FILES
from torchrl_dali.training.faults import no_space_guard

__all__ = [
    "atomic_save",
    "read_file",
    "CheckpointError",
    "CheckpointManager",
    "FORMAT_VERSION",
    "READABLE_FORMATS",
    "STATE_FILES",
]

#: The format written: 2 adds the mid-episode state of a run stopped by a signal (``"episode"``).
FORMAT_VERSION = 2
#: The formats :meth:`CheckpointManager.load` reads (1: written before the mid-episode state existed).
READABLE_FORMATS = (1, 2)


def _fsync_dir(directory: Path) -> None:
    try:
        fd = os.open(directory, os.O_RDONLY)
    except OSError:  # e.g. directories cannot be opened on this platform
        return
    with contextlib.suppress(OSError):
        os.fsync(fd)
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
    tmp = _write_temp(obj, path)
    try:
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    _fsync_dir(path.parent)
    return path


def _write_temp(obj: Any, path: Path) -> Path:
    """``torch.save(obj)`` to a flushed, ``fsync``-ed temporary file beside ``path`` (removed on failure)."""
    with no_space_guard(path):
        path.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
        try:
            with os.fdopen(fd, "wb") as handle:
                torch.save(obj, handle)
                handle.flush()
                os.fsync(handle.fileno())
        except BaseException:
            if os.path.exists(tmp):
                os.unlink(tmp)
            raise
    return Path(tmp)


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
    """Saves and loads the checkpoint of one run under ``directory`` (two generations, see the module docstring).

    Args:
        directory: the checkpoint directory (created on the first save).

    Attributes:
        loaded_path: the state file the latest :meth:`load` returned (``state.pt``, or ``state.prev.pt`` after a
            fall-back); ``None`` before a load.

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

    STATE, PREVIOUS = STATE_FILES

    def __init__(self, directory: str | Path):
        self.directory = Path(directory)
        self.replay_dir = self.directory / "replay"
        self.chunks: list[str] = []  # committed chunk files of the newest generation, in write order
        self.count = 0  # steps they hold
        self.loaded_path: Path | None = None
        self._rotate = True  # whether state.pt holds a good generation to keep as state.prev.pt at the next save

    @property
    def state_path(self) -> Path:
        """The newest generation's file, ``state.pt``."""
        return self.directory / self.STATE

    @property
    def previous_path(self) -> Path:
        """The previous generation's file, ``state.prev.pt``."""
        return self.directory / self.PREVIOUS

    def exists(self) -> bool:
        """Whether a checkpoint is there (either generation's file)."""
        return self.state_path.is_file() or self.previous_path.is_file()

    def save(self, state: dict[str, Any], new_steps: Sequence[TensorDictBase] = ()) -> Path:
        """Commits ``state`` and the replay steps since the previous save (or load) as the newest generation
        (``state["replay"]``: ``{"count": steps stored so far, "chunks": [file names]}``)."""
        chunks, count = list(self.chunks), self.count
        if new_steps:
            data = torch.cat(list(new_steps), 0) if len(new_steps) > 1 else new_steps[0]
            start, end = count, count + data.shape[0]
            name = f"chunk_{start:012d}_{end:012d}.pt"
            atomic_save({"batch_size": list(data.batch_size), "data": data.to_dict()}, self.replay_dir / name)
            chunks.append(name)
            count = end
        state = dict(state, replay={"count": count, "chunks": chunks}, format_version=FORMAT_VERSION)
        path = self.state_path
        tmp = _write_temp(state, path)
        try:
            if self._rotate and path.is_file():  # (not an unreadable state.pt after a fall-back)
                os.replace(path, self.previous_path)  # here only state.prev.pt is complete: load() falls back
            os.replace(tmp, path)
        except BaseException:
            tmp.unlink(missing_ok=True)
            raise
        _fsync_dir(self.directory)
        self.chunks, self.count, self._rotate = chunks, count, True
        self._remove_orphans(set(chunks))  # (the previous generation's chunks are a prefix of these)
        return path

    def load(self) -> dict[str, Any]:
        """The newest readable generation (onto the CPU); removes orphan chunks and temp files. Warns
        (``RuntimeWarning``, naming both files) when it falls back to ``state.prev.pt``.

        Raises:
            FileNotFoundError: no checkpoint in the directory.
            CheckpointError: no readable generation (naming both files and what is wrong with each).
        """
        if not self.exists():
            raise FileNotFoundError(f"no checkpoint in {self.directory} (expected {self.state_path})")
        try:
            state, self._rotate = self._read(self.state_path), True
            self.loaded_path = self.state_path
        except CheckpointError as newest:
            if not self.previous_path.is_file():
                raise CheckpointError(f"{newest} (and there is no previous generation {self.previous_path})") from None
            try:
                state = self._read(self.previous_path)
            except CheckpointError as previous:
                raise CheckpointError(f"no readable checkpoint in {self.directory}: {newest}; and {previous}") from None
            steps = (state.get("counters") or {}).get("env_steps", "?")
            warnings.warn(
                f"{newest}; resuming from the previous checkpoint {self.previous_path} (env step {steps}) instead "
                f"(the work after it is collected again; the next checkpoint replaces {self.state_path})",
                RuntimeWarning,
                stacklevel=2,
            )
            self._rotate = False  # keep the good generation: the next save overwrites the bad state.pt
            self.loaded_path = self.previous_path
        self.chunks, self.count = list(state["replay"]["chunks"]), int(state["replay"]["count"])
        self._remove_orphans(set(self.chunks))
        return state

    def _read(self, path: Path) -> dict[str, Any]:
        state = read_file(path)
        if not isinstance(state, dict):
            raise CheckpointError(f"{path}: not a torchrl_dali checkpoint (it holds a {type(state).__name__})")
        version = state.get("format_version")
        if version not in READABLE_FORMATS:
            raise CheckpointError(f"{path}: checkpoint format {version!r}, this version reads {list(READABLE_FORMATS)}")
        try:
            list(state["replay"]["chunks"]), int(state["replay"]["count"])
        except (KeyError, TypeError, ValueError):
            raise CheckpointError(f"{path}: the checkpoint has no valid replay list") from None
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

    def _remove_orphans(self, keep: set[str]) -> None:
        for directory in (self.directory, self.replay_dir):
            if not directory.is_dir():
                continue
            for path in directory.iterdir():
                stale_tmp = path.name.startswith(".") and path.name.endswith(".tmp")
                orphan = directory == self.replay_dir and path.suffix == ".pt" and path.name not in keep
                if stale_tmp or orphan:
                    path.unlink(missing_ok=True)
