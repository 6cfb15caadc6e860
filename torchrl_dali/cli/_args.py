"""argparse ``type=`` functions of the commands: a bad value stops the command (exit 2) before any work.

Each error names the value and what is allowed (argparse prefixes the option's name):

>>> import argparse
>>> parser = argparse.ArgumentParser(prog="demo", exit_on_error=False)
>>> _ = parser.add_argument("--episodes", type=at_least(1))
>>> parser.parse_args(["--episodes", "3"]).episodes
3
>>> parser.parse_args(["--episodes", "0"])
Traceback (most recent call last):
...
argparse.ArgumentError: argument --episodes: must be an integer >= 1, got '0'
"""

from __future__ import annotations

import argparse

__all__ = ["at_least", "fraction", "max_episode_steps", "threads"]


def at_least(minimum: int):
    """An ``int`` type that refuses values below ``minimum``."""

    def parse(value: str) -> int:
        try:
            number = int(value)
        except ValueError:
            number = None
        if number is None or number < minimum:
            raise argparse.ArgumentTypeError(f"must be an integer >= {minimum}, got {value!r}")
        return number

    parse.__name__ = f"integer >= {minimum}"
    return parse


def threads(value: str) -> int:
    """``--threads``: a positive integer (torch threads of this process)."""
    try:
        number = int(value)
    except ValueError:
        number = None
    if number is None or number < 1:
        raise argparse.ArgumentTypeError(f"must be a positive number of threads (>= 1), got {value!r}")
    return number


def fraction(value: str) -> float:
    """A float strictly between 0 and 1."""
    try:
        number = float(value)
    except ValueError:
        number = None
    if number is None or not 0.0 < number < 1.0:
        raise argparse.ArgumentTypeError(f"must be a fraction in (0, 1), got {value!r}")
    return number


def max_episode_steps(value: str):
    """``'run'`` (as the run was trained), ``'full'`` (``None``: the task's full episodes) or a positive int."""
    if value in ("run", "full"):
        return "run" if value == "run" else None
    try:
        steps = int(value)
    except ValueError:
        steps = None
    if steps is None or steps < 1:
        raise argparse.ArgumentTypeError(f"must be 'run', 'full' or a positive integer, got {value!r}")
    return steps
