"""DALI's networks: context encoder, forward model, cross-modal maps, the
context-conditioned DreamerV3 world model, actor, critic and acting policy."""

from torchrl_dali.modules.actor_critic import make_actor, make_critic
from torchrl_dali.modules.context_encoder import ContextEncoder
from torchrl_dali.modules.context_source import GroundTruthContext, InferredContext
from torchrl_dali.modules.contextual_rssm import ContextRSSMPriorV3, ContextRSSMRolloutV3
from torchrl_dali.modules.cross_modal import CrossModalMaps
from torchrl_dali.modules.forward_model import ForwardModel, RunningNorm
from torchrl_dali.modules.policy import ContextPolicy
from torchrl_dali.modules.presets import MODEL_SIZES, ModelSize, get_preset
from torchrl_dali.modules.variants import VARIANTS, Variant, get_variant
from torchrl_dali.modules.world_model import ContextWorldModel

__all__ = [
    "MODEL_SIZES",
    "VARIANTS",
    "ContextEncoder",
    "ContextPolicy",
    "ContextRSSMPriorV3",
    "ContextRSSMRolloutV3",
    "ContextWorldModel",
    "CrossModalMaps",
    "ForwardModel",
    "GroundTruthContext",
    "InferredContext",
    "ModelSize",
    "RunningNorm",
    "Variant",
    "get_preset",
    "get_variant",
    "make_actor",
    "make_critic",
]
