"""DALI (Dynamics-Aligned Latent Imagination) for TorchRL.

The top-level names load on first use (PEP 562), so that ``import torchrl_dali.cli`` (and every
``torchrl-dali <command> --help``) does not import torch and torchrl.

>>> import torchrl_dali
>>> agent = torchrl_dali.make_agent("dali-s-x", torchrl_dali.make_env("walker-walk"), size="tiny")
>>> sorted(agent.param_groups)
['actor', 'context', 'critic', 'world_model']
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING

__version__ = "0.1.0.dev0"
"""The package version (`PEP 440 <https://peps.python.org/pep-0440/>`_).

Examples:
    >>> import torchrl_dali
    >>> from importlib.metadata import version
    >>> version("torchrl-dali") == torchrl_dali.__version__
    True
"""

# name -> the module that defines it
_LAZY = {
    "VARIANTS": "torchrl_dali.modules.variants",
    "Agent": "torchrl_dali.agent",
    "AgentConfig": "torchrl_dali.agent",
    "make_agent": "torchrl_dali.agent",
    "ContextSet": "torchrl_dali.envs",
    "make_env": "torchrl_dali.envs",
}

__all__ = ["VARIANTS", "Agent", "AgentConfig", "ContextSet", "envs", "make_agent", "make_env", "__version__"]

if TYPE_CHECKING:  # (for type checkers and IDEs; at run time the names load in __getattr__)
    from torchrl_dali import envs
    from torchrl_dali.agent import Agent, AgentConfig, make_agent
    from torchrl_dali.envs import ContextSet, make_env
    from torchrl_dali.modules.variants import VARIANTS


def __getattr__(name: str):
    if name in _LAZY:
        value = getattr(importlib.import_module(_LAZY[name]), name)
    elif name == "envs":
        value = importlib.import_module("torchrl_dali.envs")
    else:
        raise AttributeError(f"module 'torchrl_dali' has no attribute {name!r}")
    globals()[name] = value  # later look-ups skip __getattr__
    return value


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(__all__))
