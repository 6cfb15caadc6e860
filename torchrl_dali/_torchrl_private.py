"""The private TorchRL names this package uses, in one place (TorchRL 0.15); nothing else imports one.

Each could break with any TorchRL release; what TorchRL would have to make public for it to go:

- ``_DreamerV3BlockGRU``, ``_DreamerV3BlockLinear``, ``_dreamer_v3_block_gru_update``: the block GRU of
  :class:`~torchrl.modules.RSSMPriorV3`, which :class:`~torchrl_dali.modules.contextual_rssm.ContextBlockGRU`
  extends with a fourth input projection (the context, deep integration), its first layer rebuilt wider:
  a public block GRU with extra named inputs (or ``RSSMPriorV3(extra_input_dim=...)``).
- ``_DreamerV3RMSNorm``, ``_dreamer_v3_init``: the context projection is laid out and initialised as
  TorchRL's own (the same parameter names in checkpoints): an exported ``DreamerV3Linear`` block.
- ``_unimix_probs``: L_cross's posterior-context gradient rebuilds the straight-through sample from them:
  an export (as ``two_hot_encode`` is).

Private *methods* of public TorchRL classes used elsewhere: ``RSSMRolloutV3._check_fast_path``
(overridden by :class:`~torchrl_dali.modules.contextual_rssm.ContextRSSMRolloutV3`: TorchRL's accepts
the exact class ``RSSMPriorV3`` only), ``RSSMPriorV3._update_belief`` (the acting step, as TorchRL's
``RSSMStateEstimatorV3`` uses it), ``DreamerV3ActorLoss._return_scale`` (called by
:class:`~torchrl_dali.objectives.behaviour.DALIActorLoss`, which needs an imagination hook).

Examples:
    >>> import torch
    >>> from torchrl_dali._torchrl_private import unimix_probs
    >>> unimix_probs(torch.zeros(2, 4), 0.01).sum(-1)
    tensor([1., 1.])
"""

from torchrl.modules.models.model_based import _dreamer_v3_block_gru_update as block_gru_update
from torchrl.modules.models.model_based import _dreamer_v3_init as dreamer_v3_init
from torchrl.modules.models.model_based import _DreamerV3BlockGRU as DreamerV3BlockGRUBase
from torchrl.modules.models.model_based import _DreamerV3BlockLinear as DreamerV3BlockLinear
from torchrl.modules.models.model_based import _DreamerV3RMSNorm as DreamerV3RMSNorm
from torchrl.modules.models.model_based import _unimix_probs as unimix_probs

__all__ = [
    "DreamerV3BlockGRUBase",
    "DreamerV3BlockLinear",
    "DreamerV3RMSNorm",
    "block_gru_update",
    "dreamer_v3_init",
    "unimix_probs",
]
