"""TorchRL's DreamerV3 world-model loss terms as single autograd nodes (same values, same gradients, fewer operators).

Used by :class:`~torchrl_dali.objectives.world_model_loss.DALIWorldModelLoss`'s
lean path. Each function computes what the named TorchRL code computes, up to
floating-point summation order:

- :func:`kl_terms`: :func:`torchrl.objectives.categorical_kl_terms` (the
  dynamics and representation KL with unimix and free nats on the sum over
  the categoricals). The softmax over a short class axis (8 or 32 classes) is
  written out (``exp(l - max) / sum``): ATen's CPU softmax kernel costs about
  140 ns per row of 8 classes, ten times the four elementwise operators.
- :func:`two_hot_loss`: the mean of :func:`torchrl.objectives.two_hot_cross_entropy`
  and, from the same exponentials, :func:`torchrl.objectives.two_hot_decode`
  (TorchRL's paired formula, so mirror-symmetric logits still decode to exactly zero).
- :func:`symlog_reconstruction`: the squared (or absolute) error between
  ``symlog(target)`` and ``symlog(symexp(y))`` of a decoder output ``y``,
  summed over features and averaged over the batch; the gradient with
  respect to ``y`` treats ``symlog(symexp(y))`` as ``y`` (its derivative is 1
  analytically; TorchRL's autograd evaluates it as ``exp|y| / (1 + expm1|y|)``).
"""

from __future__ import annotations

import torch
from torchrl.objectives import symexp, symlog

__all__ = ["kl_terms", "two_hot_loss", "symlog_reconstruction", "two_hot_indices"]


def _softmax(logits: torch.Tensor) -> torch.Tensor:
    weights = (logits - logits.amax(-1, keepdim=True)).exp()
    return weights / weights.sum(-1, keepdim=True)


class _KLTerms(torch.autograd.Function):
    @staticmethod
    def forward(ctx, posterior_logits, prior_logits, free_nats, unimix):
        classes = posterior_logits.shape[-1]
        soft_post, soft_prior = _softmax(posterior_logits), _softmax(prior_logits)
        if unimix:
            post = soft_post * (1 - unimix) + unimix / classes
            prior = soft_prior * (1 - unimix) + unimix / classes
        else:
            post, prior = soft_post, soft_prior
        log_ratio = post.log() - prior.log()
        kl = (post * log_ratio).sum((-1, -2))
        count = kl.numel()
        if free_nats:
            # clamp_min's gradient above the bound; at the bound itself torch < 2.14 passes it and 2.14 does
            # not. A row exactly on the bound has probability zero (the tests keep rows off it).
            active = kl >= free_nats
            kl = kl.clamp_min(free_nats)
        else:
            active = None
        value = kl.mean()
        ctx.save_for_backward(soft_post, soft_prior, post, prior, log_ratio, active)
        ctx.unimix, ctx.count = unimix, count
        return value, value.clone()

    @staticmethod
    def backward(ctx, grad_dynamic, grad_representation):
        soft_post, soft_prior, post, prior, log_ratio, active = ctx.saved_tensors
        scale = 1 - ctx.unimix
        shape = (*soft_post.shape[:-2], 1, 1)

        def row_scale(grad):
            value = grad / ctx.count
            if active is not None:
                return active.to(soft_post.dtype).reshape(shape) * value
            return value.expand(shape)

        # Dynamics: d(-sum sg(p) log q) / d prior_logits; representation: d(sum p (log p - sg(log q))) / d post_logits.
        a = (post / prior) * -scale
        grad_prior = soft_prior * (a - (a * soft_prior).sum(-1, keepdim=True)) * row_scale(grad_dynamic)
        a = log_ratio * scale
        grad_post = soft_post * (a - (a * soft_post).sum(-1, keepdim=True)) * row_scale(grad_representation)
        return grad_post, grad_prior, None, None


def kl_terms(
    posterior_logits: torch.Tensor, prior_logits: torch.Tensor, free_nats: float = 1.0, unimix: float = 0.01
) -> tuple[torch.Tensor, torch.Tensor]:
    """:func:`torchrl.objectives.categorical_kl_terms`: ``(dynamics, representation)`` scalar KL losses.

    Examples:
        >>> import torch
        >>> from torchrl.objectives import categorical_kl_terms
        >>> post, prior = torch.randn(5, 4, 8), torch.randn(5, 4, 8)
        >>> torch.allclose(torch.stack(kl_terms(post, prior, 1.0, 0.01)),
        ...                torch.stack(categorical_kl_terms(post, prior, 1.0, 0.01)))
        True
    """
    if not 0 <= unimix < 1:
        raise ValueError(f"unimix must be in [0, 1), got {unimix}.")
    return _KLTerms.apply(posterior_logits, prior_logits, free_nats, unimix)


def two_hot_indices(target: torch.Tensor, bins: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """The two bins of :func:`torchrl.objectives.two_hot_encode` and their weights: ``[*shape, 2]`` each."""
    bins = bins.to(device=target.device, dtype=target.dtype)
    x = target.clamp(bins[0], bins[-1])
    # (x >= bins).sum() - 1 for an ascending support.
    lower = (torch.searchsorted(bins, x.contiguous(), right=True) - 1).clamp_(0, bins.numel() - 2)
    lower_value, upper_value = bins[lower], bins[lower + 1]
    upper_weight = (x - lower_value) / (upper_value - lower_value)
    return torch.stack([lower, lower + 1], -1), torch.stack([1 - upper_weight, upper_weight], -1)


def _paired_decode(weights: torch.Tensor, total: torch.Tensor, bins: torch.Tensor) -> torch.Tensor:
    """TorchRL's ``two_hot_decode`` from its shifted exponentials ``weights`` and their sum."""
    size = weights.shape[-1]
    midpoint = size // 2
    lower = weights[..., :midpoint].flip(-1)
    lower_bins = bins[:midpoint].flip(-1)
    if size % 2:
        upper, upper_bins = weights[..., midpoint + 1 :], bins[midpoint + 1 :]
        center = weights[..., midpoint] * bins[midpoint]
    else:
        upper, upper_bins = weights[..., midpoint:], bins[midpoint:]
        center = None
    expectation = ((upper - lower) * upper_bins + lower * (upper_bins + lower_bins)).sum(-1)
    if center is not None:
        expectation = expectation + center
    return expectation / total


class _TwoHotLoss(torch.autograd.Function):
    @staticmethod
    def forward(ctx, logits, target, bins, decode_bins):
        shift = logits.amax(-1, keepdim=True)
        weights = (logits - shift).exp()
        total = weights.sum(-1)
        log_total = total.log().unsqueeze(-1) + shift
        index, pair = two_hot_indices(target, bins)
        # -(two_hot * log_softmax).sum(-1), on the two non-zero entries.
        loss = -(pair * (logits.gather(-1, index) - log_total)).sum(-1).mean()
        decoded = None
        if decode_bins is not None:
            decoded = _paired_decode(weights, total, decode_bins.to(device=weights.device, dtype=weights.dtype))
        ctx.save_for_backward(weights, total, index, pair)
        if decoded is not None:
            ctx.mark_non_differentiable(decoded)
        return loss, decoded

    @staticmethod
    def backward(ctx, grad, _):
        weights, total, index, pair = ctx.saved_tensors
        grad = grad / total.numel()
        # softmax * sum(two_hot) - two_hot, times the mean's gradient.
        out = weights * (pair.sum(-1, keepdim=True) * grad / total.unsqueeze(-1))
        out.scatter_add_(-1, index, pair * -grad)
        return out, None, None, None


def two_hot_loss(
    logits: torch.Tensor, target: torch.Tensor, bins: torch.Tensor, decode_bins: torch.Tensor | None = None
) -> tuple[torch.Tensor, torch.Tensor | None]:
    """The mean two-hot cross-entropy of ``logits`` ``[*B, K]`` against raw targets ``[*B]`` or ``[*B, 1]``.

    Returns:
        ``(loss, decoded)``: the scalar loss, and with ``decode_bins`` the (non-differentiable)
        :func:`torchrl.objectives.two_hot_decode` of ``logits`` on that support, ``[*B]``, else None.

    Examples:
        >>> import torch
        >>> from torchrl.objectives import two_hot_cross_entropy, two_hot_decode
        >>> from torchrl.modules.models.model_based import _default_bins
        >>> bins, logits, target = _default_bins(15), torch.randn(6, 15), torch.randn(6, 1)
        >>> loss, decoded = two_hot_loss(logits, target, bins, decode_bins=bins)
        >>> torch.allclose(loss, two_hot_cross_entropy(logits, target, bins).mean())
        True
        >>> torch.allclose(decoded, two_hot_decode(logits, bins))
        True
    """
    if target.shape == (*logits.shape[:-1], 1):
        target = target.squeeze(-1)
    if target.shape != logits.shape[:-1]:
        raise ValueError(f"target shape must be {logits.shape[:-1]} or {(*logits.shape[:-1], 1)}, got {target.shape}.")
    return _TwoHotLoss.apply(logits, target, bins, decode_bins)


class _SymlogReconstruction(torch.autograd.Function):
    @staticmethod
    def forward(ctx, prediction, target, kind, rows):
        reconstruction = symexp(prediction)
        error = target - symlog(reconstruction)
        ctx.save_for_backward(error)
        ctx.kind, ctx.rows = kind, rows
        ctx.mark_non_differentiable(reconstruction)
        return (error.pow(2) if kind == "l2" else error.abs()).sum() / rows, reconstruction

    @staticmethod
    def backward(ctx, grad, _):
        (error,) = ctx.saved_tensors
        scale = grad / ctx.rows
        return (error * (-2 * scale) if ctx.kind == "l2" else error.sign() * -scale), None, None, None


def symlog_reconstruction(
    prediction: torch.Tensor, target: torch.Tensor, batch_dims: int, kind: str = "l2", global_average: bool = False
) -> tuple[torch.Tensor, torch.Tensor]:
    """The symlog reconstruction loss of a decoder output ``prediction`` (in symlog space) for a raw ``target``.

    ``mean over the batch of sum over features of (symlog(target) - symlog(symexp(prediction)))**2``
    (``kind="l1"``: the absolute error; ``global_average``: the mean over all entries).

    Returns:
        ``(loss, symexp(prediction))``: the scalar loss and the (non-differentiable) reconstruction.

    Examples:
        >>> import torch
        >>> from torchrl.objectives import symexp, symlog
        >>> y, target = torch.randn(4, 3, 5), torch.randn(4, 3, 5)
        >>> reference = (symlog(target) - symlog(symexp(y))).pow(2).sum(-1).mean()
        >>> loss, reconstruction = symlog_reconstruction(y, target, 2)
        >>> torch.allclose(loss, reference), torch.equal(reconstruction, symexp(y))
        (True, True)
    """
    if kind not in ("l1", "l2"):
        raise ValueError(f"unknown reconstruction loss {kind!r}; allowed values are ['l1', 'l2']")
    rows = prediction.numel() if global_average else prediction.shape[:batch_dims].numel()
    return _SymlogReconstruction.apply(prediction, symlog(target), kind, rows)
