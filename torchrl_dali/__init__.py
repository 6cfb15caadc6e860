"""DALI (Dynamics-Aligned Latent Imagination) for TorchRL."""

from torchrl_dali import envs
from torchrl_dali.envs import ContextSet, make_env

__version__ = "0.1.0.dev0"

__all__ = ["ContextSet", "envs", "make_env", "__version__"]
