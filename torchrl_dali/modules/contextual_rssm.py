"""TorchRL's DreamerV3 RSSM with a context input to the recurrence (deep integration).

Deep integration, and shallow integration with ``shallow_input="recurrence"`` (the authors'
placement), feed the context to the sequence model, ``h_t = f_θ(h_{t-1}, z_{t-1}, a_{t-1}, c_t)``
(paper §4.3). TorchRL's :class:`~torchrl.modules.RSSMPriorV3` has no such input, so the context
travels in the prior's per-step input ``[a_t, c_t]`` (:func:`prior_input`) and TorchRL's
:class:`~torchrl.modules.RSSMRolloutV3` runs the recurrence unchanged (zeroing it at ``"is_init"``
like the action). :class:`ContextBlockGRU` is TorchRL's block GRU with a fourth input projection
for the **detached** context (without TorchRL's action squashing, which would saturate contexts
beyond ``±1``); :class:`ContextRSSMPriorV3` is the prior with that GRU;
:class:`ContextRSSMRolloutV3` is the rollout that accepts it on its tensor path.
"""

from __future__ import annotations

import torch
from tensordict.nn import TensorDictModule
from tensordict.utils import NestedKey, unravel_key
from torch import nn
from torchrl.modules.models.model_based import RSSMPosteriorV3, RSSMPriorV3, RSSMRolloutV3

from torchrl_dali._torchrl_private import (
    DreamerV3BlockGRUBase,
    DreamerV3BlockLinear,
    DreamerV3RMSNorm,
    block_gru_update,
    dreamer_v3_init,
)

__all__ = ["ContextBlockGRU", "ContextRSSMPriorV3", "ContextRSSMRolloutV3", "prior_input"]


def prior_input(action: torch.Tensor, context: torch.Tensor) -> torch.Tensor:
    """The per-step input of a :class:`ContextRSSMPriorV3`: ``[a, c]``, the context detached.

    Examples:
        >>> import torch
        >>> prior_input(torch.ones(3, 1), torch.zeros(3, 2)).shape
        torch.Size([3, 3])
    """
    if not action.is_floating_point():
        action = action.to(context.dtype)
    return torch.cat([action, context.detach().to(action.dtype)], -1)


class ContextBlockGRU(DreamerV3BlockGRUBase):
    """TorchRL's DreamerV3 block GRU whose third input is :func:`prior_input`'s ``[a, c]`` (``c`` detached).

    Args:
        context_dim: size of the context vector.
        state_dim, action_dim, hidden_dim, belief_dim, num_blocks, num_layers, norm_eps: as TorchRL's.

    Examples:
        >>> import torch
        >>> gru = ContextBlockGRU(context_dim=2, state_dim=4, action_dim=1, hidden_dim=8,
        ...                       belief_dim=8, num_blocks=2, num_layers=1, norm_eps=1e-4)
        >>> gru(torch.zeros(3, 4), torch.zeros(3, 8), prior_input(torch.zeros(3, 1), torch.ones(3, 2))).shape
        torch.Size([3, 8])
    """

    def __init__(
        self,
        *,
        context_dim: int,
        state_dim: int,
        action_dim: int,
        hidden_dim: int,
        belief_dim: int,
        num_blocks: int,
        num_layers: int,
        norm_eps: float,
        device=None,
    ):
        super().__init__(
            state_dim=state_dim,
            action_dim=action_dim,
            hidden_dim=hidden_dim,
            belief_dim=belief_dim,
            num_blocks=num_blocks,
            num_layers=num_layers,
            norm_eps=norm_eps,
            device=device,
        )
        self.action_dim = action_dim
        self.context_dim = context_dim
        self.context_projection = nn.Sequential(
            nn.Linear(context_dim, hidden_dim, device=device),
            DreamerV3RMSNorm(hidden_dim, norm_eps, device=device),
            nn.SiLU(),
        )
        self.context_projection.apply(dreamer_v3_init)
        # The first dynamics layer reads the four projections of every block.
        self.hidden_layers[0] = DreamerV3BlockLinear(
            belief_dim + 4 * hidden_dim * num_blocks, belief_dim, num_blocks, device=device
        )

    def forward(self, state: torch.Tensor, belief: torch.Tensor, action_context: torch.Tensor) -> torch.Tensor:
        action, context = action_context.split([self.action_dim, self.context_dim], -1)
        action = action / action.detach().abs().clamp_min(1)
        features = torch.cat(
            [
                self.belief_projection(belief),
                self.state_projection(state),
                self.action_projection(action),
                self.context_projection(context.detach().to(belief.dtype)),
            ],
            -1,
        )
        return block_gru_update(
            features, belief, self.hidden_layers, self.gates, num_blocks=self.num_blocks, update_bias=-1.0
        )


class ContextRSSMPriorV3(RSSMPriorV3):
    """:class:`~torchrl.modules.RSSMPriorV3` (block GRU) whose recurrence also reads a context:
    TorchRL's call with :func:`prior_input`'s ``[a, c]`` in place of ``a``.

    Args:
        context_dim: size of the context vector.
        action_dim: and the other keywords, as :class:`~torchrl.modules.RSSMPriorV3`'s (block GRU).

    Examples:
        >>> import torch
        >>> prior = ContextRSSMPriorV3(context_dim=2, action_dim=1, hidden_dim=8, rnn_hidden_dim=8,
        ...                            num_categoricals=2, num_classes=2, num_blocks=2)
        >>> step_input = prior_input(torch.zeros(3, 1), torch.ones(3, 2))
        >>> logits, state, belief = prior(torch.zeros(3, 4), torch.zeros(3, 8), step_input)
        >>> logits.shape, state.shape, belief.shape
        (torch.Size([3, 2, 2]), torch.Size([3, 4]), torch.Size([3, 8]))
    """

    def __init__(
        self,
        *,
        context_dim: int,
        action_dim: int,
        hidden_dim: int = 512,
        rnn_hidden_dim: int = 512,
        num_categoricals: int = 32,
        num_classes: int = 32,
        num_blocks: int = 8,
        num_layers: int = 1,
        prior_num_layers: int = 2,
        norm_eps: float = 1e-4,
        unimix: float = 0.01,
        device=None,
    ):
        super().__init__(
            action_shape=(action_dim,),
            hidden_dim=hidden_dim,
            rnn_hidden_dim=rnn_hidden_dim,
            num_categoricals=num_categoricals,
            num_classes=num_classes,
            action_dim=action_dim,
            recurrent_model="block_gru",
            num_blocks=num_blocks,
            num_layers=num_layers,
            prior_num_layers=prior_num_layers,
            norm_eps=norm_eps,
            unimix=unimix,
            device=device,
        )
        self.context_dim = context_dim
        self.rnn = ContextBlockGRU(
            context_dim=context_dim,
            state_dim=num_categoricals * num_classes,
            action_dim=action_dim,
            hidden_dim=hidden_dim,
            belief_dim=rnn_hidden_dim,
            num_blocks=num_blocks,
            num_layers=num_layers,
            norm_eps=norm_eps,
            device=device,
        )


class ContextRSSMRolloutV3(RSSMRolloutV3):
    """:class:`~torchrl.modules.RSSMRolloutV3` for a :class:`ContextRSSMPriorV3`, eager or compiled.

    The prior's third in_key (``"action_context"``) holds :func:`prior_input`'s ``[a_t, c_t]``, zeroed
    at a reset step like TorchRL's action. The one change to TorchRL's class: its tensor path
    accepts the ``RSSMPriorV3`` subclass.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from tensordict.nn import TensorDictModule
        >>> from torchrl.modules import RSSMPosteriorV3
        >>> prior = TensorDictModule(
        ...     ContextRSSMPriorV3(context_dim=2, action_dim=1, hidden_dim=8, rnn_hidden_dim=8,
        ...                        num_categoricals=2, num_classes=2, num_blocks=2),
        ...     in_keys=["state", "belief", "action_context"],
        ...     out_keys=[("next", "prior_logits"), ("next", "state"), ("next", "belief")])
        >>> posterior = TensorDictModule(
        ...     RSSMPosteriorV3(hidden_dim=8, num_categoricals=2, num_classes=2, rnn_hidden_dim=8, obs_embed_dim=3),
        ...     in_keys=[("next", "belief"), ("next", "encoded_latents")],
        ...     out_keys=[("next", "posterior_logits"), ("next", "state")])
        >>> rollout = ContextRSSMRolloutV3(prior, posterior)
        >>> td = TensorDict({"state": torch.zeros(2, 5, 4), "belief": torch.zeros(2, 5, 8),
        ...                  "action_context": prior_input(torch.randn(2, 5, 1), torch.randn(2, 5, 2)),
        ...                  "next": {"encoded_latents": torch.randn(2, 5, 3)}}, [2, 5])
        >>> rollout(td)["next", "belief"].shape
        torch.Size([2, 5, 8])
    """

    def __init__(
        self,
        rssm_prior: TensorDictModule,
        rssm_posterior: TensorDictModule,
        reset_key: NestedKey | None = "is_init",
        action_key: NestedKey = "action_context",
    ):
        if not isinstance(rssm_prior.module, ContextRSSMPriorV3):
            raise TypeError(f"{type(self).__name__} needs a ContextRSSMPriorV3 prior, got {type(rssm_prior.module)}")
        super().__init__(rssm_prior, rssm_posterior, reset_key=reset_key, action_key=action_key)

    def _check_fast_path(self) -> bool:
        # TorchRL's test, with isinstance in place of `type(prior) is RSSMPriorV3`.
        def keys(module_keys):
            return [unravel_key(key) for key in module_keys]

        return (
            isinstance(self.rssm_prior.module, ContextRSSMPriorV3)
            and type(self.rssm_posterior.module) is RSSMPosteriorV3
            and keys(self.rssm_prior.in_keys) == ["state", "belief", self.action_key]
            and keys(self.rssm_prior.out_keys) == [("next", "prior_logits"), ("next", "state"), ("next", "belief")]
            and keys(self.rssm_posterior.in_keys) == [("next", "belief"), ("next", "encoded_latents")]
            and keys(self.rssm_posterior.out_keys) == [("next", "posterior_logits"), ("next", "state")]
        )
