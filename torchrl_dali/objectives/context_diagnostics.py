"""Does the forward model use ``ĉ`` as a context? The context-swap test and ĉ's spread (torch only).

A forward model that reads the context predicts an episode worse with *another* context's ``ĉ``.
:func:`context_swap_test` measures L_FD on whole episodes with each step's own ``ĉ_t``, the
episode's mean ``ĉ``, other contexts' mean ``ĉ`` and zero; the **swap ratio** (other / own mean) is
1.0 for a forward model that ignores the context. :func:`context_spread` compares ``ĉ``'s spread
within and between episodes. Both read :func:`forward_dynamics_rows` (L_FD's rows, paired as
:class:`~torchrl_dali.objectives.world_model_loss.DALIWorldModelLoss` pairs them).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor, nn

__all__ = ["FDRows", "forward_dynamics_rows", "context_swap_test", "context_spread"]


@dataclass
class FDRows:
    """L_FD's inputs along ``E`` episodes: ``[E, T', ·]`` tensors and the rows that count (``valid``, ``[E, T']``)."""

    observation: Tensor
    action: Tensor
    next_observation: Tensor
    context: Tensor
    valid: Tensor


@torch.no_grad()
def forward_dynamics_rows(
    context_source,
    observation: Tensor,
    action: Tensor,
    is_init: Tensor,
    next_observation: Tensor,
    context: Tensor | None = None,
) -> FDRows:
    """L_FD's rows of whole stored episodes ``[E, T]``, ``ĉ`` from ``context_source`` (no gradient).

    Row ``j < T - 1`` is ``(o_{j+1}, a_{j+1}, o_{j+2}, ĉ_{j+1})``; it counts when its window is full
    (``j + 2 >= K``) and ``o_{j+1}``, ``o_{j+2}`` lie in one episode.

    Args:
        context_source: an :class:`~torchrl_dali.modules.context_source.InferredContext`.
        observation, action, next_observation: ``[E, T, ·]`` (pixels: the detached CNN embedding).
        is_init: ``[E, T, 1]`` or ``[E, T]``.
        context: ``[E, T, C]``, the ``sequence_contexts`` of these inputs if already computed.
    """
    is_init = is_init.reshape(observation.shape[:-1] + (1,)).bool()
    if observation.dim() != 3 or observation.shape[1] < 2:
        raise ValueError(f"expected [E, T, D] episodes with T >= 2, got observation {tuple(observation.shape)}")
    if context is None:
        context = context_source.sequence_contexts(observation, action, is_init, next_observation)
    steps = torch.arange(observation.shape[1] - 1, device=observation.device)
    same_episode = ~is_init[:, 1:, 0]  # o_{j+1} and o_{j+2} in one episode: step j + 1 starts none
    valid = same_episode & (steps + 2 >= context_source.window)
    return FDRows(
        observation=next_observation[:, :-1],
        action=action[:, 1:],
        next_observation=next_observation[:, 1:],
        context=context[:, :-1],
        valid=valid,
    )


def _episode_means(rows: FDRows) -> Tensor:
    weight = rows.valid.unsqueeze(-1).to(rows.context.dtype)
    return (rows.context * weight).sum(1) / weight.sum(1).clamp_min(1.0)


def _losses(forward_model: nn.Module, rows: FDRows, context: Tensor) -> Tensor:
    """L_FD per episode, ``[E]``, with ``context`` (``[E, T', C]``) in the forward model (masked by ``rows.valid``)."""
    target = forward_model.standardize_delta(rows.next_observation - rows.observation)
    error = (forward_model(rows.observation, rows.action, context) - target).pow(2).sum(-1)  # [E, T']
    weight = rows.valid.to(error.dtype)
    return (error * weight).sum(1) / weight.sum(1).clamp_min(1.0)


@torch.no_grad()
def context_swap_test(forward_model: nn.Module, rows: FDRows, episode_context: Tensor) -> dict[str, float]:
    """L_FD of the forward model on whole episodes, with their own ``ĉ`` and with another context's.

    Args:
        forward_model: the :class:`~torchrl_dali.modules.forward_model.ForwardModel` to test (its
            statistics as they are).
        rows: :func:`forward_dynamics_rows` of ``E >= 2`` episodes.
        episode_context: ``[E, F]``, each episode's true context (only equality is used: which
            episodes share a context).

    Returns:
        Mean L_FD over episodes (standardised units) with ``own_step`` (each row's ``ĉ_t``), ``own_mean``
        (the episode's mean ``ĉ``), ``other`` (other contexts' episode means, averaged), ``zero``;
        ``swap_ratio`` = ``other / own_mean`` and ``zero_ratio`` = ``zero / own_mean``.

    Raises:
        ValueError: fewer than two distinct contexts, or shapes that do not fit.

    Examples:
        >>> import torch
        >>> from torchrl_dali.modules.forward_model import ForwardModel
        >>> fm = ForwardModel(obs_dim=2, action_dim=1, context_dim=3, hidden=8)
        >>> rows = FDRows(torch.randn(4, 5, 2), torch.randn(4, 5, 1), torch.randn(4, 5, 2),
        ...               torch.ones(4, 5, 3), torch.ones(4, 5, dtype=torch.bool))
        >>> round(context_swap_test(fm, rows, torch.arange(4.0)[:, None])["swap_ratio"], 6)  # a constant ĉ
        1.0
    """
    E = rows.context.shape[0]
    if episode_context.shape[0] != E:
        raise ValueError(f"episode_context has {episode_context.shape[0]} rows for {E} episodes")
    same = (episode_context[:, None, :] == episode_context[None, :, :]).all(-1)
    if bool(same.all()):
        raise ValueError("the swap test needs episodes of at least two distinct contexts")
    was_training = forward_model.training
    forward_model.eval()
    try:
        means = _episode_means(rows)
        expand = lambda c: c[:, None, :].expand_as(rows.context)  # noqa: E731
        own_step = _losses(forward_model, rows, rows.context)
        own_mean = _losses(forward_model, rows, expand(means))
        zero = _losses(forward_model, rows, torch.zeros_like(rows.context))
        other = torch.zeros(E, dtype=own_mean.dtype, device=own_mean.device)
        counts = (~same).sum(1)
        for shift in range(1, E):  # episode e with the mean ĉ of episode (e + shift) mod E
            partner = (torch.arange(E, device=same.device) + shift) % E
            keep = ~same[torch.arange(E, device=same.device), partner]
            if bool(keep.any()):
                losses = _losses(forward_model, rows, expand(means[partner]))
                other += torch.where(keep, losses, torch.zeros_like(losses))
        has_other = counts > 0
        other = other[has_other] / counts[has_other]
    finally:
        forward_model.train(was_training)
    out = {
        "own_step": float(own_step.mean()),
        "own_mean": float(own_mean.mean()),
        "other": float(other.mean()),
        "zero": float(zero.mean()),
    }
    out["swap_ratio"] = float(other.mean() / own_mean[has_other].mean().clamp_min(1e-12))
    out["zero_ratio"] = out["zero"] / max(out["own_mean"], 1e-12)
    return out


@torch.no_grad()
def context_spread(rows: FDRows) -> dict[str, float]:
    """``ĉ``'s spread within episodes against between them, averaged over its dimensions.

    Returns:
        ``within`` (root mean over episodes of the per-episode variance), ``between`` (standard
        deviation of the episode means) and ``between_within`` (above 1: ``ĉ`` moves more between
        contexts than along an episode).

    Examples:
        >>> import torch
        >>> c = torch.arange(3.0)[:, None, None].expand(3, 10, 2)  # constant in each episode
        >>> rows = FDRows(c, c, c, c, torch.ones(3, 10, dtype=torch.bool))
        >>> s = context_spread(rows)
        >>> round(s["within"], 6), round(s["between"], 3)
        (0.0, 0.816)
    """
    weight = rows.valid.unsqueeze(-1).to(rows.context.dtype)
    n = weight.sum(1).clamp_min(1.0)
    means = (rows.context * weight).sum(1) / n  # [E, C]
    variance = ((rows.context - means[:, None]).pow(2) * weight).sum(1) / n
    within = variance.mean(0).sqrt().mean()
    between = means.std(0, unbiased=False).mean()
    return {
        "within": float(within),
        "between": float(between),
        "between_within": float(between / within.clamp_min(1e-12)),
    }
