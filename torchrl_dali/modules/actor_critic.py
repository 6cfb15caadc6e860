"""DreamerV3 actor and critic on the model state ``[z, h]`` (deep variants: plus the detached context).

The actor is TorchRL's DreamerV3 recipe's (DreamerV3 MLP, ``tanh`` mean, bounded standard deviation,
:class:`~torchrl.modules.IndependentNormal`); the critic a DreamerV3 MLP with a zero-initialised
two-hot output (:class:`~torchrl.modules.SymExpTwoHot`), as :class:`~torchrl.objectives.DreamerV3ValueLoss` expects.
"""

from __future__ import annotations

import torch
from tensordict.nn import (
    InteractionType,
    ProbabilisticTensorDictModule,
    ProbabilisticTensorDictSequential,
    TensorDictModule,
    TensorDictSequential,
)
from tensordict.utils import NestedKey
from torch import nn
from torchrl.modules import DreamerV3MLP, SymExpTwoHot
from torchrl.modules.distributions.continuous import IndependentNormal

__all__ = ["DreamerV3Actor", "DreamerV3Critic", "make_actor", "make_critic"]


def _at_least_float32(value: torch.Tensor) -> torch.Tensor:
    """``value`` in float32, or as it is when it is float64 already."""
    return value if value.dtype == torch.float64 else value.float()


def _inputs(inputs: tuple[torch.Tensor, ...], detach_last: bool) -> tuple[torch.Tensor, ...]:
    if detach_last:
        return inputs[:-1] + (inputs[-1].detach(),)
    return inputs


class DreamerV3Actor(nn.Module):
    """``(z, h[, c]) -> (loc, scale)``: ``loc = tanh(.)``, ``scale ∈ [min_std, max_std]``.

    Args:
        in_features, action_dim, hidden, layers: sizes (input, action, MLP width and hidden layers).
        min_std, max_std: bounds of the standard deviation (DreamerV3: 0.1, 1.0).
        detach_context: detach the last input (the context of deep variants).

    Examples:
        >>> import torch
        >>> loc, scale = DreamerV3Actor(6, 2, hidden=8, layers=1)(torch.randn(3, 4), torch.randn(3, 2))
        >>> loc.shape, bool((scale >= 0.1).all())
        (torch.Size([3, 2]), True)
    """

    def __init__(
        self,
        in_features: int,
        action_dim: int,
        hidden: int,
        layers: int,
        min_std: float = 0.1,
        max_std: float = 1.0,
        norm_eps: float = 1e-4,
        detach_context: bool = False,
    ):
        super().__init__()
        self.backbone = DreamerV3MLP(in_features, None, depth=layers, num_cells=hidden, norm_eps=norm_eps)
        self.mean = nn.Linear(hidden, action_dim)
        self.std = nn.Linear(hidden, action_dim)
        for head in (self.mean, self.std):
            std = 1.1368 / hidden**0.5
            nn.init.trunc_normal_(head.weight, std=std, a=-2 * std, b=2 * std)
            nn.init.zeros_(head.bias)
            with torch.no_grad():
                head.weight.mul_(0.01)
        self.min_std, self.max_std = min_std, max_std
        self.detach_context = detach_context

    def forward(self, *inputs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        hidden = self.backbone(*_inputs(inputs, self.detach_context))
        loc = self.mean(hidden).tanh()
        scale = (self.max_std - self.min_std) * torch.sigmoid(self.std(hidden) + 2) + self.min_std
        return _at_least_float32(loc), _at_least_float32(scale)


class DreamerV3Critic(nn.Module):
    """``(z, h[, c]) -> value logits`` over ``num_bins`` two-hot bins (output initialised to zero).

    Examples:
        >>> import torch
        >>> DreamerV3Critic(6, hidden=8, layers=1, num_bins=5)(torch.randn(3, 6)).abs().sum().item()
        0.0
    """

    def __init__(
        self,
        in_features: int,
        hidden: int,
        layers: int,
        num_bins: int = 255,
        norm_eps: float = 1e-4,
        detach_context: bool = False,
    ):
        super().__init__()
        self.mlp = DreamerV3MLP(in_features, num_bins, depth=layers, num_cells=hidden, outscale=0.0, norm_eps=norm_eps)
        self.detach_context = detach_context

    def forward(self, *inputs: torch.Tensor) -> torch.Tensor:
        return _at_least_float32(self.mlp(*_inputs(inputs, self.detach_context)))


def _keys(context_key: NestedKey | None) -> list[NestedKey]:
    return ["state", "belief"] + ([context_key] if context_key is not None else [])


def make_actor(
    in_features: int,
    action_dim: int,
    *,
    hidden: int,
    layers: int,
    context_key: NestedKey | None = None,
    **kwargs,
) -> ProbabilisticTensorDictSequential:
    """The probabilistic actor ``π(a | z, h[, c])`` writing ``loc``, ``scale``, ``action``, ``action_log_prob``.

    Args:
        in_features: ``state_dim + deter (+ context_dim)``.
        action_dim, hidden, layers: action size, MLP size.
        context_key: the context key for deep variants (``None``: no context input).
        **kwargs: :class:`DreamerV3Actor` keywords.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> actor = make_actor(6, 2, hidden=8, layers=1)
        >>> actor(TensorDict({"state": torch.zeros(3, 4), "belief": torch.zeros(3, 2)}, [3]))["action"].shape
        torch.Size([3, 2])
    """
    net = DreamerV3Actor(in_features, action_dim, hidden, layers, detach_context=context_key is not None, **kwargs)
    return ProbabilisticTensorDictSequential(
        TensorDictModule(net, in_keys=_keys(context_key), out_keys=["loc", "scale"]),
        ProbabilisticTensorDictModule(
            in_keys=["loc", "scale"],
            out_keys=["action"],
            distribution_class=IndependentNormal,
            default_interaction_type=InteractionType.RANDOM,
            return_log_prob=True,
            log_prob_key="action_log_prob",
        ),
    )


def _float(value: torch.Tensor) -> torch.Tensor:
    return value.float()


def make_critic(
    in_features: int,
    *,
    hidden: int,
    layers: int,
    num_bins: int = 255,
    context_key: NestedKey | None = None,
) -> TensorDictSequential:
    """The critic ``v(z, h[, c])`` writing ``state_value_logits`` and ``state_value``.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> critic = make_critic(6, hidden=8, layers=1)
        >>> critic(TensorDict({"state": torch.zeros(3, 4), "belief": torch.zeros(3, 2)}, [3]))["state_value"].shape
        torch.Size([3, 1])
    """
    net = DreamerV3Critic(in_features, hidden, layers, num_bins, detach_context=context_key is not None)
    return TensorDictSequential(
        TensorDictModule(net, in_keys=_keys(context_key), out_keys=["state_value_logits"]),
        TensorDictModule(SymExpTwoHot(num_bins), in_keys=["state_value_logits"], out_keys=["state_value"]),
    )
