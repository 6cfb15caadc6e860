"""DreamerV3 actor and critic on the model state ``[z, h]`` (plus the context for deep variants).

The actor is the one of TorchRL's DreamerV3 recipe (a DreamerV3 MLP, a
``tanh`` mean and a bounded standard deviation, an
:class:`~torchrl.modules.IndependentNormal`); the critic is a DreamerV3 MLP
with a zero-initialised two-hot output (:class:`~torchrl.modules.SymExpTwoHot`),
as TorchRL's :class:`~torchrl.objectives.DreamerV3ValueLoss` expects
(``"state_value_logits"`` and ``"state_value"``). Deep variants append
``"context_embedding"`` to their in_keys, detached.

:class:`LeanActor` and :class:`LeanCritic` evaluate :func:`make_actor`'s actor
and :func:`make_critic`'s critic with plain tensors (imagination runs the
actor 15 times per update on a few hundred states, where the TensorDict and
distribution machinery costs more than the maths).
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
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
from torchrl.modules.models.model_based import _DreamerV3RMSNorm
from torchrl.objectives import two_hot_decode

__all__ = ["DreamerV3Actor", "DreamerV3Critic", "LeanActor", "LeanCritic", "make_actor", "make_critic"]

# The constants of torch.distributions.Normal's log_prob and entropy, computed as it does.
_LOG_SQRT_2PI = math.log(math.sqrt(2 * math.pi))
_ENTROPY_CONSTANT = 0.5 + 0.5 * math.log(2 * math.pi)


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
        in_features: total input size.
        action_dim: action size.
        hidden: MLP width.
        layers: MLP hidden layers.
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
        action_dim: action size.
        hidden, layers: MLP size.
        context_key: the context key for deep variants (``None``: no context input).
        **kwargs: forwarded to :class:`DreamerV3Actor`.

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


def _mlp(value: torch.Tensor, layers) -> torch.Tensor:
    """``Linear -> RMSNorm -> SiLU`` layers ``[(weight, bias, norm_weight, eps)]`` with plain tensor ops."""
    for weight, bias, norm, eps in layers:
        value = F.silu(F.rms_norm(F.linear(value, weight, bias), (weight.shape[0],), norm, eps))
    return value


def _backbone_layers(mlp: nn.Module, output: bool = False) -> list[tuple[nn.Linear, _DreamerV3RMSNorm]] | None:
    """``[(linear, norm)]`` of a :class:`DreamerV3MLP`'s ``Linear -> RMSNorm -> SiLU`` layers, None for another layout.

    ``output``: the MLP ends with an output ``Linear`` (not listed), else it has none.
    """
    if type(mlp) is not DreamerV3MLP:
        return None
    modules = list(mlp.model)
    if output:
        if not modules or type(modules[-1]) is not nn.Linear:
            return None
        modules = modules[:-1]
    if not modules or len(modules) % 3:
        return None
    layers = []
    for index in range(0, len(modules), 3):
        linear, norm, act = modules[index : index + 3]
        if type(linear) is not nn.Linear or type(norm) is not _DreamerV3RMSNorm or type(act) is not nn.SiLU:
            return None
        layers.append((linear, norm))
    return layers


class LeanActor:
    """:func:`make_actor`'s actor evaluated with plain tensors: same parameters, same draws, same values.

    Build one per call (it reads the current parameters, differentiably: the
    two heads become one matmul) and use :meth:`dist_params` (the actor
    network's ``loc`` and ``scale``), :meth:`sample` (the
    :class:`~torchrl.modules.IndependentNormal`'s reparameterised draw, from the
    same random numbers as ``Normal.rsample``), :meth:`log_prob` and
    :meth:`entropy`. Results equal the TensorDict path up to floating-point
    summation order. Only actors :meth:`supports` accepts (the layout
    :func:`make_actor` builds, float32 or float64) can be evaluated.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> actor = make_actor(6, 2, hidden=8, layers=1)
        >>> LeanActor.supports(actor)
        True
        >>> lean = LeanActor(actor)
        >>> state, belief = torch.randn(3, 4), torch.randn(3, 2)
        >>> _ = torch.manual_seed(0); action = lean.sample(*lean.dist_params(state, belief))
        >>> _ = torch.manual_seed(0); reference = actor(TensorDict({"state": state, "belief": belief}, [3]))["action"]
        >>> torch.testing.assert_close(action, reference)
    """

    @staticmethod
    def supports(actor: nn.Module) -> bool:
        """Whether ``actor`` has :func:`make_actor`'s layout (a :class:`DreamerV3Actor` and an IndependentNormal)."""
        if type(actor) is not ProbabilisticTensorDictSequential or len(actor.module) != 2:
            return False
        net, dist = actor.module
        if type(net) is not TensorDictModule or type(net.module) is not DreamerV3Actor:
            return False
        if list(net.out_keys) != ["loc", "scale"] or _backbone_layers(net.module.backbone) is None:
            return False
        if type(dist) is not ProbabilisticTensorDictModule or dist.distribution_class is not IndependentNormal:
            return False
        if dist.distribution_kwargs or list(dist.in_keys) != ["loc", "scale"] or dist.num_samples is not None:
            return False  # distribution_kwargs could set tanh_loc or another event_dim
        if dist.out_keys[0] != "action" or len(dist.out_keys) != 1 + bool(dist.return_log_prob):
            return False
        return {p.dtype for p in actor.parameters()} in ({torch.float32}, {torch.float64})

    def __init__(self, actor: ProbabilisticTensorDictSequential):
        net, dist = actor.module
        self.net: DreamerV3Actor = net.module
        self.in_keys = list(net.in_keys)
        self.log_prob_key = dist.out_keys[1] if dist.return_log_prob else None
        self.layers = [
            (linear.weight, linear.bias, norm.weight, norm.eps) for linear, norm in _backbone_layers(self.net.backbone)
        ]
        self.head_weight = torch.cat([self.net.mean.weight, self.net.std.weight])
        self.head_bias = torch.cat([self.net.mean.bias, self.net.std.bias])

    def dist_params(self, *inputs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """``(loc, scale)`` of the actor at ``inputs`` (in :attr:`in_keys` order), as :class:`DreamerV3Actor`."""
        if self.net.detach_context:
            inputs = inputs[:-1] + (inputs[-1].detach(),)
        value = _mlp(inputs[0] if len(inputs) == 1 else torch.cat(inputs, -1), self.layers)
        mean, std = F.linear(value, self.head_weight, self.head_bias).chunk(2, -1)
        net = self.net
        scale = torch.sigmoid(std + 2).mul(net.max_std - net.min_std).add(net.min_std)
        return mean.tanh(), scale

    @staticmethod
    def sample(loc: torch.Tensor, scale: torch.Tensor) -> torch.Tensor:
        """The reparameterised draw ``loc + eps * scale``, ``eps`` drawn as ``Normal.rsample`` draws it."""
        return loc + torch.empty_like(loc).normal_() * scale

    @staticmethod
    def log_prob(action: torch.Tensor, loc: torch.Tensor, scale: torch.Tensor) -> torch.Tensor:
        """The IndependentNormal's log-density (summed over the action dimensions)."""
        return (-((action - loc) ** 2) / (2 * scale**2) - scale.log() - _LOG_SQRT_2PI).sum(-1)

    @staticmethod
    def entropy(scale: torch.Tensor) -> torch.Tensor:
        """The IndependentNormal's (analytic) entropy."""
        return (_ENTROPY_CONSTANT + scale.log()).sum(-1)


class LeanCritic:
    """:func:`make_critic`'s critic evaluated with plain tensors: same parameters, same values.

    Args:
        critic: a critic :meth:`supports` accepts.
        params: the parameters to read, laid out as ``TensorDict.from_module(critic)``
            (e.g. a loss's slow-critic copy); default: the critic's own.
        detach: read the parameters detached (the critic held out of the graph, as ``hold_out_net``).

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> critic = make_critic(6, hidden=8, layers=1, num_bins=5)
        >>> LeanCritic.supports(critic)
        True
        >>> state, belief = torch.randn(3, 4), torch.randn(3, 2)
        >>> lean = LeanCritic(critic)
        >>> reference = critic(TensorDict({"state": state, "belief": belief}, [3]))
        >>> torch.testing.assert_close(lean.value(lean.logits(state, belief)), reference["state_value"])
    """

    @staticmethod
    def supports(critic: nn.Module) -> bool:
        """Whether ``critic`` has :func:`make_critic`'s layout (a :class:`DreamerV3Critic`, then a two-hot decoder)."""
        if type(critic) is not TensorDictSequential or len(critic.module) != 2:
            return False
        net, decoder = critic.module
        if type(net) is not TensorDictModule or type(net.module) is not DreamerV3Critic:
            return False
        if type(decoder) is not TensorDictModule or type(decoder.module) is not SymExpTwoHot:
            return False
        if list(decoder.in_keys) != list(net.out_keys) or len(net.out_keys) != 1 or len(decoder.out_keys) != 1:
            return False
        if _backbone_layers(net.module.mlp, output=True) is None:
            return False
        return {p.dtype for p in critic.parameters()} in ({torch.float32}, {torch.float64})

    def __init__(self, critic: TensorDictSequential, params=None, *, detach: bool = False):
        net, decoder = critic.module
        self.net: DreamerV3Critic = net.module
        self.decoder: SymExpTwoHot = decoder.module
        self.in_keys = list(net.in_keys)
        self.logits_key, self.value_key = net.out_keys[0], decoder.out_keys[0]
        modules = list(self.net.mlp.model)

        def get(index: int, name: str) -> torch.Tensor:
            if params is None:
                value = getattr(modules[index], name)
            else:
                value = params.get(("module", "0", "module", "mlp", "model", str(index), name))
            return value.detach() if detach else value

        self.layers = [
            (get(i, "weight"), get(i, "bias"), get(i + 1, "weight"), modules[i + 1].eps)
            for i in range(0, len(modules) - 1, 3)
        ]
        self.out_weight, self.out_bias = get(len(modules) - 1, "weight"), get(len(modules) - 1, "bias")
        # The decoder's support as the parameters hold it (a slow-critic copy holds its own buffer).
        bins = decoder.module.bins if params is None else params.get(("module", "1", "module", "bins"))
        self.bins = bins.detach() if detach else bins

    def logits(self, *inputs: torch.Tensor) -> torch.Tensor:
        """The value logits at ``inputs`` (in :attr:`in_keys` order), as :class:`DreamerV3Critic`."""
        if self.net.detach_context:
            inputs = inputs[:-1] + (inputs[-1].detach(),)
        value = _mlp(inputs[0] if len(inputs) == 1 else torch.cat(inputs, -1), self.layers)
        return F.linear(value, self.out_weight, self.out_bias)

    def value(self, logits: torch.Tensor) -> torch.Tensor:
        """The decoded value ``[..., 1]``, as the critic's :class:`~torchrl.modules.SymExpTwoHot`."""
        return two_hot_decode(logits, self.bins).unsqueeze(-1)
