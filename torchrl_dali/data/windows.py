"""Context windows: the K-token histories the context encoder reads.

A token is ``[o_τ, a_{τ-1}]`` (zero action at an episode start); the window ending at ``t`` holds tokens
``t-K+1 .. t``, zeros before the latest episode start, so it never spans two episodes. Training builds all
windows of a stored sequence (:func:`context_tokens` + :func:`sliding_windows` or :func:`window_index`),
acting one per step (:func:`online_token` + :func:`push_token`): the same windows, so the ``ĉ_t`` a policy
computed online equals the one a loss recomputes.
"""

from __future__ import annotations

import torch
from torch import Tensor

__all__ = ["context_tokens", "online_token", "sliding_windows", "window_index", "push_token"]


def _check_window(window) -> None:
    if not isinstance(window, int) or isinstance(window, bool) or window < 1:
        raise ValueError(f"window must be a positive integer, got {window!r}")


def _check_is_init(is_init: Tensor, batch_time: torch.Size, what: str) -> Tensor:
    expected = tuple(batch_time) + (1,)
    if tuple(is_init.shape) != expected:
        raise ValueError(
            f"is_init must have shape {expected} (the {what} shape with a trailing 1), got {tuple(is_init.shape)}"
        )
    return is_init.bool()


def context_tokens(observation: Tensor, action: Tensor, is_init: Tensor) -> Tensor:
    """Tokens ``[o_t, a_{t-1}]`` ``[..., T, Do + Da]`` of stored sequences: ``observation`` ``[..., T, Do]``,
    ``action`` ``[..., T, Da]`` (``td[t]`` holds ``o_t`` and the ``a_t`` taken there) and ``is_init``
    ``[..., T, 1]`` (bool); the previous action is zero at ``t == 0`` and wherever ``is_init[t]``.

    Raises:
        ValueError: mismatched leading shapes or an ``is_init`` that is not ``[..., T, 1]``.

    Examples:
        >>> import torch
        >>> obs = torch.arange(3.0).reshape(3, 1)
        >>> act = 10 + torch.arange(3.0).reshape(3, 1)
        >>> context_tokens(obs, act, torch.tensor([[True], [False], [False]]))
        tensor([[ 0.,  0.],
                [ 1., 10.],
                [ 2., 11.]])
    """
    if observation.dim() < 2 or action.dim() < 2:
        raise ValueError(
            f"observation and action need a time and a feature dimension, got shapes "
            f"{tuple(observation.shape)} and {tuple(action.shape)}"
        )
    if observation.shape[:-1] != action.shape[:-1]:
        raise ValueError(
            f"observation {tuple(observation.shape)} and action {tuple(action.shape)} must share "
            f"their leading [..., T] dimensions"
        )
    prev_action = torch.cat([torch.zeros_like(action[..., :1, :]), action[..., :-1, :]], dim=-2)
    return online_token(observation, prev_action, is_init)


def online_token(observation: Tensor, prev_action: Tensor, is_init: Tensor) -> Tensor:
    """The token ``[o_t, a_{t-1}]`` ``[..., Do + Da]`` of one acting step from ``observation`` ``[..., Do]`` and
    ``prev_action`` ``[..., Da]``, the action zeroed where ``is_init`` ``[..., 1]`` (bool).

    Examples:
        >>> import torch
        >>> online_token(torch.ones(2, 1), torch.full((2, 1), 5.0), torch.tensor([[True], [False]]))
        tensor([[1., 0.],
                [1., 5.]])
    """
    if observation.shape[:-1] != prev_action.shape[:-1]:
        raise ValueError(
            f"observation {tuple(observation.shape)} and prev_action {tuple(prev_action.shape)} "
            f"must share their leading dimensions"
        )
    is_init = _check_is_init(is_init, observation.shape[:-1], "observation")
    prev_action = torch.where(is_init, torch.zeros_like(prev_action), prev_action)
    return torch.cat([observation, prev_action.to(observation.dtype)], dim=-1)


def sliding_windows(tokens: Tensor, is_init: Tensor, window: int, *, return_mask: bool = False):
    """All ``window``-token windows ``[..., T, K, D]`` of stored ``tokens`` ``[..., T, D]``, one per step.

    Entry ``[..., t, j, :]`` is the token of step ``t - K + 1 + j`` if that step is in the sequence and in
    ``t``'s episode (``is_init`` ``[..., T, 1]``), else zeros. ``return_mask``: also the ``[..., T, K]`` mask
    of the real (not padding) slots, ``(windows, mask)``.

    Examples:
        >>> import torch
        >>> tokens = torch.arange(1.0, 5.0).reshape(4, 1)
        >>> is_init = torch.tensor([[False], [False], [True], [False]])
        >>> sliding_windows(tokens, is_init, 3)[..., 0]
        tensor([[0., 0., 1.],
                [0., 1., 2.],
                [0., 0., 3.],
                [0., 3., 4.]])
    """
    _check_window(window)
    if tokens.dim() < 2:
        raise ValueError(f"tokens need a time and a feature dimension, got shape {tuple(tokens.shape)}")
    is_init = _check_is_init(is_init, tokens.shape[:-1], "tokens")
    T = tokens.shape[-2]
    # Zero-pad K-1 steps before the sequence start, then take every length-K slice.
    pad = tokens.new_zeros(tokens.shape[:-2] + (window - 1, tokens.shape[-1]))
    padded = torch.cat([pad, tokens], dim=-2)
    windows = padded.unfold(-2, window, 1).transpose(-1, -2)  # [..., T, K, D]
    # Latest episode start <= t (0 if none: the sequence start bounds the window anyway).
    steps = torch.arange(T, device=tokens.device)
    starts = torch.where(is_init.squeeze(-1), steps, torch.zeros_like(steps))
    last_start = starts.cummax(dim=-1).values  # [..., T]
    slot_time = steps[:, None] - (window - 1) + torch.arange(window, device=tokens.device)  # [T, K]
    mask = slot_time >= last_start[..., None]  # [..., T, K]
    windows = torch.where(mask[..., None], windows, torch.zeros((), dtype=tokens.dtype, device=tokens.device))
    if return_mask:
        return windows, mask
    return windows


def window_index(
    is_init: Tensor, window: int, *, start: int = 0, stop: int | None = None, shifted: bool = False
) -> Tensor:
    """Where each slot of the windows of stored sequences reads its token: windows as indices, not copies.

    The rows index a table of ``1 + N*T`` (``1 + 2*N*T`` with ``shifted``) tokens: row 0 is the zero
    padding, row ``1 + n*T + τ`` the token of step ``τ`` of sequence ``n`` (the leading dimensions
    flattened), and with ``shifted`` row ``1 + N*T + n*T + t`` the *next* token of step ``t``. So
    ``table[window_index(...)]``, ``table = cat([zeros(1, D), tokens.reshape(-1, D)(, next_tokens...)])``,
    is ``sliding_windows(tokens, is_init, window)[..., start:stop, :, :]``, or with ``shifted`` the windows
    ending at each next token (the window at ``t`` shifted by one slot, ``next_tokens[t]`` appended).

    Returns ``[..., stop - start, K]`` (long) for the window ends ``start <= t < stop`` (default: all ``T``);
    a bad ``window``, ``is_init`` shape or ``start`` / ``stop`` is a ``ValueError``.

    Examples:
        >>> import torch
        >>> tokens = torch.arange(1.0, 5.0).reshape(4, 1)
        >>> is_init = torch.tensor([[False], [False], [True], [False]])
        >>> table = torch.cat([torch.zeros(1, 1), tokens])
        >>> index = window_index(is_init, 3)
        >>> index[2], torch.equal(table[index], sliding_windows(tokens, is_init, 3))
        (tensor([0, 0, 3]), True)
    """
    _check_window(window)
    if is_init.dim() < 2:
        raise ValueError(f"is_init must be [..., T, 1], got shape {tuple(is_init.shape)}")
    is_init = _check_is_init(is_init, is_init.shape[:-1], "is_init")
    T = is_init.shape[-2]
    stop = T if stop is None else stop
    if not (isinstance(start, int) and isinstance(stop, int) and 0 <= start < stop <= T):
        raise ValueError(f"start and stop must satisfy 0 <= start < stop <= T={T}, got start={start!r}, stop={stop!r}")
    device = is_init.device
    lead = is_init.shape[:-2]
    N = lead.numel()
    steps = torch.arange(T, device=device)
    starts = torch.where(is_init.reshape(N, T), steps, torch.zeros_like(steps))
    last_start = starts.cummax(dim=-1).values[:, start:stop]  # [N, n]: latest episode start <= t
    t = steps[start:stop]
    history = window - 1 if shifted else window  # slots that hold stored tokens
    slot_time = t[:, None] - history + 1 + torch.arange(history, device=device)  # [n, history]
    row = (torch.arange(N, device=device) * T)[:, None, None]  # [N, 1, 1]
    index = torch.where(slot_time >= last_start[..., None], 1 + row + slot_time, steps.new_zeros(()))
    if shifted:
        index = torch.cat([index, (1 + N * T + row[..., 0] + t)[..., None]], dim=-1)
    return index.reshape(*lead, stop - start, window)


def push_token(window: Tensor, token: Tensor, is_init: Tensor) -> Tensor:
    """The acting update of a window: reset where ``is_init``, drop the oldest slot, append ``token``.

    ``window`` ``[..., K, D]``, ``token`` ``[..., D]``, ``is_init`` ``[..., 1]``. Pushing a stored trajectory's
    tokens one by one from a zero window reproduces :func:`sliding_windows` exactly.

    Examples:
        >>> import torch
        >>> w = torch.zeros(1, 3, 1)
        >>> w = push_token(w, torch.ones(1, 1), torch.tensor([[False]]))
        >>> w = push_token(w, torch.full((1, 1), 2.0), torch.tensor([[False]]))
        >>> w[0, :, 0]
        tensor([0., 1., 2.])
        >>> push_token(w, torch.full((1, 1), 3.0), torch.tensor([[True]]))[0, :, 0]
        tensor([0., 0., 3.])
    """
    if window.dim() < 2 or window.shape[:-2] != token.shape[:-1] or window.shape[-1] != token.shape[-1]:
        raise ValueError(
            f"window must be [..., K, D] and token [..., D] with the same leading dimensions and D, "
            f"got {tuple(window.shape)} and {tuple(token.shape)}"
        )
    is_init = _check_is_init(is_init, token.shape[:-1], "token")
    window = torch.where(is_init[..., None], torch.zeros_like(window), window)
    return torch.cat([window[..., 1:, :], token[..., None, :].to(window.dtype)], dim=-2)
