"""The context encoder ``g_φ``: a K-token window to the context embedding ``ĉ_t``."""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from torchrl_dali.data.windows import window_index
from torchrl_dali.modules.forward_model import RunningNorm

__all__ = ["ContextEncoder"]


class ContextEncoder(nn.Module):
    """One transformer block over a window of tokens, mean-pooled to ``ĉ`` (paper, Appendix C).

    ``x = dense(norm(tokens)) + pos``; ``y = x + attn(LN(x))`` (one head, no mask); ``u = LN(y)``;
    ``v = u + MLP(u)`` (two SiLU layers); ``ĉ = dense(mean_K(v))``. The paper leaves pooling open:
    a mean over the K slots. The learned positional embedding is indexed by a slot's distance from
    the window end, so the weights read any ``K <= max_window``; it starts at the token projection's
    scale (``position_init_std``: a near-zero start learned much more slowly). ``norm`` standardises
    token features with moving statistics (:meth:`update_statistics`, training mode only: raw
    features differ in scale by 10x or more). Zero-padded slots are not masked, as in the paper.
    :meth:`forward` reads windows ``[..., K, token_dim]`` (acting); :meth:`encode_sequence` gives the
    same ``ĉ`` for every window of stored sequences without building them (training).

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
        >>> from torchrl_dali.data.windows import sliding_windows
        >>> tokens, is_init = torch.randn(2, 20, 10), torch.zeros(2, 20, 1, dtype=torch.bool)
        >>> fast = enc.encode_sequence(tokens, is_init, 16)
        >>> torch.allclose(fast, enc(sliding_windows(tokens, is_init, 16)), atol=1e-6)
        True
    """

    #: Size (slots x hidden) of one chunk of the no-grad :meth:`encode_sequence` (its buffers stay in cache).
    chunk_elements = 2**18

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
        return self._block(self._project(window) + self._positions(K))

    def _project(self, tokens: Tensor) -> Tensor:
        """``dense(norm(tokens))``: the per-token part of the block."""
        if self.normalize_tokens:
            tokens = self.token_norm(tokens)
        return self.input(tokens)

    def _positions(self, K: int) -> Tensor:
        # Slot j of K is K-1-j steps before the window end.
        return self.position[:K].flip(0)

    def _block(self, x: Tensor) -> Tensor:
        """Attention + MLP over the ``[..., K, hidden]`` slots, mean-pooled to ``[..., hidden]``."""
        q, k, v = self.qkv(self.norm_attn(x)).chunk(3, dim=-1)
        y = x + self.attn_out(F.scaled_dot_product_attention(q, k, v))
        u = self.norm_mlp(y)
        v = u + self.mlp(u)
        return v.mean(dim=-2)

    def encode_sequence(
        self,
        tokens: Tensor,
        is_init: Tensor,
        window: int,
        *,
        next_tokens: Tensor | None = None,
        start: int = 0,
        stop: int | None = None,
    ) -> Tensor:
        """``ĉ`` of the K-token windows of stored sequences ``[..., stop - start, context_dim]``, no windows built.

        Equals ``self(sliding_windows(tokens, is_init, window)[..., start:stop, :, :])`` (with ``next_tokens``:
        the windows ending at each next token, :meth:`InferredContext.sequence_windows`) up to rounding, with
        the same gradients; without gradients it runs in chunks of about :attr:`chunk_elements` values.

        Args:
            tokens: ``[..., T, token_dim]``, e.g. :func:`~torchrl_dali.data.windows.context_tokens`.
            is_init: ``[..., T, 1]`` (bool).
            window: ``K``, at most :attr:`max_window`.
            next_tokens: ``[..., T, token_dim]``, the token ``[o_{t+1}, a_t]`` of each next observation.
            start, stop: the window ends (default: all ``T``).
        """
        if tokens.dim() < 2 or tokens.shape[-1] != self.token_dim:
            raise ValueError(
                f"expected tokens [..., T, token_dim] with token_dim={self.token_dim}, got shape {tuple(tokens.shape)}"
            )
        if next_tokens is not None and next_tokens.shape != tokens.shape:
            raise ValueError(
                f"next_tokens must have the shape of tokens {tuple(tokens.shape)}, got {tuple(next_tokens.shape)}"
            )
        if not isinstance(window, int) or not 1 <= window <= self.max_window:
            raise ValueError(
                f"window length K={window!r} must be an integer between 1 and max_window={self.max_window}"
            )
        D = self.token_dim
        index = window_index(is_init, window, start=start, stop=stop, shifted=next_tokens is not None)
        rows = [tokens.new_zeros(1, D), tokens.reshape(-1, D)]
        if next_tokens is not None:
            rows.append(next_tokens.reshape(-1, D).to(tokens.dtype))
        table = self._project(torch.cat(rows))  # row 0: the padding, input(norm(0))
        if torch.is_grad_enabled() and (table.requires_grad or self.position.requires_grad):
            pooled = self._block(F.embedding(index, table) + self._positions(window))
        else:
            with torch.no_grad():
                pooled = self._pooled_no_grad(table, index.reshape(-1, window))
            pooled = pooled.reshape(*index.shape[:-1], self.hidden)
        return self.output(pooled)

    @torch.no_grad()
    def _pooled_no_grad(self, table: Tensor, index: Tensor) -> Tensor:
        """:meth:`_block` of ``table[index] + positions`` (``index``: ``[W, K]``), chunk by chunk, in place."""
        W, K = index.shape
        Dh = self.hidden
        positions = self._positions(K)
        w_qkv, w_out = self.qkv.weight.t().contiguous(), self.attn_out.weight.t().contiguous()
        w_mlp = [layer.weight.t().contiguous() for layer in (self.mlp[0], self.mlp[2])]
        b_mlp = [self.mlp[0].bias, self.mlp[2].bias]
        chunk = max(1, min(W, self.chunk_elements // (K * Dh)))
        R = chunk * K
        x_buf, qkv_buf = table.new_empty(R, Dh), table.new_empty(R, 3 * Dh)
        h_buf, mean_buf = [table.new_empty(R, Dh), table.new_empty(R, Dh)], table.new_empty(chunk, Dh)
        pooled = table.new_empty(W, Dh)
        flat = index.reshape(-1)
        for first in range(0, W, chunk):
            c = min(chunk, W - first)
            r = c * K
            x = torch.index_select(table, 0, flat[first * K : first * K + r], out=x_buf[:r])
            x.view(c, K, Dh).add_(positions)
            a = F.layer_norm(x, (Dh,), self.norm_attn.weight, self.norm_attn.bias, self.norm_attn.eps)
            qkv = torch.mm(a, w_qkv, out=qkv_buf[:r]).add_(self.qkv.bias).view(c, 1, K, 3 * Dh)
            q, k, v = qkv.split(Dh, dim=-1)
            attended = F.scaled_dot_product_attention(q, k, v).view(r, Dh)
            y = x.add_(self.attn_out.bias).addmm_(attended, w_out)  # x + attn_out(attn), in x's buffer
            u = F.layer_norm(y, (Dh,), self.norm_mlp.weight, self.norm_mlp.bias, self.norm_mlp.eps)
            h = u
            for w, b, buf in zip(w_mlp, b_mlp, h_buf, strict=True):
                h = F.silu(torch.mm(h, w, out=buf[:r]).add_(b), inplace=True)
            # mean_K(u + MLP(u)) = mean_K(u) + mean_K(MLP(u))
            torch.mean(u.view(c, K, Dh), dim=1, out=pooled[first : first + c])
            pooled[first : first + c].add_(torch.mean(h.view(c, K, Dh), dim=1, out=mean_buf[:c]))
        return pooled

    def update_statistics(self, tokens: Tensor, mask: Tensor | None = None) -> None:
        """Moves the token statistics towards a batch of real tokens ``[..., token_dim]`` (not padding)."""
        self.token_norm.update(tokens, mask)

    def forward(self, window: Tensor) -> Tensor:
        """Maps ``[..., K, token_dim]`` windows to ``[..., context_dim]`` embeddings ``ĉ``."""
        return self.output(self.features(window))
