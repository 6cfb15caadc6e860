"""The cross-modal maps ``W_z`` and ``W_ĉ`` of L_cross (paper, Eq. 2)."""

from __future__ import annotations

from torch import Tensor, nn

__all__ = ["CrossModalMaps"]


class CrossModalMaps(nn.Module):
    """Two linear maps between the context embedding ``ĉ`` and the posterior sample ``z``.

    ``W_z: ĉ -> z`` and ``W_ĉ: z -> ĉ`` act on the flattened one-hot ``z``
    (``latent_dim = num_categoricals * num_classes``, TorchRL's ``"state"``).
    The paper calls them learnable matrices, so by default they have no bias:
    a bias would let ``W_ĉ`` explain the mean of ``ĉ`` without looking at
    ``z`` (and ``W_z`` the class frequencies without ``ĉ``), weakening the
    invertibility that keeps ``ĉ`` from collapsing; ``bias=True`` adds one.

    Args:
        context_dim: size of ``ĉ``.
        latent_dim: size of the flattened ``z``.
        bias: add a bias to both maps.

    Examples:
        >>> import torch
        >>> maps = CrossModalMaps(context_dim=8, latent_dim=32 * 32)
        >>> maps.to_latent(torch.randn(3, 8)).shape, maps.to_context(torch.randn(3, 1024)).shape
        (torch.Size([3, 1024]), torch.Size([3, 8]))
    """

    def __init__(self, context_dim: int, latent_dim: int, *, bias: bool = False):
        super().__init__()
        for name, value in (("context_dim", context_dim), ("latent_dim", latent_dim)):
            if not isinstance(value, int) or value < 1:
                raise ValueError(f"{name} must be a positive integer, got {value!r}")
        self.context_dim, self.latent_dim = context_dim, latent_dim
        self.w_z = nn.Linear(context_dim, latent_dim, bias=bias)
        self.w_c = nn.Linear(latent_dim, context_dim, bias=bias)

    def to_latent(self, context: Tensor) -> Tensor:
        """``W_z ĉ``: ``[..., context_dim]`` to ``[..., latent_dim]``."""
        if context.shape[-1] != self.context_dim:
            raise ValueError(f"expected context_dim={self.context_dim}, got last dimension {context.shape[-1]}")
        return self.w_z(context)

    def to_context(self, latent: Tensor) -> Tensor:
        """``W_ĉ z``: ``[..., latent_dim]`` to ``[..., context_dim]``."""
        if latent.shape[-1] != self.latent_dim:
            raise ValueError(f"expected latent_dim={self.latent_dim}, got last dimension {latent.shape[-1]}")
        return self.w_c(latent)

    def forward(self, context: Tensor, latent: Tensor) -> tuple[Tensor, Tensor]:
        """``(W_z ĉ, W_ĉ z)``."""
        return self.to_latent(context), self.to_context(latent)
