"""The local sweep's children: each run in its own process group, none outliving the driver.

Every command starts in a new session (a Ctrl-C in the terminal reaches the driver only, which passes it on)
and, on Linux, asks the kernel (``prctl(PR_SET_PDEATHSIG)``) for a SIGTERM when the driver dies, ``kill -9``
included: ``torchrl-dali train`` then stops at its next checkpoint and a rerun of the sweep finds no orphan.
The driver's first SIGINT / SIGTERM / SIGHUP sends SIGTERM to each running command and waits (no new command
starts); a second one kills their process groups; what an exited command left in its group is killed too.
A command that exits may bring follow-up jobs (``then``), run before those not yet started (the study
evaluates each run as soon as it is trained); jobs of one ``group`` run one at a time.
"""

from __future__ import annotations

import contextlib
import ctypes
import os
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import NamedTuple

__all__ = ["Job", "LocalRuns", "parent_death_signal"]

PR_SET_PDEATHSIG = 1
STOP_SIGNALS = (signal.SIGINT, signal.SIGTERM, signal.SIGHUP)


def parent_death_signal(sig: int = signal.SIGTERM) -> Callable[[], None] | None:
    """A ``preexec_fn`` that has the kernel send ``sig`` to the child when this process dies (Linux);
    ``None`` elsewhere. Safe here: the driver starts its children from one thread."""
    if not sys.platform.startswith("linux"):
        return None
    try:
        prctl = ctypes.CDLL(None, use_errno=True).prctl
    except (OSError, AttributeError):
        return None
    prctl.argtypes = [ctypes.c_int, ctypes.c_ulong, ctypes.c_ulong, ctypes.c_ulong, ctypes.c_ulong]
    parent = os.getpid()

    def preexec() -> None:
        prctl(PR_SET_PDEATHSIG, sig, 0, 0, 0)
        if os.getppid() != parent:  # the driver died before the prctl
            os.kill(os.getpid(), sig)

    return preexec


def _kill_group(pgid: int, sig: int = signal.SIGKILL) -> None:
    with contextlib.suppress(ProcessLookupError, PermissionError):
        os.killpg(pgid, sig)


class Job(NamedTuple):
    """One command; its output is appended to ``run_dir/stdout.log``. At most one job of a ``group`` runs at once."""

    run_dir: Path
    command: list[str]
    group: str | None = None


class LocalRuns:
    """Runs ``(run_dir, command[, group])`` items (:class:`Job` or tuples), ``jobs`` at a time, each appending
    to ``run_dir/stdout.log``; ``say`` gets lines for the user, ``poll``: seconds between checks; ``then(run_dir,
    exit status)`` may return jobs to run next (none after a stop signal). After :meth:`run`, :attr:`codes` maps
    each run_dir to its exit status (negative: killed by that signal), :attr:`stopped_by` is the first stop
    signal or ``None``."""

    def __init__(self, items: Sequence[tuple], jobs: int, say: Callable[[str], None] = print, poll: float = 0.2,
                 then: Callable[[Path, int], Sequence[tuple]] | None = None):  # fmt: skip
        self.items, self.jobs, self.say, self.poll = [Job(*item) for item in items], max(1, jobs), say, poll
        self.then = then
        self.codes: dict[Path, int] = {}
        self.stopped_by: int | None = None
        self._running: dict[Path, tuple[Job, subprocess.Popen]] = {}
        self._signals: list[int] = []

    def _next(self, pending: list[Job]) -> Job | None:
        busy = {job.group for job, _ in self._running.values() if job.group is not None}
        return next((job for job in pending if job.group is None or job.group not in busy), None)

    def _start(self, run_dir: Path, command: list[str]) -> subprocess.Popen:
        run_dir.mkdir(parents=True, exist_ok=True)
        with open(run_dir / "stdout.log", "a") as log:
            return subprocess.Popen(command, stdout=log, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL,
                                    start_new_session=True, preexec_fn=parent_death_signal(signal.SIGTERM))  # fmt: skip

    def _on_signal(self, signum, frame) -> None:
        self._signals.append(signum)
        for _, proc in self._running.values():
            if len(self._signals) > 1:
                _kill_group(proc.pid)
                continue
            with contextlib.suppress(ProcessLookupError):
                proc.send_signal(signal.SIGTERM)

    def run(self) -> LocalRuns:
        pending = list(self.items)
        previous = {}
        if threading.current_thread() is threading.main_thread():
            previous = {sig: signal.signal(sig, self._on_signal) for sig in STOP_SIGNALS}
        told = 0
        try:
            while pending or self._running:
                while len(self._running) < self.jobs and not self._signals and (job := self._next(pending)):
                    pending.remove(job)
                    self._running[job.run_dir] = (job, self._start(job.run_dir, job.command))
                if self._signals and told < len(self._signals):
                    told = len(self._signals)
                    name = signal.Signals(self._signals[-1]).name
                    stopping = f"stopping {len(self._running)} running run(s) at their next checkpoint (again to "
                    stopping += f"kill them); {len(pending)} not started"
                    self.say(f"{name}: {stopping if told == 1 else f'killing {len(self._running)} run(s)'}")
                for run_dir, (_, proc) in list(self._running.items()):
                    code = proc.poll()
                    if code is not None:
                        self.codes[run_dir] = code
                        del self._running[run_dir]
                        _kill_group(proc.pid)  # whatever it left in its group
                        if self.then is not None and not self._signals:
                            pending[:0] = [Job(*item) for item in self.then(run_dir, code)]
                if self._signals and not self._running:
                    break
                time.sleep(self.poll)
        finally:
            for _, proc in self._running.values():  # the driver failed: take the children along
                _kill_group(proc.pid)
                proc.wait()
            for sig, handler in previous.items():
                signal.signal(sig, handler)
        self.stopped_by = self._signals[0] if self._signals else None
        return self
