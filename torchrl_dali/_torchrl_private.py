"""The private TorchRL names this package uses, in one place (TorchRL 0.15); nothing else imports one.

Each could break with any TorchRL release; what TorchRL would have to make public for it to go:
``_DreamerV3BlockGRU``, ``_DreamerV3BlockLinear``, ``_dreamer_v3_block_gru_update`` (extended by
:class:`~torchrl_dali.modules.contextual_rssm.ContextBlockGRU` with a context input: a block GRU with extra
inputs), ``_DreamerV3RMSNorm``, ``_dreamer_v3_init`` (the context projection laid out and initialised as
TorchRL's own) and ``_unimix_probs`` (L_cross's posterior-context gradient): exports. Private methods used
elsewhere: ``RSSMRolloutV3._check_fast_path`` (it accepts the exact ``RSSMPriorV3`` only),
``RSSMPriorV3._update_belief`` (the acting step) and ``DreamerV3ActorLoss._return_scale``.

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
