"""The forward model ``f^w_φ(o_t, a_t, ĉ_t)`` that aligns ``ĉ`` with the dynamics."""

from __future__ import annotations

import torch
from torch import Tensor, nn

__all__ = ["ForwardModel", "RunningNorm"]


def _positive_int(name: str, value) -> None:
    if not isinstance(value, int) or isinstance(value, bool) or value < 1:
        raise ValueError(f"{name} must be a positive integer, got {value!r}")


class RunningNorm(nn.Module):
    """Per-feature standardisation ``(x - mean) / std`` with moving statistics kept as buffers.

    They change only through :meth:`update` (the first call sets them, later ones move them by
    ``momentum``), never in ``forward``: acting and training read the same statistics.

    Args:
        dim: number of features (the last dimension).
        momentum: weight of a new batch.
        eps: floor of the standard deviation.

    Examples:
        >>> import torch
        >>> norm = RunningNorm(2)
        >>> norm.update(torch.tensor([[0.0, 10.0], [2.0, 30.0]]))
        >>> norm(torch.tensor([[1.0, 20.0]]))
        tensor([[0., 0.]])
    """

    def __init__(self, dim: int, momentum: float = 0.01, eps: float = 1e-4):
        super().__init__()
        _positive_int("dim", dim)
        if not 0.0 < momentum <= 1.0:
            raise ValueError(f"momentum must be in (0, 1], got {momentum!r}")
        self.dim, self.momentum, self.eps = dim, momentum, eps
        self.register_buffer("mean", torch.zeros(dim))
        self.register_buffer("var", torch.ones(dim))
        self.register_buffer("num_updates", torch.zeros((), dtype=torch.long))

    @property
    def std(self) -> Tensor:
        return self.var.sqrt().clamp_min(self.eps)

    def forward(self, x: Tensor) -> Tensor:
        return (x - self.mean) / self.std

    def denormalize(self, x: Tensor) -> Tensor:
        return x * self.std + self.mean

    @torch.no_grad()
    def update(self, x: Tensor, mask: Tensor | None = None) -> None:
        """Moves the statistics towards those of ``x`` (``[..., dim]``), over entries where ``mask`` (``[...]``)."""
        if x.shape[-1] != self.dim:
            raise ValueError(f"expected a last dimension of {self.dim}, got shape {tuple(x.shape)}")
        x = x.detach().reshape(-1, self.dim)
        weight = x.new_ones(x.shape[0], 1) if mask is None else mask.detach().reshape(-1, 1).to(x.dtype)
        n = weight.sum().clamp_min(1.0)
        mean = (weight * x).sum(0) / n
        var = (weight * (x - mean) ** 2).sum(0) / n
        rate = torch.where(self.num_updates == 0, 1.0, self.momentum).to(x.dtype)
        self.mean.lerp_(mean, rate)
        self.var.lerp_(var, rate)
        self.num_updates.add_(1)


class ForwardModel(nn.Module):
    """A SiLU MLP on ``[o_t, a_t, ĉ_t]`` predicting the standardised delta ``o_{t+1} - o_t``.

    The statistics of ``Δ = o_{t+1} - o_t`` are moving averages over the targets the loss sees
    (:meth:`update_statistics`), so L_FD counts every observation dimension alike whatever its scale
    and keeps fixed units between batches (:meth:`predict` is well defined). ``o_t`` is standardised
    the same way (``normalize_input``); the action and ``ĉ`` enter as they are.

    Args:
        obs_dim: size of ``o`` (or of the detached world-model embedding for pixels).
        action_dim: size of ``a``.
        context_dim: size of ``ĉ``.
        hidden: units per hidden layer (paper: 128).
        layers: number of hidden layers (paper: 2).
        normalize_input: standardise ``o_t`` with moving statistics.
        momentum: weight of a new batch in the moving statistics.
        eps: floor of the standard deviations.

    Examples:
        >>> import torch
        >>> fm = ForwardModel(obs_dim=8, action_dim=2, context_dim=8)
        >>> o, a, c = torch.randn(5, 8), torch.randn(5, 2), torch.randn(5, 8)
        >>> fm.update_statistics(torch.randn(5, 8), observation=o)
        >>> fm(o, a, c).shape, fm.predict(o, a, c).shape
        (torch.Size([5, 8]), torch.Size([5, 8]))
    """

    def __init__(
        self,
        obs_dim: int,
        action_dim: int,
        context_dim: int = 8,
        hidden: int = 128,
        layers: int = 2,
        *,
        normalize_input: bool = True,
        momentum: float = 0.01,
        eps: float = 1e-4,
    ):
        super().__init__()
        sizes = dict(obs_dim=obs_dim, action_dim=action_dim, context_dim=context_dim, hidden=hidden, layers=layers)
        for name, value in sizes.items():
            _positive_int(name, value)
        self.obs_dim, self.action_dim, self.context_dim = obs_dim, action_dim, context_dim
        self.normalize_input = normalize_input
        self.delta_norm = RunningNorm(obs_dim, momentum, eps)
        self.obs_norm = RunningNorm(obs_dim, momentum, eps)
        blocks, width = [], obs_dim + action_dim + context_dim
        for _ in range(layers):
            blocks += [nn.Linear(width, hidden), nn.SiLU()]
            width = hidden
        blocks.append(nn.Linear(width, obs_dim))
        self.net = nn.Sequential(*blocks)

    def _check(self, observation: Tensor, action: Tensor, context: Tensor) -> None:
        sizes = (observation.shape[-1], action.shape[-1], context.shape[-1])
        if sizes != (self.obs_dim, self.action_dim, self.context_dim):
            raise ValueError(
                f"expected last dimensions (obs_dim, action_dim, context_dim)="
                f"{(self.obs_dim, self.action_dim, self.context_dim)}, got {sizes}"
            )

    @property
    def delta_mean(self) -> Tensor:
        return self.delta_norm.mean

    @property
    def delta_std(self) -> Tensor:
        return self.delta_norm.std

    def forward(self, observation: Tensor, action: Tensor, context: Tensor) -> Tensor:
        """The standardised delta prediction, ``[..., obs_dim]``."""
        self._check(observation, action, context)
        if self.normalize_input:
            observation = self.obs_norm(observation)
        return self.net(torch.cat([observation, action.to(observation.dtype), context], dim=-1))

    def standardize_delta(self, delta: Tensor) -> Tensor:
        """Maps raw deltas ``o_{t+1} - o_t`` to the units of :meth:`forward`."""
        return self.delta_norm(delta)

    def predict(self, observation: Tensor, action: Tensor, context: Tensor) -> Tensor:
        """The estimate of ``o_{t+1}`` in the observation's own units."""
        return observation + self.delta_norm.denormalize(self(observation, action, context))

    @torch.no_grad()
    def update_statistics(self, delta: Tensor, mask: Tensor | None = None, observation: Tensor | None = None) -> None:
        """Moves the statistics of raw deltas ``[..., obs_dim]`` (and of ``observation`` ``o_t``, for the input
        standardisation) towards a batch, over the ``mask`` entries (the first batch sets them)."""
        self.delta_norm.update(delta, mask)
        if observation is not None:
            self.obs_norm.update(observation, mask)
