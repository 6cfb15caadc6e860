"""The ``torchrl-dali`` command: ``train``, ``evaluate``, ``analyse``, ``sweep`` and ``study``.

Installed as a console script (``torchrl-dali train --preset cpu``) and runnable as
``python -m torchrl_dali ...``; ``examples/<command>.py`` call the same ``main``.
"""

from __future__ import annotations

import importlib
import sys

__all__ = ["COMMANDS", "main"]

COMMANDS = {
    "train": "train an agent, then evaluate it zero-shot",
    "evaluate": "zero-shot evaluation of trained runs on a context grid, with reports",
    "analyse": "probe and counterfactual analyses of a trained run",
    "sweep": "launch seeds x variants x context settings of train",
    "study": "the resumable CPU study: budget, train, evaluate, report (DALI vs Dreamer-DR)",
}
"""The commands of ``torchrl-dali`` and their one-line help (each is a module ``torchrl_dali.cli.<name>``).

Examples:
    >>> from torchrl_dali.cli import COMMANDS
    >>> list(COMMANDS)
    ['train', 'evaluate', 'analyse', 'sweep', 'study']
"""


def _usage() -> str:
    lines = ["usage: torchrl-dali <command> [options]   (torchrl-dali <command> --help for its options)", ""]
    lines += [f"  {name:<9} {text}" for name, text in COMMANDS.items()]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    """Run ``torchrl-dali <command> [options]``; returns the command's exit status.

    Args:
        argv: the arguments after ``torchrl-dali`` (``None``: ``sys.argv[1:]``).

    Examples:
        >>> from torchrl_dali.cli import main
        >>> main(["fly"])  # bad input: a message naming it, exit status 2
        torchrl-dali: unknown command 'fly'; allowed commands are analyse, evaluate, study, sweep, train
        2
    """
    argv = sys.argv[1:] if argv is None else list(argv)
    if not argv or argv[0] in ("-h", "--help"):
        print(_usage())
        return 0 if argv else 2
    if argv[0] not in COMMANDS:
        print(f"torchrl-dali: unknown command {argv[0]!r}; allowed commands are {', '.join(sorted(COMMANDS))}")
        return 2
    return importlib.import_module(f"torchrl_dali.cli.{argv[0]}").main(argv[1:])
