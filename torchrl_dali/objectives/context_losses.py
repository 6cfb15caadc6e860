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

    The input is a ``[*B, T]`` tensordict of stored sequences (time is the
    last batch dimension). For every step the loss builds the token window
    ending at ``t`` (:func:`~torchrl_dali.data.windows.sliding_windows`:
    zeros before the episode start or the sequence start), computes
    ``ĉ_t = g_φ(window_t)`` and writes it, **with its graph**, under
    ``context_embedding`` in the input tensordict (so a
    :class:`CrossModalLoss` on the same tensordict trains the encoder too;
    detach it before feeding the world model). The forward model predicts
    the standardised delta ``o_{t+1} - o_t`` from ``(o_t, a_t, ĉ_t)``. In
    training mode (and ``update_statistics``) the encoder's token statistics
    and the forward model's input / delta statistics first move towards the
    batch; in eval mode they stay fixed.

    Observations, next observations and actions are detached: for pixel
    models, set ``observation`` / ``next_observation`` to the world model's
    embedding and θ still gets no gradient.

    Args:
        context_encoder: ``[..., K, token_dim] -> [..., context_dim]``, e.g.
            :class:`~torchrl_dali.modules.context_encoder.ContextEncoder`.
        forward_model: a :class:`~torchrl_dali.modules.forward_model.ForwardModel`.
        window: the context history ``K`` (paper default 64).
        feature_reduction: ``"sum"`` (squared L2 norm, the paper) or
            ``"mean"`` over observation dimensions.
        update_statistics: update the moving statistics of the encoder (if it
            has ``update_statistics``) and of the forward model in training mode.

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
        """Configurable tensordict keys.

        Attributes:
            observation (NestedKey): ``o_t`` (or the detached world-model
                embedding). Defaults to ``"observation"``.
            action (NestedKey): ``a_t``, taken at ``o_t``. Defaults to ``"action"``.
            is_init (NestedKey): first step of an episode. Defaults to ``"is_init"``.
            next_observation (NestedKey): ``o_{t+1}``. Defaults to ``None``,
                meaning ``("next", observation)``.
            context_embedding (NestedKey): where ``ĉ_t`` is written.
                Defaults to ``"context_embedding"``.
        """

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
        if feature_reduction not in ("sum", "mean"):
            raise ValueError(f"unknown feature_reduction {feature_reduction!r}; allowed values are ['sum', 'mean']")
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
        """Computes ``ĉ`` for every step, writes it into ``tensordict`` and returns ``loss_forward_dynamics``.

        Diagnostics (detached): ``forward_dynamics_mse_raw`` (the error in the
        observation's own units) and ``context_std`` (the spread of ``ĉ``
        over the batch, averaged over its dimensions; near 0 means collapse).
        """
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
        """L_FD of given transitions ``(o_t, a_t, ĉ_t) -> o_{t+1}`` (``[..., ·]`` tensors, ``ĉ`` with its graph).

        Every L_FD of the package is computed here: :meth:`forward` (after encoding its windows),
        :class:`~torchrl_dali.objectives.world_model_loss.DALIWorldModelLoss` (on the world-model
        steps of a replay sample) and the probe's
        :func:`~torchrl_dali.evaluation.analysis.probe.train_forward_dynamics` (on random windows).

        Args:
            observation, action, next_observation: the transitions (detached by the caller for pixels).
            context: ``ĉ_t``, ``[..., context_dim]``.
            mask: optional ``[...]`` bool, the transitions that count (e.g. ``o_t`` and ``o_{t+1}``
                in one episode); the forward model's statistics move over them only.
            update_statistics: move the forward model's input / delta statistics towards these
                transitions first (default: in training mode, when :attr:`update_statistics`).

        Returns:
            ``loss_forward_dynamics`` (a scalar) and, detached, ``forward_dynamics_mse_raw`` (the
            mean squared error in the observation's own units).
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

    ``z`` is detached (θ gets nothing); ``ĉ`` and both maps get gradients.
    ``ĉ`` and ``z`` must describe the same observation: in TorchRL's RSSM
    rollout ``("next", "state")[t]`` is the posterior of the next observation
    ``o_{t+1}`` (the root ``"state"`` is the rollout's input), so pair it with
    a ``ĉ`` whose window ends at ``t + 1``; :meth:`set_keys` renames both.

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
        """Configurable tensordict keys.

        Attributes:
            context_embedding (NestedKey): ``ĉ_t``. Defaults to ``"context_embedding"``.
            state (NestedKey): the flattened one-hot posterior sample ``z_t``.
                Defaults to ``"state"``.
        """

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
        if feature_reduction not in ("sum", "mean"):
            raise ValueError(f"unknown feature_reduction {feature_reduction!r}; allowed values are ['sum', 'mean']")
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

    def pair_loss(self, context: torch.Tensor, latent: torch.Tensor, *, detach_latent: bool = True) -> TensorDictBase:
        """L_cross of given pairs ``ĉ_t`` ``[..., context_dim]`` and ``z_t`` ``[..., latent_dim]``.

        Every L_cross of the package is computed here (:meth:`forward` and
        :class:`~torchrl_dali.objectives.world_model_loss.DALIWorldModelLoss`).
        ``detach_latent=False`` keeps ``z``'s own graph, for a ``z`` that is already a function of
        ``ĉ`` alone (the world-model loss's ``posterior_context_gradient``).
        """
        loss_z, loss_c = cross_modal_loss(
            context,
            latent,
            self.maps,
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
