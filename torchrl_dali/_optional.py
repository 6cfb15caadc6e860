"""Lazy imports of optional dependencies, with an error that names the extra."""

from __future__ import annotations

import importlib
from pathlib import Path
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


def checkout_root() -> Path | None:
    """The source checkout this package runs from (its ``pyproject.toml`` names torchrl-dali), else ``None``."""
    root = Path(__file__).resolve().parents[1]
    pyproject = root / "pyproject.toml"
    try:
        if pyproject.is_file() and 'name = "torchrl-dali"' in pyproject.read_text():
            return root
    except OSError:
        pass
    return None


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
        extra, root = EXTRAS.get(top), checkout_root()
        if extra is None:
            hint = f"pip install {top}"
        elif root is None:
            hint = f'pip install "torchrl-dali[{extra}]"'
        else:  # a checkout: an editable install (the package need not be on an index)
            hint = f'pip install -e "{root}[{extra}]"'
        raise ImportError(f"{module!r} is needed for this feature but is not installed: {hint}") from error


def require_extra(extra: str) -> None:
    """Imports every module of the extra ``extra`` now (a missing one stops a command before any work).

    Raises:
        ValueError: an unknown extra.
        ImportError: a missing module (the message says how to install it).
    """
    modules = [module for module, owner in EXTRAS.items() if owner == extra]
    if not modules:
        raise ValueError(f"unknown extra {extra!r}; allowed extras are {sorted(set(EXTRAS.values()))}")
    for module in modules:
        require(module)
