"""One process per run directory: an exclusive ``flock`` on ``<dir>/.lock`` that records its holder.

``Training`` holds its run directory's lock from before it writes anything until ``close()``,
``torchrl-dali train`` for the whole command, and ``evaluate_runs`` its output folder; a second process gets
:class:`RunLockedError` naming the holder (PID, host, start time), and ``torchrl-dali sweep`` reports such a run
as running. The kernel drops the ``flock`` of a killed process; a holder record still present when the lock is
taken means its holder ended without releasing (:attr:`RunLock.taken_over`, and a warning). The lock file stays
in place; forked children share the lock; locks are advisory, and on NFS they span hosts only where the mount
does not keep them local (docs/training.md, "Scale").

>>> import tempfile
>>> folder = tempfile.mkdtemp()
>>> with RunLock(folder, purpose="demo") as lock:
...     lock_holder(folder)["pid"] == os.getpid()
True
>>> lock_holder(folder) is None  # released
True
"""

from __future__ import annotations

import fcntl
import functools
import json
import os
import socket
import time
import warnings
from datetime import datetime, timezone
from pathlib import Path
from typing import Any

__all__ = ["LOCK_FILE", "EXIT_LOCKED", "RunLock", "RunLockedError", "lock_holder", "release_on_error"]

#: The lock file's name inside the locked directory.
LOCK_FILE = ".lock"
#: The exit status of ``torchrl-dali train`` / ``evaluate`` when another process holds the directory.
EXIT_LOCKED = 3


class _Hold:
    """This process's hold on one lock file: the descriptor (closing it drops the flock) and a count."""

    def __init__(self, fd: int):
        self.fd, self.pid, self.count = fd, os.getpid(), 1


# realpath of a lock file -> this process's hold. A process may take its own lock again (the train command
# holds it around Training, which takes it too); the hold ends with the last release.
_HELD: dict[str, _Hold] = {}


class RunLockedError(RuntimeError):
    """The ``directory`` is locked by another process (``holder``: its record, ``pid``, ``host``, ``started``,
    ``purpose``; ``{}`` if unreadable)."""

    def __init__(self, directory: Path, holder: dict[str, Any]):
        self.directory, self.holder = directory, holder
        who = describe(holder) if holder else "another process (no holder recorded)"
        alive = ""
        if holder.get("host") == socket.gethostname() and not _pid_alive(holder.get("pid")):
            alive = f"; PID {holder.get('pid')} has exited, but a process it started still holds the lock"
        super().__init__(
            f"{directory} is in use by {who}{alive}: wait for it to finish or stop it, or use another directory"
        )


def describe(holder: dict[str, Any]) -> str:
    """``"PID 12 on host (training since 2026-01-01T00:00:00+00:00)"``."""
    return (
        f"PID {holder.get('pid', '?')} on {holder.get('host', '?')} "
        f"({holder.get('purpose', '?')} since {holder.get('started', '?')})"
    )


def _pid_alive(pid) -> bool:
    if not isinstance(pid, int) or pid <= 0:
        return False
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # alive, someone else's
        pass
    return True


def _read(fd: int) -> dict[str, Any]:
    os.lseek(fd, 0, os.SEEK_SET)
    text = os.read(fd, 65536).decode(errors="replace")
    try:
        record = json.loads(text) if text.strip() else {}
    except json.JSONDecodeError:
        return {}
    return record if isinstance(record, dict) else {}


class RunLock:
    """An exclusive, non-blocking lock on ``directory`` (created if missing), re-entrant within a process;
    ``purpose`` is recorded for the next process's error; :attr:`taken_over`: the record of a previous holder
    that ended without releasing, or ``None``."""

    def __init__(self, directory: str | os.PathLike, *, purpose: str = "training"):
        self.directory = Path(directory)
        self.path = self.directory / LOCK_FILE
        self.purpose = purpose
        self.taken_over: dict[str, Any] | None = None
        self._key = os.path.realpath(self.path)
        self._hold: _Hold | None = None

    @property
    def held(self) -> bool:
        return self._hold is not None

    def acquire(self) -> RunLock:
        """Takes the lock (a no-op if this object holds it already); ``RunLockedError``: another process holds it."""
        if self._hold is not None:
            return self
        hold = _HELD.get(self._key)
        if hold is not None and hold.pid == os.getpid():  # (a forked child inherits the table, not the hold)
            hold.count += 1
            self._hold = hold
            return self
        self.directory.mkdir(parents=True, exist_ok=True)
        fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o644)
        try:
            for attempt in range(20):
                try:
                    fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
                    break
                except BlockingIOError:
                    holder = _read(fd)
                    # No record yet: a holder between flock and write, or lock_holder's short probe.
                    if holder or attempt == 19:
                        raise RunLockedError(self.directory, holder) from None
                    time.sleep(0.05)
            previous = _read(fd)
            if previous:
                self.taken_over = previous
                warnings.warn(
                    f"{self.directory}: taking over the lock of {describe(previous)}, which ended without "
                    f"releasing it (killed or crashed)",
                    RuntimeWarning,
                    stacklevel=2,
                )
            started = datetime.now(timezone.utc).isoformat(timespec="seconds")
            record = {"pid": os.getpid(), "host": socket.gethostname(), "started": started, "purpose": self.purpose}
            os.ftruncate(fd, 0)
            os.pwrite(fd, json.dumps(record).encode(), 0)
            os.fsync(fd)
        except BaseException:
            os.close(fd)
            raise
        self._hold = _HELD[self._key] = _Hold(fd)
        return self

    def release(self) -> None:
        """Gives this object's hold back; the process's last hold frees the lock (also when collected)."""
        hold, self._hold = self._hold, None
        if hold is None or hold.pid != os.getpid():
            return
        hold.count -= 1
        if hold.count > 0:
            return
        if _HELD.get(self._key) is hold:
            del _HELD[self._key]
        try:
            os.ftruncate(hold.fd, 0)  # an empty record: released cleanly
        finally:
            os.close(hold.fd)  # drops the flock

    def __enter__(self) -> RunLock:
        return self.acquire()

    def __exit__(self, *exc) -> None:
        self.release()

    def __del__(self):
        try:
            self.release()
        except Exception:  # interpreter shutdown
            pass


def lock_holder(directory: str | os.PathLike) -> dict[str, Any] | None:
    """The record of the process holding ``directory``'s lock (this one's too), or ``None``; creates nothing."""
    path = Path(directory) / LOCK_FILE
    hold = _HELD.get(os.path.realpath(path))
    if hold is not None and hold.pid == os.getpid():
        return _read(hold.fd)
    try:
        fd = os.open(path, os.O_RDONLY)
    except FileNotFoundError:
        return None
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_SH | fcntl.LOCK_NB)
        except BlockingIOError:
            return _read(fd)
        fcntl.flock(fd, fcntl.LOCK_UN)
        return None
    finally:
        os.close(fd)


def release_on_error(init):
    """Wraps an ``__init__`` that takes a :class:`RunLock` into ``self._run_lock``: if the rest of it raises,
    the lock is released at once (not whenever the half-built object is collected)."""

    @functools.wraps(init)
    def wrapper(self, *args, **kwargs):
        try:
            init(self, *args, **kwargs)
        except BaseException:
            lock = getattr(self, "_run_lock", None)
            if lock is not None:
                lock.release()
            raise

    return wrapper
