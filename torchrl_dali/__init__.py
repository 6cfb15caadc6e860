"""DALI (Dynamics-Aligned Latent Imagination) for TorchRL.

>>> import torchrl_dali
>>> agent = torchrl_dali.make_agent("dali-s-x", torchrl_dali.make_env("walker-walk"), size="tiny")
>>> sorted(agent.param_groups)
['actor', 'context', 'critic', 'world_model']
"""

from torchrl_dali import envs
from torchrl_dali.agent import Agent, AgentConfig, make_agent
from torchrl_dali.envs import ContextSet, make_env
from torchrl_dali.modules.variants import VARIANTS

__version__ = "0.1.0.dev0"
"""The package version (`PEP 440 <https://peps.python.org/pep-0440/>`_).

Examples:
    >>> import torchrl_dali
    >>> from importlib.metadata import version
    >>> version("torchrl-dali") == torchrl_dali.__version__
    True
"""

__all__ = ["VARIANTS", "Agent", "AgentConfig", "ContextSet", "envs", "make_agent", "make_env", "__version__"]
