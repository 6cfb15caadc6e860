"""Pure tensor maths of DALI's context losses (paper, Eqs. 1-2, Algorithms 2 and 4).

Each term is the squared L2 norm over features (``feature_reduction="sum"``; ``"mean"`` divides by
their number), then a (masked) mean over every leading entry (the ``1/B`` of Algorithms 2 and 4).
"""

from __future__ import annotations

from torch import Tensor

__all__ = ["forward_dynamics_loss", "cross_modal_loss", "masked_mean", "standardize_context"]

_FEATURE_REDUCTIONS = ("sum", "mean")
#: How L_cross reads ĉ's scale: as it is (Eq. 2), or standardised over the batch (see :func:`cross_modal_loss`).
CONTEXT_NORMS = ("none", "batch")


def masked_mean(values: Tensor, mask: Tensor | None = None) -> Tensor:
    """Mean of ``values`` ``[...]`` where ``mask`` (``[...]`` or ``[..., 1]``) is true (all false: 0, not NaN).

    Examples:
        >>> import torch
        >>> masked_mean(torch.tensor([1.0, 2.0, 9.0]), torch.tensor([True, True, False]))
        tensor(1.5000)
    """
    if mask is None:
        return values.mean()
    if mask.shape != values.shape and mask.shape == values.shape + (1,):
        mask = mask.squeeze(-1)
    if mask.shape != values.shape:
        raise ValueError(f"mask shape {tuple(mask.shape)} does not match the loss entries {tuple(values.shape)}")
    weight = mask.to(values.dtype)
    return (values * weight).sum() / weight.sum().clamp_min(1.0)


def _squared_norm(error: Tensor, feature_reduction: str) -> Tensor:
    if feature_reduction not in _FEATURE_REDUCTIONS:
        raise ValueError(
            f"unknown feature_reduction {feature_reduction!r}; allowed values are {list(_FEATURE_REDUCTIONS)}"
        )
    squared = error.pow(2)
    return squared.sum(-1) if feature_reduction == "sum" else squared.mean(-1)


def forward_dynamics_loss(
    prediction: Tensor,
    target: Tensor,
    mask: Tensor | None = None,
    *,
    feature_reduction: str = "sum",
) -> Tensor:
    """L_FD = E ||target - prediction||² (Eq. 1), a scalar; ``target`` ``[..., D]`` is detached (pixels: θ gets
    nothing), ``mask`` ``[...]`` selects the entries to average.

    Examples:
        >>> import torch
        >>> forward_dynamics_loss(torch.zeros(2, 3), torch.ones(2, 3))
        tensor(3.)
    """
    if prediction.shape != target.shape:
        raise ValueError(
            f"prediction {tuple(prediction.shape)} and target {tuple(target.shape)} must have the same shape"
        )
    return masked_mean(_squared_norm(target.detach() - prediction, feature_reduction), mask)


def standardize_context(context: Tensor, mask: Tensor | None = None, eps: float = 1e-6) -> Tensor:
    """``ĉ`` standardised per dimension over every leading entry (where ``mask``), gradient through the
    statistics: a loss on it gets no gradient along ``ĉ``'s overall scale.

    Examples:
        >>> import torch
        >>> c = standardize_context(torch.tensor([[1.0, 10.0], [3.0, 30.0]]))
        >>> c
        tensor([[-1.0000, -1.0000],
                [ 1.0000,  1.0000]])
    """
    flat = context.reshape(-1, context.shape[-1])
    weight = flat.new_ones(flat.shape[0], 1) if mask is None else mask.reshape(-1, 1).to(flat.dtype)
    n = weight.sum().clamp_min(1.0)
    mean = (weight * flat).sum(0) / n
    var = (weight * (flat - mean).pow(2)).sum(0) / n
    return (context - mean) / (var + eps).sqrt()


def cross_modal_loss(
    context: Tensor,
    latent: Tensor,
    maps,
    mask: Tensor | None = None,
    *,
    feature_reduction: str = "sum",
    detach_latent: bool = True,
    context_norm: str = "none",
) -> tuple[Tensor, Tensor]:
    """L_cross's two terms, Eq. 2: ``(E||z - W_z ĉ||², E||ĉ - W_ĉ z||²)``, two scalars.

    ``z`` is detached (``detach_latent``; Algorithms 2 and 4); ``ĉ`` and both maps get gradients. Eq. 2
    pulls ``ĉ``'s scale towards 0 (the ĉ-term falls as ``ĉ`` shrinks while ``W_z`` grows);
    ``context_norm="batch"`` (not in the paper) reads ``ĉ`` standardised over the batch
    (:func:`standardize_context`), which removes that pull; ``"none"`` is Eq. 2 as written.

    Args:
        context: ``[..., context_dim]``, ``ĉ_t``.
        latent: ``[..., latent_dim]``, the flat one-hot posterior sample ``z_t``.
        maps: with ``to_latent`` and ``to_context`` (:class:`~torchrl_dali.modules.cross_modal.CrossModalMaps`).
        mask: optional ``[...]`` bool, the entries to average.
        feature_reduction: ``"sum"`` or ``"mean"``.
        detach_latent: detach ``z`` (default).
        context_norm: ``"none"`` or ``"batch"``.

    Examples:
        >>> import torch
        >>> from torchrl_dali.modules.cross_modal import CrossModalMaps
        >>> maps = CrossModalMaps(context_dim=2, latent_dim=4)
        >>> loss_z, loss_c = cross_modal_loss(torch.randn(5, 2), torch.randn(5, 4), maps)
        >>> loss_z.shape, loss_c.shape
        (torch.Size([]), torch.Size([]))
    """
    if context.shape[:-1] != latent.shape[:-1]:
        raise ValueError(
            f"context {tuple(context.shape)} and latent {tuple(latent.shape)} must share their leading dimensions"
        )
    if context_norm not in CONTEXT_NORMS:
        raise ValueError(f"unknown context_norm {context_norm!r}; allowed values are {list(CONTEXT_NORMS)}")
    if detach_latent:
        latent = latent.detach()
    if context_norm == "batch":
        context = standardize_context(context, mask)
    loss_z = masked_mean(_squared_norm(latent - maps.to_latent(context), feature_reduction), mask)
    loss_c = masked_mean(_squared_norm(context - maps.to_context(latent), feature_reduction), mask)
    return loss_z, loss_c
