"""The torch thread count the commands use when the user does not choose one.

torch's default (one thread per core) made a tiny model's policy stepping 11-15x slower
than one thread on a loaded 2-core machine (41.5 s against 2.8-3.6 s for 200 walker
steps) and the whole ``cpu``-preset job 2.7x slower (874 s against 330 s): the small
matrix products of the ``test`` / ``cpu`` presets and of evaluation (one env step at a
time) gain nothing from intra-op threads and lose a lot when the cores are shared. The
rule: one thread for those; torch's default for the ``paper`` preset (large matrices,
usually on a GPU). An explicit ``--threads`` wins, and so does ``OMP_NUM_THREADS`` set
in the environment (torch reads it at start-up).

>>> from torchrl_dali.threads import default_threads
>>> default_threads("cpu"), default_threads("paper"), default_threads(None)
(1, None, 1)
"""

from __future__ import annotations

import os

__all__ = ["SMALL_PRESETS", "default_threads", "set_threads"]

#: Presets whose models are small enough that one thread is the fastest on a shared CPU.
SMALL_PRESETS = ("test", "cpu")


def default_threads(preset: str | None) -> int | None:
    """The thread count for a command on ``preset`` (``None``: an analysis / evaluation command): 1, or ``None``.

    ``None`` means: leave torch's default (the ``paper`` preset).
    """
    return None if preset is not None and preset not in SMALL_PRESETS else 1


def set_threads(explicit: int | None, preset: str | None = None) -> int:
    """Applies ``explicit`` if given, else :func:`default_threads` unless ``OMP_NUM_THREADS`` is set; returns the count.

    Examples:
        >>> import torch
        >>> before = torch.get_num_threads()
        >>> set_threads(1)
        1
        >>> torch.set_num_threads(before)
    """
    import torch  # (here, not at the top: the commands' --help must not import torch)

    if explicit is None and "OMP_NUM_THREADS" not in os.environ:
        explicit = default_threads(preset)
    if explicit is not None:
        torch.set_num_threads(explicit)
    return torch.get_num_threads()
