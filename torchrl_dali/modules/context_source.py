"""Where the context embedding comes from: the ground truth (cRSSM) or the context encoder (DALI).

Both give one vector per step, ``"context_embedding"``, for the world model, actor and critic:
:class:`GroundTruthContext` the env's ``("context", <name>)`` entries normalised to ``[-1, 1]`` over
the training range; :class:`InferredContext` ``ĉ_t = g_φ(window_t)`` over the K tokens
``[o_τ, a_{τ-1}]`` ending at ``t`` (zeros before the episode start; pixels: the detached CNN
embedding), :meth:`~InferredContext.sequence_contexts` in training, :meth:`~InferredContext.online` when acting.
"""

from __future__ import annotations

import torch
from tensordict import TensorDictBase
from tensordict.utils import NestedKey
from torch import nn

from torchrl_dali.data.windows import context_tokens, online_token, push_token, sliding_windows
from torchrl_dali.envs.contexts import feature_names, normalize_context

__all__ = ["GroundTruthContext", "InferredContext"]


class GroundTruthContext(nn.Module):
    """The normalised ground-truth context ``c`` of a task, read from ``(prefix, "context", <name>)``.

    Args:
        task: e.g. ``"walker-walk"``; the features are taken in the task's canonical order.
        variant: used in error messages only.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> gt = GroundTruthContext("walker-walk")
        >>> values = {"gravity": torch.tensor([9.81]), "actuator_strength": torch.tensor([1.0])}
        >>> td = TensorDict({"context": values}, [])
        >>> gt.read(td)
        tensor([0.0020, 0.0000])
    """

    def __init__(self, task: str, variant: str = "crssm"):
        super().__init__()
        self.task = task
        self.names = feature_names(task)
        self.dim = len(self.names)
        self.variant = variant

    def keys(self, prefix: tuple = ()) -> list[NestedKey]:
        """The ground-truth keys, e.g. ``[("next", "context", "gravity"), ...]`` with ``prefix=("next",)``."""
        return [prefix + ("context", name) for name in self.names]

    def forward(self, *values: torch.Tensor) -> torch.Tensor:
        """``[..., 1]`` per feature (canonical order) to ``[..., n_features]``, ``[-1, 1]`` over the training range."""
        return normalize_context(self.task, torch.cat([v.float() for v in values], -1))

    def read(self, tensordict: TensorDictBase, prefix: tuple = ()) -> torch.Tensor:
        """Reads and normalises the context under ``prefix`` (``KeyError`` naming a missing key and the variant)."""
        values = []
        for key in self.keys(prefix):
            value = tensordict.get(key, None)
            if value is None:
                raise KeyError(
                    f"variant {self.variant!r} reads the ground-truth context {key!r}, which is missing from the "
                    f"tensordict: build the env with torchrl_dali.envs.make_env (it writes ('context', <name>) at "
                    f"reset and every step) and keep those keys in the replay buffer"
                )
            values.append(value)
        return self(*values)


class InferredContext(nn.Module):
    """DALI's context ``ĉ`` from the K-step token window, offline (stored sequences) and online (acting).

    Args:
        encoder: the context encoder ``g_φ`` (``[..., K, token_dim] -> [..., context_dim]``).
        window: the history length ``K``.

    Examples:
        >>> import torch
        >>> from torchrl_dali.modules.context_encoder import ContextEncoder
        >>> ctx = InferredContext(ContextEncoder(token_dim=3, hidden=8), window=4)
        >>> w = torch.zeros(2, 4, 3)
        >>> c, w = ctx.online(w, torch.randn(2, 2), torch.randn(2, 1), torch.ones(2, 1, dtype=torch.bool))
        >>> c.shape, w.shape
        (torch.Size([2, 8]), torch.Size([2, 4, 3]))
    """

    def __init__(self, encoder: nn.Module, window: int):
        super().__init__()
        max_window = getattr(encoder, "max_window", None)
        if not isinstance(window, int) or window < 1 or (max_window is not None and window > max_window):
            raise ValueError(f"window must be an integer in [1, {max_window}], got {window!r}")
        self.encoder = encoder
        self.window = window
        self.token_dim = encoder.token_dim
        self.dim = encoder.context_dim

    def online(
        self, window: torch.Tensor, observation: torch.Tensor, prev_action: torch.Tensor, is_init: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """One acting step: push ``[o_t, a_{t-1}]`` (reset where ``is_init``) and encode: ``(ĉ_t, window_t)``."""
        window = push_token(window, online_token(observation, prev_action, is_init), is_init)
        return self.encoder(window), window

    def update_statistics(
        self, observation: torch.Tensor, action: torch.Tensor, is_init: torch.Tensor, mask: torch.Tensor | None = None
    ) -> None:
        """Moves the encoder's token statistics towards the real (``mask``, optional) tokens of stored sequences."""
        if hasattr(self.encoder, "update_statistics"):
            tokens = context_tokens(observation, action, is_init)
            if mask is not None:
                mask = mask.reshape(tokens.shape[:-1])
            self.encoder.update_statistics(tokens, mask)

    def sequence_windows(
        self, observation: torch.Tensor, action: torch.Tensor, is_init: torch.Tensor, next_observation: torch.Tensor
    ) -> torch.Tensor:
        """The windows ``[..., T, K, token_dim]`` ending at each next observation ``o_{t+1}`` of stored sequences
        ``[..., T, ·]``: the window ending at ``o_t`` shifted by one slot, ``[o_{t+1}, a_t]`` appended (exact at an
        episode's last step too)."""
        tokens = context_tokens(observation, action, is_init)
        windows = sliding_windows(tokens, is_init, self.window)
        next_tokens = torch.cat([next_observation, action.to(next_observation.dtype)], -1)
        return torch.cat([windows[..., 1:, :], next_tokens.unsqueeze(-2)], -2)

    def sequence_contexts(
        self,
        observation: torch.Tensor,
        action: torch.Tensor,
        is_init: torch.Tensor,
        next_observation: torch.Tensor,
        *,
        start: int = 0,
        stop: int | None = None,
    ) -> torch.Tensor:
        """``ĉ`` ``[..., stop - start, context_dim]`` of the windows ending at each next observation, steps
        ``start .. stop - 1``: ``self(self.sequence_windows(...)[..., start:stop, :, :])`` up to rounding, without
        building the windows (:meth:`ContextEncoder.encode_sequence`).

        Examples:
            >>> import torch
            >>> from torchrl_dali.modules.context_encoder import ContextEncoder
            >>> ctx = InferredContext(ContextEncoder(token_dim=3, hidden=8), window=4)
            >>> obs, act, nobs = torch.randn(2, 6, 2), torch.randn(2, 6, 1), torch.randn(2, 6, 2)
            >>> is_init = torch.zeros(2, 6, 1, dtype=torch.bool)
            >>> c = ctx.sequence_contexts(obs, act, is_init, nobs, start=2)
            >>> torch.allclose(c, ctx(ctx.sequence_windows(obs, act, is_init, nobs)[..., 2:, :, :]), atol=1e-6)
            True
        """
        if not hasattr(self.encoder, "encode_sequence"):
            return self.encoder(
                self.sequence_windows(observation, action, is_init, next_observation)[..., start:stop, :, :]
            )
        tokens = context_tokens(observation, action, is_init)
        next_tokens = torch.cat([next_observation, action.to(next_observation.dtype)], -1)
        return self.encoder.encode_sequence(
            tokens, is_init, self.window, next_tokens=next_tokens, start=start, stop=stop
        )

    def forward(self, windows: torch.Tensor) -> torch.Tensor:
        return self.encoder(windows)
