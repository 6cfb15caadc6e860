"""The context encoder ``g_φ``: a K-token window to the context embedding ``ĉ_t``."""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from torchrl_dali.modules.forward_model import RunningNorm

__all__ = ["ContextEncoder"]


class ContextEncoder(nn.Module):
    """One transformer block over a window of tokens, mean-pooled to ``ĉ`` (paper, Appendix C).

    ``x = dense(norm(tokens)) + pos``; ``y = x + attn(LN(x))`` (one head, no
    mask); ``u = LN(y)``; ``v = u + MLP(u)`` (two 256-unit SiLU layers);
    ``ĉ = dense(mean_K(v))``.

    Pooling, which the paper leaves open, is a mean over the K slots, and the
    learned positional embedding is indexed by a slot's distance from the
    window end (0 for the newest token), so the same weights read any window
    length ``K <= max_window``. It starts at the scale of the token projection
    (``position_init_std``), not near zero: telling neighbouring slots apart
    is what lets attention compare consecutive steps (accelerations), and a
    near-zero start learned that much more slowly in our identifiability runs.

    ``norm`` standardises each token feature with moving statistics
    (:class:`~torchrl_dali.modules.forward_model.RunningNorm`, updated only by
    :meth:`update_statistics`, which :class:`ForwardDynamicsLoss` calls in
    training mode): raw state features differ in scale by 10x or more, and
    without it the context was learned several times more slowly. Zero-padded
    slots (before an episode start) are not masked, as in the paper: they are
    encoded like any token, the same way online and in training.

    Args:
        token_dim: size of one token ``[o_τ, a_{τ-1}]``.
        context_dim: size of ``ĉ`` (paper: 8).
        hidden: width of every hidden layer (paper: 256).
        max_window: largest window length the positional embedding covers.
        normalize_tokens: standardise tokens with moving statistics.
        position_init_std: standard deviation of the initial positional embedding.
        momentum: weight of a new batch in the token statistics.

    Examples:
        >>> import torch
        >>> enc = ContextEncoder(token_dim=10, context_dim=8, hidden=32)
        >>> enc(torch.randn(4, 16, 10)).shape
        torch.Size([4, 8])
        >>> enc(torch.randn(2, 3, 64, 10)).shape
        torch.Size([2, 3, 8])
    """

    def __init__(
        self,
        token_dim: int,
        context_dim: int = 8,
        hidden: int = 256,
        max_window: int = 256,
        *,
        normalize_tokens: bool = True,
        position_init_std: float = 0.5,
        momentum: float = 0.01,
    ):
        super().__init__()
        for name, value in (
            ("token_dim", token_dim),
            ("context_dim", context_dim),
            ("hidden", hidden),
            ("max_window", max_window),
        ):
            if not isinstance(value, int) or value < 1:
                raise ValueError(f"{name} must be a positive integer, got {value!r}")
        self.token_dim = token_dim
        self.context_dim = context_dim
        self.hidden = hidden
        self.max_window = max_window
        self.normalize_tokens = normalize_tokens
        self.token_norm = RunningNorm(token_dim, momentum=momentum)
        self.input = nn.Linear(token_dim, hidden)
        # [distance from the window end, hidden]
        self.position = nn.Parameter(torch.randn(max_window, hidden) * position_init_std)
        self.norm_attn = nn.LayerNorm(hidden)
        self.qkv = nn.Linear(hidden, 3 * hidden)
        self.attn_out = nn.Linear(hidden, hidden)
        self.norm_mlp = nn.LayerNorm(hidden)
        self.mlp = nn.Sequential(nn.Linear(hidden, hidden), nn.SiLU(), nn.Linear(hidden, hidden), nn.SiLU())
        self.output = nn.Linear(hidden, context_dim)

    def features(self, window: Tensor) -> Tensor:
        """The pooled ``hidden``-sized features before the output layer, ``[..., hidden]``."""
        if window.dim() < 2 or window.shape[-1] != self.token_dim:
            raise ValueError(
                f"expected a window [..., K, token_dim] with token_dim={self.token_dim}, "
                f"got shape {tuple(window.shape)} (last dimension {window.shape[-1] if window.dim() else None})"
            )
        K = window.shape[-2]
        if not 1 <= K <= self.max_window:
            raise ValueError(f"window length K={K} must be between 1 and max_window={self.max_window}")
        # Slot j of K is K-1-j steps before the window end.
        if self.normalize_tokens:
            window = self.token_norm(window)
        x = self.input(window) + self.position[:K].flip(0)
        q, k, v = self.qkv(self.norm_attn(x)).chunk(3, dim=-1)
        y = x + self.attn_out(F.scaled_dot_product_attention(q, k, v))
        u = self.norm_mlp(y)
        v = u + self.mlp(u)
        return v.mean(dim=-2)

    def update_statistics(self, tokens: Tensor, mask: Tensor | None = None) -> None:
        """Moves the token statistics towards a batch of real tokens ``[..., token_dim]`` (not padding)."""
        self.token_norm.update(tokens, mask)

    def forward(self, window: Tensor) -> Tensor:
        """Maps ``[..., K, token_dim]`` windows to ``[..., context_dim]`` embeddings ``ĉ``."""
        return self.output(self.features(window))
