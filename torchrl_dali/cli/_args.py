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
import sys

__all__ = ["add_overrides", "at_least", "fail", "fraction", "max_episode_steps", "threads"]


def _checked(convert, ok, allowed: str, name: str):
    """A ``type=`` function: ``convert(value)`` if it succeeds and is ``ok``, else an error naming ``allowed``."""

    def parse(value: str):
        try:
            result = convert(value)
        except ValueError:
            result = None
        if result is None or not ok(result):
            raise argparse.ArgumentTypeError(f"must be {allowed}, got {value!r}")
        return result

    parse.__name__ = name
    return parse


def at_least(minimum: int):
    """An ``int`` type that refuses values below ``minimum``."""
    return _checked(int, lambda n: n >= minimum, f"an integer >= {minimum}", f"integer >= {minimum}")


#: ``--threads``: a positive integer (torch threads of this process).
threads = _checked(int, lambda n: n >= 1, "a positive number of threads (>= 1)", "threads")
#: A float strictly between 0 and 1.
fraction = _checked(float, lambda x: 0.0 < x < 1.0, "a fraction in (0, 1)", "fraction")


_steps = _checked(lambda v: v if v == "run" else int(v), lambda s: s == "run" or s >= 1,
                  "'run', 'full' or a positive integer", "steps")  # fmt: skip


def max_episode_steps(value: str):
    """``'run'`` (as the run was trained), ``'full'`` (``None``: the task's full episodes) or a positive int."""
    return None if value == "full" else _steps(value)


def add_overrides(parser: argparse.ArgumentParser) -> None:
    """``--set KEY=VALUE`` (repeatable) into ``args.overrides``: config fields of the runs."""
    text = "override a config field, e.g. --set agent.horizon=10"
    parser.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE", help=text)


def fail(error, code: int = 2) -> int:
    """Prints ``error: <error>`` to stderr; returns the exit status ``code`` (2: bad input)."""
    print(f"error: {error}", file=sys.stderr)
    return code
