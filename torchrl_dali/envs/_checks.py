"""Checks of the integer arguments of the env builders (seeds, counts, sizes)."""

from __future__ import annotations

import numbers

__all__ = ["check_int", "MAX_SEED"]

#: dm_control seeds a ``numpy.random.RandomState``, which takes ``[0, 2**32 - 1]``.
MAX_SEED = 2**32 - 1


def check_int(name: str, value, *, minimum: int, maximum: int | None = None) -> int:
    """``value`` as an ``int``, or a ``ValueError`` naming ``name``, the value and the allowed range.

    Booleans and floats (even ``3.0``) are not integers here.

    Examples:
        >>> check_int("seed", 3, minimum=0)
        3
        >>> check_int("seed", -1, minimum=0)
        Traceback (most recent call last):
        ...
        ValueError: seed must be an integer >= 0, got -1
    """
    allowed = f">= {minimum}" if maximum is None else f"in [{minimum}, {maximum}]"
    ok = isinstance(value, numbers.Integral) and not isinstance(value, bool)
    if not ok or value < minimum or (maximum is not None and value > maximum):
        raise ValueError(f"{name} must be an integer {allowed}, got {value!r}")
    return int(value)
