"""``rollout_backend="fused"``: TorchRL's RSSM recurrence with fewer, larger operators per step.

:func:`fused_rollout` computes :meth:`RSSMRolloutV3._loop <torchrl.modules.RSSMRolloutV3>`'s seven
tensors on the same TorchRL modules, and :class:`FusedPrior` the imagined prior step: the same
values and gradients up to float summation order, the same uniforms drawn. What does not depend on
the recurrence runs once over all steps (the masked actions' projection and their share of the
GRU's first layer, the embedding's share of the posterior's first layer, the prior head); the
block GRU's first layer and gates run as one dense matmul each (laid out per call, so autograd
reaches every parameter); TorchRL's discarded prior draw is skipped. At the ``cpu`` preset that
cuts most of the per-step operator overhead (benchmarks/README.md). No hand-written backward.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn
from torchrl.modules import RSSMPosteriorV3, RSSMPriorV3

from torchrl_dali._torchrl_private import DreamerV3BlockLinear, DreamerV3RMSNorm, unimix_probs

__all__ = ["FusedPrior", "fused_rollout", "supports_fused_rollout"]


def _stack_layers(sequential: nn.Module) -> bool:
    return isinstance(sequential, nn.Sequential) and all(
        type(m) in (nn.Linear, nn.SiLU, DreamerV3RMSNorm) for m in sequential
    )


def supports_fused_rollout(rollout: nn.Module) -> bool:
    """Whether :func:`fused_rollout` can run ``rollout`` (TorchRL's tensor path over a block-GRU RSSM)."""
    prior = getattr(rollout.rssm_prior, "module", None)
    posterior = getattr(rollout.rssm_posterior, "module", None)
    if not (rollout._fast_path and isinstance(prior, RSSMPriorV3) and type(posterior) is RSSMPosteriorV3):
        return False
    rnn = prior.rnn
    return (
        prior.recurrent_model == "block_gru"
        and all(type(m) is DreamerV3BlockLinear for m in rnn.hidden_layers[::3])
        and all(_stack_layers(s) for s in (prior.rnn_to_prior_projector, posterior.obs_rnn_to_post_projector))
        and type(posterior.obs_rnn_to_post_projector[0]) is nn.Linear
    )


def _run(value: torch.Tensor, layers) -> torch.Tensor:
    """A ``Linear / RMSNorm / SiLU`` stack (RMSNorm in the input's dtype: TorchRL's for float32, which casts to it)."""
    for layer in layers:
        if type(layer) is nn.Linear:
            value = F.linear(value, layer.weight, layer.bias)
        elif type(layer) is nn.SiLU:
            value = F.silu(value)
        elif type(layer) is DreamerV3RMSNorm:
            # F.rms_norm's formula, written out: on CPU it dispatches about three times as many operators.
            value = value * torch.rsqrt(value.pow(2).mean(-1, keepdim=True) + layer.eps) * layer.weight.to(value.dtype)
        else:  # a further block linear of the GRU
            value = layer(value)
    return value


def _straight_through(logits: torch.Tensor, unimix: float, uniform: torch.Tensor) -> torch.Tensor:
    """TorchRL's straight-through categorical sample (``_straight_through_categorical``) from given uniforms."""
    probs = unimix_probs(logits, unimix)
    index = (uniform.unsqueeze(-1) > probs.cumsum(-1)).sum(-1).clamp_max(probs.shape[-1] - 1)
    one_hot = torch.zeros_like(probs).scatter_(-1, index.unsqueeze(-1), 1.0)
    return probs + (one_hot - probs).detach()


def _block_diagonal(weight: torch.Tensor) -> torch.Tensor:
    """A block linear's ``[blocks, in, out]`` weight as one dense ``[blocks * in, blocks * out]`` matrix."""
    return torch.block_diag(*weight.unbind(0))


def _affine(bias: torch.Tensor, value: torch.Tensor, weight: torch.Tensor) -> torch.Tensor:
    return torch.addmm(bias, value, weight) if value.dim() == 2 else bias + value @ weight


class FusedPrior:
    """A block-GRU :class:`~torchrl.modules.RSSMPriorV3`'s weights laid out for fewer operators per step.

    Build it inside the computation it serves (each update): the layouts are functions of the
    parameters, so autograd reaches them. ``FusedPrior(prior)(state, belief, action)`` returns what
    ``prior(state, belief, action)`` returns (TorchRL's prior forward, the sample drawn the same way).
    """

    def __init__(self, prior: RSSMPriorV3):
        self.prior = prior
        rnn = prior.rnn
        first, blocks, belief_dim = rnn.hidden_layers[0], rnn.num_blocks, rnn.belief_dim
        # The first GRU layer reads [h_k, features] per block k: a block-diagonal part for h and one
        # dense part per projection of the features (belief, state, action[, context]).
        block_in = belief_dim // blocks
        parts = first.weight[:, block_in:].permute(1, 0, 2).flatten(1).split(rnn.belief_projection[0].out_features)
        self.step_weight = torch.cat([_block_diagonal(first.weight[:, :block_in]), parts[0], parts[1]], 0)
        self.input_weights, self.first_bias = parts[2:], first.bias
        gate_order = torch.arange(3 * belief_dim, device=first.bias.device).view(blocks, 3, belief_dim // blocks)
        gate_order = gate_order.transpose(0, 1).flatten()  # columns [reset | candidate | update]
        self.gate_weight = _block_diagonal(rnn.gates.weight)[:, gate_order]
        self.gate_bias = rnn.gates.bias[gate_order]
        self.rest = list(rnn.hidden_layers[1:])

    def input_share(self, action: torch.Tensor) -> torch.Tensor:
        """The first GRU layer's bias plus the share of the action (and context) projections, ``[..., belief]``."""
        rnn = self.prior.rnn
        if not action.is_floating_point():
            action = action.to(self.first_bias.dtype)
        context = None
        if hasattr(rnn, "context_projection"):  # ContextBlockGRU: the input is [a, c]
            action, context = action.split([rnn.action_dim, rnn.context_dim], -1)
        projected = [rnn.action_projection(action / action.detach().abs().clamp_min(1))]
        if context is not None:
            projected.append(rnn.context_projection(context.detach().to(self.first_bias.dtype)))
        return self.first_bias + sum(p @ w for p, w in zip(projected, self.input_weights, strict=True))

    def belief(self, state: torch.Tensor, belief: torch.Tensor, input_share: torch.Tensor) -> torch.Tensor:
        """The block GRU's ``h' = f(h, z, a[, c])``."""
        rnn = self.prior.rnn
        features = torch.cat([belief, _run(belief, rnn.belief_projection), _run(state, rnn.state_projection)], -1)
        value = _run(_affine(input_share, features, self.step_weight), self.rest)
        reset, candidate, update = _affine(self.gate_bias, value, self.gate_weight).chunk(3, -1)
        candidate = (reset.sigmoid() * candidate).tanh()
        update = (update - 1.0).sigmoid()
        return update * candidate + (1 - update) * belief

    def logits(self, belief: torch.Tensor) -> torch.Tensor:
        prior = self.prior
        logits = _run(belief, prior.rnn_to_prior_projector)
        return logits.view(*logits.shape[:-1], prior.num_categoricals, prior.num_classes)

    def __call__(self, state, belief, action):
        belief = self.belief(state, belief, self.input_share(action))
        logits = self.logits(belief)
        uniform = torch.rand(logits.shape[:-1], device=logits.device)
        return logits, _straight_through(logits, self.prior.unimix, uniform).flatten(-2), belief


def fused_rollout(rollout, state, belief, action, embedding, reset):
    """TorchRL's ``RSSMRolloutV3._loop(state, belief, action, embedding, reset)``, fused (see the module docstring).

    Examples:
        >>> import torch
        >>> from torchrl_dali.modules.world_model import ContextWorldModel
        >>> wm = ContextWorldModel((5,), 2, size="tiny")
        >>> args = (torch.zeros(3, 64), torch.zeros(3, 64), torch.randn(3, 6, 2), torch.randn(3, 6, 64),
        ...         torch.zeros(3, 6, 1, dtype=torch.bool))
        >>> torch.manual_seed(0); fused = fused_rollout(wm.rollout, *args)  # doctest: +ELLIPSIS
        <...>
        >>> torch.manual_seed(0); loop = wm.rollout._loop(*args)  # doctest: +ELLIPSIS
        <...>
        >>> all(torch.allclose(a, b, atol=1e-5) for a, b in zip(fused, loop))
        True
    """
    prior, posterior = FusedPrior(rollout.rssm_prior.module), rollout.rssm_posterior.module
    batch, steps = action.shape[:-2], action.shape[-2]
    uniforms = torch.rand(steps, 2, *batch, posterior.num_categoricals, device=action.device).flatten(2, -2)
    # One batch dimension inside (torch.addmm), restored at the end.
    state, belief = state.reshape(-1, state.shape[-1]), belief.reshape(-1, belief.shape[-1])
    action, embedding, reset = (value.reshape(-1, *value.shape[-2:]) for value in (action, embedding, reset))
    masked_actions = torch.where(reset, 0, action)
    input_share = prior.input_share(masked_actions)  # every step at once
    projector = posterior.obs_rnn_to_post_projector
    post_weight = projector[0].weight[:, : belief.shape[-1]].t()
    post_embedding = F.linear(embedding, projector[0].weight[:, belief.shape[-1] :], projector[0].bias)
    post_layers = list(projector[1:])

    outputs = [[] for _ in range(5)]  # masked states, masked beliefs, posterior logits, next states, next beliefs
    for t in range(steps):
        state = torch.where(reset[:, t], 0, state)
        belief = torch.where(reset[:, t], 0, belief)
        outputs[0].append(state)
        outputs[1].append(belief)
        belief = prior.belief(state, belief, input_share[:, t])
        logits = _run(torch.addmm(post_embedding[:, t], belief, post_weight), post_layers)
        logits = logits.view(*logits.shape[:-1], posterior.num_categoricals, posterior.num_classes)
        state = _straight_through(logits, posterior.unimix, uniforms[t, 1]).flatten(-2)
        for values, value in zip(outputs[2:], (logits, state, belief), strict=True):
            values.append(value)
    states, beliefs, posterior_logits, next_states, next_beliefs = (
        torch.stack(values, -3 if i == 2 else -2) for i, values in enumerate(outputs)
    )
    prior_logits = prior.logits(next_beliefs)  # every step at once: the rollout does not sample the prior
    out = (states, beliefs, masked_actions, prior_logits, posterior_logits, next_states, next_beliefs)
    return tuple(value.reshape(*batch, *value.shape[1:]) for value in out)
