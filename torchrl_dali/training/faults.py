"""A full disk during a checkpoint or log write, as one clear error.

A full disk surfaces as ``OSError(ENOSPC)`` from a plain write, or from ``torch.save`` as a ``RuntimeError``
of its zip writer whose context is that ``OSError``; :func:`no_space_guard` turns both into a
:class:`NoSpaceError` that names the file.

>>> import errno
>>> try:
...     with no_space_guard("runs/a/checkpoints/state.pt"):
...         raise OSError(errno.ENOSPC, "No space left on device")
... except NoSpaceError as error:
...     print(error)
no space left on runs/a/checkpoints/state.pt (free disk space, then resume with --resume)
"""

from __future__ import annotations

import contextlib
import errno
import os
from collections.abc import Iterator

__all__ = ["NoSpaceError", "is_no_space", "no_space_guard"]

#: errno values of a full disk (``EDQUOT``: a full quota).
NO_SPACE_ERRNOS = frozenset(code for code in (errno.ENOSPC, getattr(errno, "EDQUOT", None)) if code is not None)


class NoSpaceError(OSError):
    """A write hit a full disk (or quota); ``filename`` is the file being written (what was committed is kept)."""

    def __init__(self, path: str | os.PathLike):
        super().__init__(errno.ENOSPC, "no space left", str(path))

    def __str__(self) -> str:
        return f"no space left on {self.filename} (free disk space, then resume with --resume)"


def is_no_space(error: BaseException | None) -> bool:
    """Whether ``error``, or an exception it was raised from or during, is a full-disk ``OSError``."""
    seen = set()
    while error is not None and id(error) not in seen:
        seen.add(id(error))
        if isinstance(error, OSError) and error.errno in NO_SPACE_ERRNOS:
            return True
        error = error.__cause__ or error.__context__
    return False


@contextlib.contextmanager
def no_space_guard(path: str | os.PathLike) -> Iterator[None]:
    """Raises :class:`NoSpaceError` naming ``path`` for a full-disk error inside the block (others pass)."""
    try:
        yield
    except NoSpaceError:
        raise
    except (OSError, RuntimeError) as error:
        if is_no_space(error):
            raise NoSpaceError(path) from error
        raise
