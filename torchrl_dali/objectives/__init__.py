"""DALI's losses as TorchRL LossModules, and their tensor maths."""

from torchrl_dali.objectives.behaviour import DALIActorLoss
from torchrl_dali.objectives.context_losses import CrossModalLoss, ForwardDynamicsLoss
from torchrl_dali.objectives.context_steps import ContextSteps
from torchrl_dali.objectives.functional import cross_modal_loss, forward_dynamics_loss
from torchrl_dali.objectives.world_model_loss import DALIWorldModelLoss

__all__ = [
    "ContextSteps",
    "CrossModalLoss",
    "DALIActorLoss",
    "DALIWorldModelLoss",
    "ForwardDynamicsLoss",
    "cross_modal_loss",
    "forward_dynamics_loss",
]
