"""TorchRL's DreamerV3 RSSM with a context input to the recurrence (deep integration).

Deep integration feeds the context to the sequence model,
``h_t = f_θ(h_{t-1}, z_{t-1}, a_{t-1}, c_t)`` (paper §4.3, Appendix A.3); so
does shallow integration with ``shallow_input="recurrence"`` (the authors'
placement, instead of the posterior).
TorchRL's :class:`~torchrl.modules.RSSMPriorV3` has no such input, so this
module extends it in the one place that needs it:

- :class:`ContextBlockGRU` is TorchRL's block GRU with a fourth input
  projection (``Linear -> RMSNorm -> SiLU``, like the belief, state and action
  projections) for the context; the context is **detached** there (the paper
  stops ``ĉ``'s gradient in the recurrence), and it skips TorchRL's action
  squashing ``a / max(|a|, 1)``, which would saturate context values beyond
  ``±1`` (e.g. extrapolation contexts);
- :class:`ContextRSSMPriorV3` is :class:`~torchrl.modules.RSSMPriorV3` with
  that GRU and a ``context`` argument;
- :class:`ContextRSSMRolloutV3` is :class:`~torchrl.modules.RSSMRolloutV3`
  whose tensor path passes the per-step context to the prior.

The paper's shallow integration needs none of this: the context is concatenated to the
observation embedding, and TorchRL's posterior and rollout are used as they are.

This file imports TorchRL private helpers (``_DreamerV3BlockGRU``,
``_DreamerV3RMSNorm``, ``_dreamer_v3_block_gru_update``,
``_straight_through_categorical``, ``_dreamer_v3_init``); it is the only place
in the package that does.
"""

from __future__ import annotations

import torch
from tensordict.nn import TensorDictModule
from tensordict.utils import NestedKey, unravel_key
from torch import nn
from torchrl.modules.models.model_based import (
    RSSMPosteriorV3,
    RSSMPriorV3,
    _dreamer_v3_block_gru_update,
    _dreamer_v3_init,
    _DreamerV3BlockGRU,
    _DreamerV3BlockLinear,
    _DreamerV3RMSNorm,
    _straight_through_categorical,
)

from torchrl_dali.modules.fused_rssm import FusedRSSMRolloutV3

__all__ = ["ContextBlockGRU", "ContextRSSMPriorV3", "ContextRSSMRolloutV3"]


class ContextBlockGRU(_DreamerV3BlockGRU):
    """TorchRL's DreamerV3 block GRU with a detached context input.

    Args:
        context_dim: size of the context vector.
        state_dim, action_dim, hidden_dim, belief_dim, num_blocks, num_layers,
        norm_eps: as in TorchRL's block GRU.

    Examples:
        >>> import torch
        >>> gru = ContextBlockGRU(context_dim=2, state_dim=4, action_dim=1, hidden_dim=8,
        ...                       belief_dim=8, num_blocks=2, num_layers=1, norm_eps=1e-4)
        >>> gru(torch.zeros(3, 4), torch.zeros(3, 8), torch.zeros(3, 1), torch.ones(3, 2)).shape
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
        self.context_dim = context_dim
        self.context_projection = nn.Sequential(
            nn.Linear(context_dim, hidden_dim, device=device),
            _DreamerV3RMSNorm(hidden_dim, norm_eps, device=device),
            nn.SiLU(),
        )
        self.context_projection.apply(_dreamer_v3_init)
        # The first dynamics layer reads the four projections of every block.
        self.hidden_layers[0] = _DreamerV3BlockLinear(
            belief_dim + 4 * hidden_dim * num_blocks, belief_dim, num_blocks, device=device
        )

    def forward(
        self, state: torch.Tensor, belief: torch.Tensor, action: torch.Tensor, context: torch.Tensor
    ) -> torch.Tensor:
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
        return _dreamer_v3_block_gru_update(
            features, belief, self.hidden_layers, self.gates, num_blocks=self.num_blocks, update_bias=-1.0
        )


class ContextRSSMPriorV3(RSSMPriorV3):
    """:class:`~torchrl.modules.RSSMPriorV3` (block GRU) whose recurrence also reads a context.

    ``prior(state, belief, action, context) -> (prior_logits, state, belief)``;
    the context is detached inside the GRU.

    Args:
        context_dim: size of the context vector.
        action_dim: as in :class:`~torchrl.modules.RSSMPriorV3` (always ``recurrent_model="block_gru"``), and
            so are ``hidden_dim``, ``rnn_hidden_dim``, ``num_categoricals``, ``num_classes``, ``num_blocks``,
            ``num_layers``, ``prior_num_layers``, ``norm_eps`` and ``unimix``.

    Examples:
        >>> import torch
        >>> prior = ContextRSSMPriorV3(context_dim=2, action_dim=1, hidden_dim=8, rnn_hidden_dim=8,
        ...                            num_categoricals=2, num_classes=2, num_blocks=2)
        >>> logits, state, belief = prior(torch.zeros(3, 4), torch.zeros(3, 8), torch.zeros(3, 1), torch.ones(3, 2))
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

    def forward(self, state, belief, action, context, *, _uniform=None):
        prior_logits, belief = self._belief_and_logits(state, belief, action, context)
        state = _straight_through_categorical(prior_logits, self.unimix, uniform=_uniform)
        return prior_logits, state.flatten(-2), belief

    def _belief_and_logits(self, state, belief, action, context):
        belief = self._update_belief(state, belief, action, context)
        logits = self.rnn_to_prior_projector(belief)
        return logits.unflatten(-1, (self.num_categoricals, self.num_classes)), belief

    def _update_belief(self, state, belief, action, context):
        if not action.is_floating_point():
            action = action.to(belief.dtype)
        return self.rnn(state, belief, action, context)


class ContextRSSMRolloutV3(FusedRSSMRolloutV3):
    """:class:`~torchrl.modules.RSSMRolloutV3` for a prior that also reads a context.

    The prior module's in_keys are ``["state", "belief", action_key,
    context_key]``; with the standard DreamerV3 output keys the rollout runs on
    tensors (one Python loop, no per-step TensorDict work), otherwise on
    TensorDicts, as TorchRL's. The context of step ``t`` is read from
    ``context_key`` at ``t`` (by default ``("next", "context_embedding")``:
    the context of the observation whose latent step ``t`` computes). The
    higher-order ``"scan"`` backend is not supported. As
    :class:`~torchrl_dali.modules.fused_rssm.FusedRSSMRolloutV3`, the tensor
    path runs the lean :class:`~torchrl_dali.modules.fused_rssm.FusedRSSM`
    evaluation unless ``lean = False``.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from tensordict.nn import TensorDictModule
        >>> from torchrl.modules import RSSMPosteriorV3
        >>> prior = TensorDictModule(
        ...     ContextRSSMPriorV3(context_dim=2, action_dim=1, hidden_dim=8, rnn_hidden_dim=8,
        ...                        num_categoricals=2, num_classes=2, num_blocks=2),
        ...     in_keys=["state", "belief", "action", ("next", "context_embedding")],
        ...     out_keys=[("next", "prior_logits"), ("next", "state"), ("next", "belief")])
        >>> posterior = TensorDictModule(
        ...     RSSMPosteriorV3(hidden_dim=8, num_categoricals=2, num_classes=2, rnn_hidden_dim=8, obs_embed_dim=3),
        ...     in_keys=[("next", "belief"), ("next", "encoded_latents")],
        ...     out_keys=[("next", "posterior_logits"), ("next", "state")])
        >>> rollout = ContextRSSMRolloutV3(prior, posterior)
        >>> td = TensorDict({"state": torch.zeros(2, 5, 4), "belief": torch.zeros(2, 5, 8),
        ...                  "action": torch.randn(2, 5, 1),
        ...                  "next": {"encoded_latents": torch.randn(2, 5, 3),
        ...                           "context_embedding": torch.randn(2, 5, 2)}}, [2, 5])
        >>> rollout(td)["next", "belief"].shape
        torch.Size([2, 5, 8])
    """

    def __init__(
        self,
        rssm_prior: TensorDictModule,
        rssm_posterior: TensorDictModule,
        reset_key: NestedKey | None = "is_init",
        action_key: NestedKey = "action",
        context_key: NestedKey = ("next", "context_embedding"),
    ):
        super().__init__(rssm_prior, rssm_posterior, reset_key=reset_key, action_key=action_key)
        self.context_key = unravel_key(context_key)
        keys = [unravel_key(k) for k in rssm_prior.in_keys]
        if keys[-1] != self.context_key:
            raise ValueError(
                f"the prior's last in_key must be the context key {self.context_key!r}, got {rssm_prior.in_keys}"
            )
        self._fast_path = (
            isinstance(rssm_prior.module, ContextRSSMPriorV3)
            and type(rssm_posterior.module) is RSSMPosteriorV3
            and keys == ["state", "belief", self.action_key, self.context_key]
            and [unravel_key(k) for k in rssm_prior.out_keys]
            == [("next", "prior_logits"), ("next", "state"), ("next", "belief")]
            and [unravel_key(k) for k in rssm_posterior.in_keys] == [("next", "belief"), ("next", "encoded_latents")]
            and [unravel_key(k) for k in rssm_posterior.out_keys] == [("next", "posterior_logits"), ("next", "state")]
        )

    def _forward_fast(self, tensordict):
        action = tensordict.get(self.action_key)
        embedding = tensordict.get(("next", "encoded_latents"))
        context = tensordict.get(self.context_key)
        state = tensordict.get("state")[..., 0, :].contiguous()
        belief = tensordict.get("belief")[..., 0, :].contiguous()
        reset = tensordict.get(self.reset_key, None) if self.reset_key is not None else None
        if reset is None:
            reset = torch.zeros_like(action[..., :1], dtype=torch.bool)
        while reset.ndim > action.ndim and reset.shape[-1] == 1:
            reset = reset.squeeze(-1)
        while reset.ndim < action.ndim:
            reset = reset.unsqueeze(-1)
        outputs = self._loop(state, belief, action, embedding, reset, context)
        output = tensordict.exclude(*self.out_keys)
        for key, value in zip(
            [
                "state",
                "belief",
                self.action_key,
                ("next", "prior_logits"),
                ("next", "posterior_logits"),
                ("next", "state"),
                ("next", "belief"),
            ],
            outputs,
            strict=True,
        ):
            output.set(key, value)
        return output

    def _step(self, state, belief, action_t, embedding_t, reset_t, context_t):
        prior_net = self.rssm_prior.module
        posterior_net = self.rssm_posterior.module
        state = torch.where(reset_t, 0, state)
        belief = torch.where(reset_t, 0, belief)
        action_t = torch.where(reset_t, 0, action_t)
        prior_logits_t, next_belief = prior_net._belief_and_logits(state, belief, action_t, context_t)
        posterior_logits_t = posterior_net._logits(next_belief, embedding_t)
        return state, belief, action_t, prior_logits_t, next_belief, posterior_logits_t

    def _loop(self, state, belief, action, embedding, reset, context=None):
        if context is None:
            raise ValueError(f"{type(self).__name__} needs the context {self.context_key!r}")
        posterior_net = self.rssm_posterior.module
        step = self._step_fn or self._step
        time = action.shape[-2]
        # Same random stream layout as TorchRL's rollout (one prior and one posterior draw per step).
        uniforms = torch.rand(time, 2, *action.shape[:-2], posterior_net.num_categoricals, device=action.device)
        if self.uses_lean_path():
            return self._lean_loop(state, belief, action, embedding, reset, context, uniforms)
        outs = [[] for _ in range(7)]
        for t in range(time):
            masked_state, masked_belief, action_t, prior_logits_t, belief, posterior_logits_t = step(
                state, belief, action[..., t, :], embedding[..., t, :], reset[..., t, :], context[..., t, :]
            )
            state = _straight_through_categorical(posterior_logits_t, posterior_net.unimix, uniforms[t, 1])
            state = state.flatten(-2)
            for bucket, value in zip(
                outs,
                (masked_state, masked_belief, action_t, prior_logits_t, posterior_logits_t, state, belief),
                strict=True,
            ):
                bucket.append(value)
        dims = (-2, -2, -2, -3, -3, -2, -2)
        return tuple(torch.stack(bucket, dim) for bucket, dim in zip(outs, dims, strict=True))

    def _scan(self, *args, **kwargs):
        raise NotImplementedError(f"{type(self).__name__} does not support the 'scan' backend; use scope='step'")

    def compile_rollout(self, scope="step", **kwargs):
        if scope != "step":
            raise ValueError(f"{type(self).__name__} only supports compile_rollout(scope='step'), got {scope!r}")
        return super().compile_rollout(scope, **kwargs)
