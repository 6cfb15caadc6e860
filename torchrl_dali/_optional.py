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


def install_hint(extra: str) -> str:
    """How to install ``extra``: an editable install from a checkout (the package need not be on an index).

    Examples:
        >>> from torchrl_dali._optional import checkout_root, install_hint
        >>> install_hint("eval") == (f'pip install -e "{checkout_root()}[eval]"' if checkout_root() else
        ...                          'pip install "torchrl-dali[eval]"')
        True
    """
    root = checkout_root()
    if root is None:
        return f'pip install "torchrl-dali[{extra}]"'
    return f'pip install -e "{root}[{extra}]"'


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
        hint = install_hint(extra) if extra else f"pip install {top}"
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
