"""End-to-end training of the seven variants on TorchRL's collectors, replay buffers and loggers."""

from torchrl_dali.training.checkpoint import CheckpointManager, atomic_save
from torchrl_dali.training.config import TrainConfig, make_config
from torchrl_dali.training.loop import NonFiniteLossError, Training
from torchrl_dali.training.replay import make_replay_buffer

__all__ = [
    "CheckpointManager",
    "NonFiniteLossError",
    "TrainConfig",
    "Training",
    "atomic_save",
    "make_config",
    "make_replay_buffer",
]
