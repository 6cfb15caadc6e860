"""The linear probe's statistics: a closed-form ridge fit (:func:`ridge_probe`) and R² (:func:`r2_score`).

A leaf (torch only) shared by the training-time probe of ĉ and the evaluation's probes, so that every
figure of "how well does ĉ read the context" comes from the same fit and the same score.

>>> import torch
>>> x = torch.randn(200, 4, generator=torch.Generator().manual_seed(0))
>>> y = x[:, :2] * 3.0 - 1.0
>>> probe = ridge_probe(x[:100], y[:100], l2=1e-6)
>>> r2_score(probe(x[100:]), y[100:]).gt(0.999).tolist()
[True, True]
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor

__all__ = ["LinearProbe", "ridge_probe", "r2_score", "r2_or_nan"]


@dataclass
class LinearProbe:
    """``targets ≈ features @ weight + bias``."""

    weight: Tensor  # [F, P]
    bias: Tensor  # [P]

    def __call__(self, features: Tensor) -> Tensor:
        return features.to(self.weight.dtype) @ self.weight + self.bias


def ridge_probe(features: Tensor, targets: Tensor, l2: float = 1e-3) -> LinearProbe:
    """Closed-form ridge regression (float64): minimises ``mean ||y - x W - b||² + l2 * ||W diag(std_x)||²``
    from ``features`` ``[N, F]`` to ``targets`` ``[N, P]`` (the penalty ``l2 >= 0`` on standardised features, so it
    does not depend on their units; the bias is free).

    Examples:
        >>> import torch
        >>> x = torch.randn(100, 3, generator=torch.Generator().manual_seed(0))
        >>> y = x @ torch.tensor([[1.0], [2.0], [-1.0]]) + 0.5
        >>> probe = ridge_probe(x, y, l2=0.0)
        >>> torch.allclose(probe(x), y.double(), atol=1e-6)
        True
    """
    if features.dim() != 2 or targets.dim() != 2 or features.shape[0] != targets.shape[0]:
        raise ValueError(
            f"expected features [N, F] and targets [N, P] with the same N, got {tuple(features.shape)} "
            f"and {tuple(targets.shape)}"
        )
    if l2 < 0:
        raise ValueError(f"l2 must be >= 0, got {l2!r}")
    x, y = features.detach().double(), targets.detach().double()
    x_mean, y_mean = x.mean(0), y.mean(0)
    x_std = x.std(0, unbiased=False).clamp_min(1e-12)
    xs = (x - x_mean) / x_std
    gram = xs.T @ xs / len(xs) + l2 * torch.eye(xs.shape[1], dtype=xs.dtype)
    w = torch.linalg.lstsq(gram, xs.T @ (y - y_mean) / len(xs)).solution  # [F, P], robust if singular
    weight = w / x_std[:, None]
    return LinearProbe(weight=weight, bias=y_mean - x_mean @ weight)


def r2_score(prediction: Tensor, target: Tensor) -> Tensor:
    """Coefficient of determination per output column, ``[P]`` (1 is perfect, 0 is the mean, < 0 worse).

    Examples:
        >>> import torch
        >>> r2_score(torch.tensor([[1.0], [2.0], [3.0]]), torch.tensor([[1.0], [2.0], [4.0]]))
        tensor([0.7857], dtype=torch.float64)
    """
    if prediction.shape != target.shape or prediction.dim() != 2:
        raise ValueError(
            f"expected prediction and target of the same [N, P] shape, got {tuple(prediction.shape)} "
            f"and {tuple(target.shape)}"
        )
    p, t = prediction.double(), target.double()
    ss_res = (t - p).pow(2).sum(0)
    ss_tot = (t - t.mean(0)).pow(2).sum(0).clamp_min(1e-12)
    return 1.0 - ss_res / ss_tot


def r2_or_nan(prediction: Tensor, target: Tensor) -> Tensor:
    """:func:`r2_score`, NaN for a column whose target does not vary (an R² relative to no spread means
    nothing: not logged, not plotted), and for all columns under 2 rows.

    Examples:
        >>> import torch
        >>> target = torch.tensor([[1.0, 5.0], [2.0, 5.0], [4.0, 5.0]])  # the second factor is constant
        >>> r2_or_nan(target + 0.1, target)
        tensor([0.9936,    nan], dtype=torch.float64)
    """
    r2 = r2_score(prediction, target)
    constant = target.double().var(0, unbiased=False) < 1e-12
    return torch.where(constant | (len(target) < 2), torch.full_like(r2, float("nan")), r2)
