"""The torch thread count the commands use when the user does not choose one.

torch's default (one thread per core) made a tiny model's policy stepping 11-15x slower than one
thread on a loaded 2-core machine, and the whole ``cpu``-preset job 2.7x slower (874 s against 330 s):
the small matrix products of the ``test`` / ``cpu`` presets and of evaluation gain nothing from
intra-op threads and lose a lot when the cores are shared. So: one thread for those, torch's default
for ``paper``; an explicit ``--threads`` or ``OMP_NUM_THREADS`` wins.

Library code changes no global state. :func:`~torchrl_dali.agent.make_agent` calls
:func:`warn_if_oversubscribed`, which warns once per process when the agent is on the CPU, has fewer
than :data:`SMALL_MODEL_PARAMETERS` parameters, no thread count was chosen (``OMP_NUM_THREADS``,
:func:`set_threads`), and torch would use more threads than :func:`free_cpus` (rounded, at least 1).
``benchmarks/bench_threads.py --compose-loss`` measures the cost.

>>> from torchrl_dali.threads import default_threads
>>> default_threads("cpu"), default_threads("paper"), default_threads(None)
(1, None, 1)
"""

from __future__ import annotations

import math
import os
import warnings

__all__ = [
    "SMALL_MODEL_PARAMETERS",
    "SMALL_PRESETS",
    "ThreadOversubscriptionWarning",
    "default_threads",
    "free_cpus",
    "set_threads",
    "warn_if_oversubscribed",
]

#: Presets whose models are small enough that one thread is the fastest on a shared CPU.
SMALL_PRESETS = ("test", "cpu")


def default_threads(preset: str | None) -> int | None:
    """The thread count for a command on ``preset`` (``None``: evaluation / analysis): 1, or ``None`` (torch's)."""
    return None if preset is not None and preset not in SMALL_PRESETS else 1


def set_threads(explicit: int | None, preset: str | None = None) -> int:
    """Applies ``explicit`` (the user's choice: no warning), else :func:`default_threads` unless
    ``OMP_NUM_THREADS`` is set; returns the count.

    Examples:
        >>> import torch
        >>> before = torch.get_num_threads()
        >>> set_threads(1)
        1
        >>> torch.set_num_threads(before)
    """
    import torch  # (here, not at the top: the commands' --help must not import torch)

    global _chosen
    _chosen = _chosen or explicit is not None
    if explicit is None and "OMP_NUM_THREADS" not in os.environ:
        explicit = default_threads(preset)
    if explicit is not None:
        torch.set_num_threads(explicit)
    return torch.get_num_threads()


#: A model with fewer parameters is "small": its matrix products gain nothing from intra-op threads
#: (DALI-S-χ on walker-walk: ``tiny`` 175,459 parameters, the paper's ``small`` 10,141,507).
SMALL_MODEL_PARAMETERS = 1_000_000


class ThreadOversubscriptionWarning(UserWarning):
    """torch would run a small model on more threads than the process has CPUs free."""


_warned = False  # warn_if_oversubscribed warns once per process
_chosen = False  # set_threads was given an explicit count (--threads): the user's choice


def usable_cpus() -> int:
    """The CPUs this process may run on (its affinity where the platform has one, else every core)."""
    if hasattr(os, "sched_getaffinity"):
        return len(os.sched_getaffinity(0))
    return os.cpu_count() or 1


def load_average() -> float:
    """The machine's 1-minute load average (0 where the platform has none)."""
    return os.getloadavg()[0] if hasattr(os, "getloadavg") else 0.0


def free_cpus() -> float:
    """The usable CPUs less their share ``load * usable / cores`` of the 1-minute load average (>= 0).

    Examples:
        >>> 0.0 <= free_cpus() <= usable_cpus()
        True
    """
    usable = usable_cpus()
    cores = max(os.cpu_count() or usable, usable)
    return max(0.0, usable - load_average() * usable / cores)


def warn_if_oversubscribed(parameters: int, *, device: str = "cpu", stacklevel: int = 3) -> bool:
    """Warns once per process when torch would run a small CPU model on more threads than there are CPUs free
    (the rule: this module's docstring); returns whether it warned. ``stacklevel`` as :func:`warnings.warn`.

    Examples:
        >>> warn_if_oversubscribed(10_141_507)  # the paper's size: threads help it
        False
        >>> warn_if_oversubscribed(175_459, device="cuda:0")
        False
    """
    global _warned
    chosen = _chosen or "OMP_NUM_THREADS" in os.environ  # a thread count chosen is the user's choice
    if _warned or chosen or not str(device).startswith("cpu") or parameters >= SMALL_MODEL_PARAMETERS:
        return False
    import torch

    threads, free = torch.get_num_threads(), free_cpus()
    allowed = max(1, math.floor(free + 0.5))
    if threads <= allowed:
        return False
    _warned = True
    warnings.warn(
        f"torch will run this small model ({parameters:,} parameters) on {threads} threads, but this process has "
        f"{free:.1f} CPUs free ({usable_cpus()} usable, 1-minute load average {load_average():.1f}): the threads "
        "then wait for each other, and training runs several times slower (up to 40x measured on a busy "
        "2-core machine). Call torch.set_num_threads(1) (or torchrl_dali.threads.set_threads(1)) before "
        "training, or set OMP_NUM_THREADS; the torchrl-dali commands do this for you. (Shown once per process; "
        "see torchrl_dali.threads.)",
        ThreadOversubscriptionWarning,
        stacklevel=stacklevel,
    )
    return True
