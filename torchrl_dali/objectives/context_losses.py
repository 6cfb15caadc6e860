"""TorchRL losses of DALI's context learning: L_FD (Eq. 1) and L_cross (Eq. 2)."""

from __future__ import annotations

from dataclasses import dataclass

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.utils import NestedKey, unravel_key
from torch import nn
from torchrl.objectives import LossModule

from torchrl_dali.data.windows import context_tokens, sliding_windows
from torchrl_dali.objectives.functional import CONTEXT_NORMS, cross_modal_loss, forward_dynamics_loss, masked_mean

__all__ = ["ForwardDynamicsLoss", "CrossModalLoss"]


def _check_reduction(feature_reduction: str) -> None:
    if feature_reduction not in ("sum", "mean"):
        raise ValueError(f"unknown feature_reduction {feature_reduction!r}; allowed values are ['sum', 'mean']")


def _get(loss: LossModule, tensordict: TensorDictBase, key: NestedKey, field: str) -> torch.Tensor:
    value = tensordict.get(key, None)
    if value is None:
        raise KeyError(
            f"{type(loss).__name__}: key {key!r} ({field!r} in set_keys) is missing from the input "
            f"tensordict; present keys: {sorted(map(str, tensordict.keys(True, True)))}"
        )
    return value


class ForwardDynamicsLoss(LossModule):
    """L_FD: the context encoder and forward model predict the next observation (paper, Eq. 1).

    On a ``[*B, T]`` tensordict (time last) it encodes ``ĉ_t = g_φ(window_t)`` over the token window
    ending at each step (zeros before the episode or sequence start), writes it **with its graph**
    under ``context_embedding`` (so a :class:`CrossModalLoss` on the same tensordict trains the
    encoder too), and predicts the standardised delta ``o_{t+1} - o_t`` from ``(o_t, a_t, ĉ_t)``.
    Observations and actions are detached (pixels: pass the world model's embedding). In training
    mode the encoder's and the forward model's statistics first move towards the batch.

    Args:
        context_encoder: ``[..., K, token_dim] -> [..., context_dim]``, e.g.
            :class:`~torchrl_dali.modules.context_encoder.ContextEncoder`.
        forward_model: a :class:`~torchrl_dali.modules.forward_model.ForwardModel`.
        window: the context history ``K`` (paper default 64).
        feature_reduction: ``"sum"`` (squared L2 norm, the paper) or ``"mean"``.
        update_statistics: move the statistics in training mode.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from torchrl_dali.modules.context_encoder import ContextEncoder
        >>> from torchrl_dali.modules.forward_model import ForwardModel
        >>> loss = ForwardDynamicsLoss(
        ...     ContextEncoder(token_dim=5, hidden=16), ForwardModel(4, 1, hidden=16), window=8
        ... )
        >>> td = TensorDict({
        ...     "observation": torch.randn(2, 10, 4), "action": torch.randn(2, 10, 1),
        ...     "is_init": torch.zeros(2, 10, 1, dtype=torch.bool),
        ...     ("next", "observation"): torch.randn(2, 10, 4),
        ... }, batch_size=[2, 10])
        >>> out = loss(td)
        >>> out["loss_forward_dynamics"].shape, td["context_embedding"].shape
        (torch.Size([]), torch.Size([2, 10, 8]))
    """

    @dataclass
    class _AcceptedKeys:
        """Keys: ``observation`` (``o_t``), ``action`` (``a_t``), ``is_init``, ``next_observation`` (``None``:
        ``("next", observation)``) and ``context_embedding`` (where ``ĉ_t`` is written)."""

        observation: NestedKey = "observation"
        action: NestedKey = "action"
        is_init: NestedKey = "is_init"
        next_observation: NestedKey | None = None
        context_embedding: NestedKey = "context_embedding"

    tensor_keys: _AcceptedKeys
    default_keys = _AcceptedKeys

    def __init__(
        self,
        context_encoder: nn.Module,
        forward_model: nn.Module,
        window: int = 64,
        *,
        feature_reduction: str = "sum",
        update_statistics: bool = True,
    ):
        super().__init__()
        if not isinstance(window, int) or isinstance(window, bool) or window < 1:
            raise ValueError(f"window must be a positive integer, got {window!r}")
        max_window = getattr(context_encoder, "max_window", None)
        if max_window is not None and window > max_window:
            raise ValueError(f"window={window} exceeds the context encoder's max_window={max_window}")
        _check_reduction(feature_reduction)
        self.context_encoder = context_encoder
        self.forward_model = forward_model
        self.window = window
        self.feature_reduction = feature_reduction
        self.update_statistics = update_statistics

    def _forward_value_estimator_keys(self, **kwargs) -> None:
        pass

    @property
    def next_observation_key(self) -> NestedKey:
        key = self.tensor_keys.next_observation
        return unravel_key(("next", self.tensor_keys.observation)) if key is None else key

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        """Writes ``ĉ`` of every step into ``tensordict``; returns ``loss_forward_dynamics`` and, detached,
        ``forward_dynamics_mse_raw`` (in the observation's units) and ``context_std`` (ĉ's spread; ~0: collapse)."""
        if tensordict.batch_dims < 1:
            raise ValueError(
                f"{type(self).__name__} needs a [*B, T] tensordict (time last), got batch_size "
                f"{tuple(tensordict.batch_size)}"
            )
        keys = self.tensor_keys
        observation = _get(self, tensordict, keys.observation, "observation").detach()
        action = _get(self, tensordict, keys.action, "action").detach()
        is_init = _get(self, tensordict, keys.is_init, "is_init")
        next_observation = _get(self, tensordict, self.next_observation_key, "next_observation").detach()

        tokens = context_tokens(observation, action, is_init)
        if self.training and self.update_statistics and hasattr(self.context_encoder, "update_statistics"):
            self.context_encoder.update_statistics(tokens)
        if hasattr(self.context_encoder, "encode_sequence"):  # the same ĉ, no [*B, T, K, D] windows built
            context = self.context_encoder.encode_sequence(tokens, is_init, self.window)
        else:
            context = self.context_encoder(sliding_windows(tokens, is_init, self.window))
        tensordict.set(keys.context_embedding, context)

        losses = self.transition_loss(observation, action, next_observation, context)
        with torch.no_grad():
            losses.set("context_std", context.reshape(-1, context.shape[-1]).std(0, unbiased=False).mean())
        return losses

    def transition_loss(
        self,
        observation: torch.Tensor,
        action: torch.Tensor,
        next_observation: torch.Tensor,
        context: torch.Tensor,
        mask: torch.Tensor | None = None,
        *,
        update_statistics: bool | None = None,
    ) -> TensorDictBase:
        """L_FD of transitions ``(o_t, a_t, ĉ_t) -> o_{t+1}`` (``[..., ·]``, ``ĉ`` with its graph): every L_FD of
        the package (:meth:`forward`, :class:`~torchrl_dali.objectives.world_model_loss.DALIWorldModelLoss`, the
        probe's :func:`~torchrl_dali.evaluation.analysis.probe.train_forward_dynamics`).

        Args:
            observation, action, next_observation, context: the transitions.
            mask: optional ``[...]`` bool, the transitions that count (the statistics move over them only).
            update_statistics: move the forward model's statistics first (default: training mode and
                :attr:`update_statistics`).

        Returns:
            ``loss_forward_dynamics`` and, detached, ``forward_dynamics_mse_raw``.
        """
        if update_statistics is None:
            update_statistics = self.training and self.update_statistics
        delta = next_observation - observation
        if update_statistics:
            self.forward_model.update_statistics(delta, mask=mask, observation=observation)
        target = self.forward_model.standardize_delta(delta)
        prediction = self.forward_model(observation, action, context)
        loss = forward_dynamics_loss(prediction, target, mask, feature_reduction=self.feature_reduction)
        with torch.no_grad():
            raw = ((prediction - target) * self.forward_model.delta_std).pow(2).sum(-1)
            mse_raw = masked_mean(raw, mask)
        return TensorDict({"loss_forward_dynamics": loss, "forward_dynamics_mse_raw": mse_raw}, batch_size=[])


class CrossModalLoss(LossModule):
    """L_cross: bidirectional linear alignment of ``ĉ_t`` and the posterior sample ``z_t`` (paper, Eq. 2).

    ``z`` is detached (θ gets nothing). ``ĉ`` and ``z`` must describe the same observation: TorchRL's
    ``("next", "state")[t]`` is the posterior of ``o_{t+1}``, so pair it with the ``ĉ`` whose window ends there.

    Args:
        maps: a :class:`~torchrl_dali.modules.cross_modal.CrossModalMaps`.
        lambda_cross: weight of both outputs (paper: 0 or 1).
        feature_reduction: ``"sum"`` (squared L2 norm, the paper) or ``"mean"``.
        context_norm: ``"none"`` (Eq. 2) or ``"batch"`` (``ĉ`` standardised over the batch;
            :func:`~torchrl_dali.objectives.functional.cross_modal_loss`).
        context_weight: weight of the ĉ-term relative to the z-term (Eq. 2: 1).

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from torchrl_dali.modules.cross_modal import CrossModalMaps
        >>> loss = CrossModalLoss(CrossModalMaps(context_dim=8, latent_dim=16))
        >>> td = TensorDict({"context_embedding": torch.randn(2, 5, 8), "state": torch.randn(2, 5, 16)}, [2, 5])
        >>> sorted(loss(td).keys())
        ['loss_cross_context', 'loss_cross_z']
    """

    @dataclass
    class _AcceptedKeys:
        """Keys: ``context_embedding`` (``ĉ_t``) and ``state`` (the flat one-hot posterior sample ``z_t``)."""

        context_embedding: NestedKey = "context_embedding"
        state: NestedKey = "state"

    tensor_keys: _AcceptedKeys
    default_keys = _AcceptedKeys

    def __init__(
        self,
        maps: nn.Module,
        *,
        lambda_cross: float = 1.0,
        feature_reduction: str = "sum",
        context_norm: str = "none",
        context_weight: float = 1.0,
    ):
        super().__init__()
        _check_reduction(feature_reduction)
        if context_norm not in CONTEXT_NORMS:
            raise ValueError(f"unknown context_norm {context_norm!r}; allowed values are {list(CONTEXT_NORMS)}")
        if not context_weight >= 0:
            raise ValueError(f"context_weight must be >= 0, got {context_weight!r}")
        self.maps = maps
        self.lambda_cross = lambda_cross
        self.feature_reduction = feature_reduction
        self.context_norm = context_norm
        self.context_weight = float(context_weight)

    def _forward_value_estimator_keys(self, **kwargs) -> None:
        pass

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        """Returns ``loss_cross_z`` (``λ E||z - W_z ĉ||²``) and ``loss_cross_context`` (``λ E||ĉ - W_ĉ z||²``)."""
        context = _get(self, tensordict, self.tensor_keys.context_embedding, "context_embedding")
        latent = _get(self, tensordict, self.tensor_keys.state, "state")
        return self.pair_loss(context, latent)

    def pair_loss(
        self, context: torch.Tensor, latent: torch.Tensor, mask: torch.Tensor | None = None, *, detach_latent=True
    ) -> TensorDictBase:
        """L_cross of pairs ``ĉ_t`` ``[..., C]``, ``z_t`` ``[..., Z]`` (``mask``: optional ``[...]`` bool, the
        pairs that count): every L_cross of the package. ``detach_latent=False`` keeps the graph of a ``z`` that
        is a function of ``ĉ`` alone (``posterior_context_gradient``)."""
        loss_z, loss_c = cross_modal_loss(
            context,
            latent,
            self.maps,
            mask,
            feature_reduction=self.feature_reduction,
            detach_latent=detach_latent,
            context_norm=self.context_norm,
        )
        return TensorDict(
            {
                "loss_cross_z": self.lambda_cross * loss_z,
                "loss_cross_context": self.lambda_cross * self.context_weight * loss_c,
            },
            batch_size=[],
        )
