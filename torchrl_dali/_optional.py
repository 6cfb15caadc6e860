"""Lazy imports of optional dependencies, with an error that names the extra."""

from __future__ import annotations

import importlib
from types import ModuleType

# module -> the extra of ``pyproject.toml`` that installs it
EXTRAS = {
    "wandb": "wandb",
    "rliable": "eval",
    "matplotlib": "eval",
    "sklearn": "eval",
    "pandas": "eval",
    "scipy": "eval",
}


def require(module: str) -> ModuleType:
    """Imports ``module`` or raises an ``ImportError`` saying how to install it.

    Examples:
        >>> from torchrl_dali._optional import require
        >>> require("math").sqrt(4.0)
        2.0
    """
    try:
        return importlib.import_module(module)
    except ImportError as error:
        top = module.split(".")[0]
        extra = EXTRAS.get(top)
        hint = f'pip install "torchrl-dali[{extra}]"' if extra else f"pip install {top}"
        raise ImportError(f"{module!r} is needed for this feature but is not installed: {hint}") from error


def require_extra(extra: str) -> None:
    """Imports every module of the extra ``extra`` now, so that a missing one stops a command before any work.

    Raises:
        ValueError: an unknown extra.
        ImportError: a module of the extra is not installed (the message says how to install it).
    """
    modules = [module for module, owner in EXTRAS.items() if owner == extra]
    if not modules:
        raise ValueError(f"unknown extra {extra!r}; allowed extras are {sorted(set(EXTRAS.values()))}")
    for module in modules:
        require(module)
