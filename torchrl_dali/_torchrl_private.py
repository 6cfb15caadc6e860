"""The private TorchRL names this package uses, in one place (TorchRL 0.15).

Each could break with any TorchRL release; each says why it is needed and what
TorchRL would have to make public for this file to go. Nothing else in the
package imports a private TorchRL name.

- ``_DreamerV3BlockGRU``: the DreamerV3 block GRU of :class:`~torchrl.modules.RSSMPriorV3`
  (``recurrent_model="block_gru"``). :class:`~torchrl_dali.modules.contextual_rssm.ContextBlockGRU`
  subclasses it to give the recurrence a fourth input projection for the context (deep
  integration). TorchRL would need a public block GRU that takes extra named inputs (or
  ``RSSMPriorV3(extra_input_dim=...)``).
- ``_DreamerV3BlockLinear``: the grouped linear layer of that GRU; the context GRU's first
  dynamics layer reads four projections instead of three, so it is rebuilt wider. Needed
  for as long as ``_DreamerV3BlockGRU`` is.
- ``_DreamerV3RMSNorm``: DreamerV3's RMSNorm (``Linear -> RMSNorm -> SiLU`` projections).
  ``torch.nn.RMSNorm`` computes the same, but the context projection must be laid out as
  TorchRL's other projections (the same parameter names in checkpoints). TorchRL would
  need to export it (or a public ``DreamerV3Linear`` block).
- ``_dreamer_v3_block_gru_update``: the block GRU's gated update from the projected
  features; the context GRU calls it with four projections. Public with the block GRU.
- ``_dreamer_v3_init``: DreamerV3's weight initialisation, applied to the context
  projection as TorchRL applies it to its own. TorchRL would need to export it.
- ``_unimix_probs``: the unimix probabilities DreamerV3 samples from; L_cross's
  posterior-context gradient (``posterior_context_gradient=True``) rebuilds the
  straight-through sample from them. TorchRL would need to export it (as it exports
  ``two_hot_encode``).

Private *methods* of public TorchRL classes cannot move here; they are used in three places:

- ``RSSMRolloutV3._check_fast_path`` is overridden by
  :class:`~torchrl_dali.modules.contextual_rssm.ContextRSSMRolloutV3` (TorchRL's accepts the
  exact class ``RSSMPriorV3`` only, not a subclass); TorchRL would need an ``isinstance`` test.
- ``RSSMPriorV3._update_belief`` (the recurrence without the prior head) is the acting path's
  step (:meth:`~torchrl_dali.modules.world_model.ContextWorldModel.update_belief`), as TorchRL's
  own ``RSSMStateEstimatorV3`` uses it; TorchRL would need it public.
- ``DreamerV3ActorLoss._return_scale`` (the percentile return normalisation) is called by
  :class:`~torchrl_dali.objectives.behaviour.DALIActorLoss`, whose forward is TorchRL's with
  its own imagination; TorchRL would need an imagination hook (or a public ``return_scale``).

Examples:
    >>> import torch
    >>> from torchrl_dali._torchrl_private import unimix_probs
    >>> unimix_probs(torch.zeros(2, 4), 0.01).sum(-1)
    tensor([1., 1.])
"""

from torchrl.modules.models.model_based import (
    _dreamer_v3_block_gru_update,
    _dreamer_v3_init,
    _DreamerV3BlockGRU,
    _DreamerV3BlockLinear,
    _DreamerV3RMSNorm,
    _unimix_probs,
)

__all__ = [
    "DreamerV3BlockGRUBase",
    "DreamerV3BlockLinear",
    "DreamerV3RMSNorm",
    "block_gru_update",
    "dreamer_v3_init",
    "unimix_probs",
]

DreamerV3BlockGRUBase = _DreamerV3BlockGRU
DreamerV3BlockLinear = _DreamerV3BlockLinear
DreamerV3RMSNorm = _DreamerV3RMSNorm
block_gru_update = _dreamer_v3_block_gru_update
dreamer_v3_init = _dreamer_v3_init
unimix_probs = _unimix_probs
