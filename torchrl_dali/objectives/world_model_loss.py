"""``DALIWorldModelLoss``: TorchRL's DreamerV3 world-model loss with the context inside.

One call on a replay sample ``[*B, T]`` (``T = history + L``; the first ``history`` steps only feed
context windows) runs three phases:

1. **Context**: the context of every world-model step, the one of the window ending at the step's
   next observation (DALI's ``ĉ`` from :meth:`InferredContext.sequence_contexts`, so it equals the
   ``ĉ`` the acting policy computed online; cRSSM's normalised ground truth), written **detached**
   under ``("next", "context_embedding")``.
2. **World model** (θ): TorchRL's :class:`~torchrl.objectives.DreamerV3ModelLoss` ``forward`` on the
   last ``L`` steps, ``h`` and ``z`` from zero (Algorithms 1-4).
3. **Context learning** (φ, ``W_z``, ``W_ĉ``): L_FD (:meth:`ForwardDynamicsLoss.transition_loss`)
   and λ_cross · L_cross (:meth:`CrossModalLoss.pair_loss`); θ gets no gradient.

:class:`~torchrl_dali.objectives.context_steps.ContextSteps` says which steps get ``ĉ``, with or
without gradient: L_FD at every world-model step whose next transition is in the sample
(``fd_targets="all"``) or at the segment end ``t = T - 2`` (``"end"``); L_cross at the segment end
(``cross_targets="end"``) against the posterior sample of an RSSM started at zero ``K`` steps back
(a no-grad unroll; the world-model pass itself when ``history = T - 1 - K``), or at every such step
(``"all"``) against the world-model pass's ``z``. ``posterior_context_gradient=True`` (shallow, ĉ in
the posterior) makes L_cross's ``z_t`` the straight-through function of ``ĉ_t`` through ``q_θ`` with θ
frozen (§4.3 read literally): same values, and φ also trained through the posterior.
``fd_context="held"`` (not in the paper) gives every L_FD transition of a segment the segment's first
``ĉ`` (transitions after a done in the segment do not count), so only what holds along the segment (the
context) lowers L_FD, not a summary of the state. Replay slices hold one episode, so no done falls there.
``cross_context="held"`` (not in the paper; needs ``cross_targets="all"``) pairs that same first ``ĉ`` with
every step's ``z`` in L_cross, so ``W_ĉ z_t`` can only match ``ĉ`` in what holds along the segment.

Padded history (``make_replay_buffer``): windows and the unroll reset at ``is_init`` and never read
the zero steps; the encoder's token statistics skip them (``("collector", "mask")``).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import NamedTuple

import torch
from tensordict import TensorDictBase
from tensordict.utils import NestedKey, unravel_key
from torch import nn
from torchrl.objectives import DreamerV3ModelLoss

from torchrl_dali._torchrl_private import unimix_probs
from torchrl_dali.modules.context_source import GroundTruthContext, InferredContext
from torchrl_dali.modules.world_model import ContextWorldModel
from torchrl_dali.objectives.context_losses import CrossModalLoss, ForwardDynamicsLoss
from torchrl_dali.objectives.context_steps import CROSS_TARGETS, FD_TARGETS, ContextSteps, Spans, position
from torchrl_dali.objectives.functional import CONTEXT_NORMS

__all__ = ["DALIWorldModelLoss", "ContextLosses", "FD_CONTEXTS", "CROSS_CONTEXTS"]

#: Which ``ĉ`` L_FD reads: ``"window"``, each transition its own (Eq. 1); ``"held"``, the segment's first one.
FD_CONTEXTS = ("window", "held")
#: Which ``ĉ`` L_cross pairs with ``z_t``: ``"window"``, ``ĉ_t`` (Eq. 2); ``"held"``, the segment's first one.
CROSS_CONTEXTS = ("window", "held")


def _next(key: NestedKey) -> tuple:
    return unravel_key(("next", key))


def _zero_state(sample: TensorDictBase, keys, wm: nn.Module) -> None:
    """Zero ``"state"`` and ``"belief"`` in ``sample``, in the world model's dtype."""
    zeros = {"device": sample.device, "dtype": next(wm.parameters()).dtype}
    sample.set(keys.state, torch.zeros(*sample.shape, wm.size.state_dim, **zeros))
    sample.set(keys.belief, torch.zeros(*sample.shape, wm.size.deter, **zeros))


class ContextLosses(NamedTuple):
    """The context losses a :class:`DALIWorldModelLoss` computes L_FD and L_cross with (``None``: none)."""

    forward_dynamics: ForwardDynamicsLoss | None
    cross_modal: CrossModalLoss | None


class _Contexts(NamedTuple):
    """The contexts of one sample, by use (see :class:`Spans`)."""

    world_model: torch.Tensor | None  # detached, the world-model steps
    gradient: torch.Tensor | None = None  # with gradient, the steps of Spans.gradient
    unroll: torch.Tensor | None = None  # detached, the steps of the extra unroll
    inputs: tuple | None = None  # (o_t, a_t, is_init, o_{t+1}) as the encoder reads them


class DALIWorldModelLoss(DreamerV3ModelLoss):
    """DreamerV3 world-model loss of a context-conditioned world model, plus DALI's context losses.

    A drop-in subclass of :class:`~torchrl.objectives.DreamerV3ModelLoss` (same keywords, same
    ``(losses, world_model_output)``); with ``context=None`` and ``history=0`` it is TorchRL's loss
    (after zeroing ``"state"`` / ``"belief"``).

    Args:
        world_model: the world model (reads ``("next", context_embedding)`` when it integrates a context).
        context: ``None`` (Dreamer-DR), a :class:`GroundTruthContext` (cRSSM)
            or an :class:`InferredContext` (DALI).
        forward_model: the forward model ``f^w_φ`` (DALI).
        cross_maps: the :class:`CrossModalMaps` ``W_z``, ``W_ĉ`` (DALI with ``lambda_cross > 0``).
        lambda_cross: weight of L_cross.
        lambda_fd: weight of L_FD.
        history: leading steps of a sample that only feed context windows (default ``K - 1`` for DALI, else 0).
        fd_targets: ``"all"`` (default) or ``"end"``.
        fd_context: the ``ĉ`` L_FD reads: ``"window"`` (default, Eq. 1: each transition the one of the window
            ending at its ``o_t``) or ``"held"`` (the first world-model step's, for every transition of the
            segment in its episode; needs ``fd_targets="all"``).
        cross_targets: ``"end"`` (default) or ``"all"`` (the default with ``cross_context="held"``).
        cross_context: the ``ĉ`` L_cross pairs with ``z_t``: ``"window"`` (default, Eq. 2: ``ĉ_t``) or
            ``"held"`` (the first world-model step's, for every step of its episode; needs ``cross_targets="all"``).
        cross_context_norm: ``"none"`` (Eq. 2, default) or ``"batch"``
            (:func:`~torchrl_dali.objectives.functional.cross_modal_loss`).
        cross_context_weight: weight of L_cross's ĉ-term relative to its z-term (Eq. 2: 1;
            :func:`~torchrl_dali.agent.make_agent` uses :data:`~torchrl_dali.agent.CROSS_CONTEXT_WEIGHT`).
        posterior_context_gradient: ĉ's gradient through the shallow posterior into L_cross (module
            docstring); needs ``lambda_cross > 0`` and :attr:`~ContextWorldModel.context_in_posterior`.
        fd_feature_reduction: ``"sum"`` (squared L2 norm, the paper) or ``"mean"``.
        zero_initial_state: start ``h`` and ``z`` at zero at the first world-model step.
        variant: the variant's name, for error messages.
        **kwargs: :class:`~torchrl.objectives.DreamerV3ModelLoss` keywords.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from torchrl_dali.modules.context_encoder import ContextEncoder
        >>> from torchrl_dali.modules.forward_model import ForwardModel
        >>> from torchrl_dali.modules.context_source import InferredContext
        >>> wm = ContextWorldModel((3,), 1, size="tiny", integration="shallow", context_dim=8)
        >>> loss = DALIWorldModelLoss(
        ...     wm, context=InferredContext(ContextEncoder(4, hidden=8), window=4),
        ...     forward_model=ForwardModel(3, 1, hidden=8), free_bits=1.0)
        >>> loss.set_keys(pixels="observation", reco_pixels="reco_observation")
        >>> T = 3 + 5  # history K - 1 = 3, then 5 world-model steps
        >>> td = TensorDict({
        ...     "observation": torch.randn(2, T, 3), "action": torch.randn(2, T, 1),
        ...     "is_init": torch.zeros(2, T, 1, dtype=torch.bool),
        ...     "next": {"observation": torch.randn(2, T, 3), "reward": torch.randn(2, T, 1),
        ...              "done": torch.zeros(2, T, 1, dtype=torch.bool),
        ...              "terminated": torch.zeros(2, T, 1, dtype=torch.bool)},
        ... }, [2, T])
        >>> losses, out = loss(td)
        >>> out.shape, sorted(k for k in losses.keys() if k.startswith("loss_"))
        (torch.Size([2, 5]), ['loss_forward_dynamics', 'loss_model_kl', 'loss_model_reco', 'loss_model_reward'])
    """

    @dataclass
    class _AcceptedKeys(DreamerV3ModelLoss._AcceptedKeys):
        """TorchRL's keys, plus ``observation`` (what the windows read), ``action``, ``is_init``, ``state``,
        ``belief``, ``context_embedding`` (under ``"next"``: the world model's context key) and ``mask``
        (real vs zero-padded history steps, optional)."""

        observation: NestedKey = "observation"
        action: NestedKey = "action"
        is_init: NestedKey = "is_init"
        state: NestedKey = "state"
        belief: NestedKey = "belief"
        context_embedding: NestedKey = "context_embedding"
        mask: NestedKey = ("collector", "mask")

    tensor_keys: _AcceptedKeys
    default_keys = _AcceptedKeys

    def __init__(
        self,
        world_model: ContextWorldModel,
        *,
        context: GroundTruthContext | InferredContext | None = None,
        forward_model: nn.Module | None = None,
        cross_maps: nn.Module | None = None,
        lambda_cross: float = 0.0,
        lambda_fd: float = 1.0,
        history: int | None = None,
        fd_targets: str | None = None,
        fd_context: str = "window",
        cross_targets: str | None = None,
        cross_context: str = "window",
        cross_context_norm: str = "none",
        cross_context_weight: float = 1.0,
        posterior_context_gradient: bool = False,
        fd_feature_reduction: str = "sum",
        zero_initial_state: bool = True,
        variant: str = "dali",
        **kwargs,
    ):
        super().__init__(world_model, **kwargs)
        integration = getattr(world_model, "integration", "none")
        if (context is None) != (integration == "none"):
            raise ValueError(
                f"variant {variant!r}: a world model with integration={integration!r} needs "
                f"{'no' if integration == 'none' else 'a'} context source, got context={context!r}"
            )
        inferred = isinstance(context, InferredContext)
        if inferred and forward_model is None:
            raise ValueError(f"variant {variant!r}: an inferred context needs a forward_model (L_FD)")
        if lambda_cross and (not inferred or cross_maps is None):
            raise ValueError(
                f"variant {variant!r}: lambda_cross={lambda_cross} needs an inferred context and cross_maps"
            )
        fd_targets, cross_targets = fd_targets or "all", cross_targets or ("all" if cross_context == "held" else "end")
        for name, value, allowed in (
            ("fd_targets", fd_targets, FD_TARGETS),
            ("fd_context", fd_context, FD_CONTEXTS),
            ("cross_targets", cross_targets, CROSS_TARGETS),
            ("cross_context", cross_context, CROSS_CONTEXTS),
            ("cross_context_norm", cross_context_norm, CONTEXT_NORMS),
        ):
            if value not in allowed:
                raise ValueError(f"unknown {name} {value!r}; allowed values are {list(allowed)}")
        if fd_context == "held" and fd_targets != "all":
            raise ValueError(
                f"variant {variant!r}: fd_context='held' gives the segment's first ĉ to every L_FD transition after "
                f"it, which needs fd_targets='all' (got {fd_targets!r})"
            )
        if cross_context == "held" and cross_targets != "all":
            raise ValueError(
                f"variant {variant!r}: cross_context='held' pairs the segment's first ĉ with every step's z, which "
                f"needs cross_targets='all' (got {cross_targets!r})"
            )
        if cross_context == "held" and posterior_context_gradient:
            raise ValueError(
                f"variant {variant!r}: cross_context='held' needs posterior_context_gradient=False: z_t is the "
                f"posterior of its own ĉ_t, not of the segment's first"
            )
        if not cross_context_weight >= 0:
            raise ValueError(f"cross_context_weight must be >= 0, got {cross_context_weight!r}")
        if posterior_context_gradient and not (lambda_cross and getattr(world_model, "context_in_posterior", False)):
            raise ValueError(
                f"variant {variant!r}: posterior_context_gradient=True lets ĉ's gradient through the shallow "
                f"posterior into L_cross; it needs lambda_cross > 0 (got {lambda_cross}) and ĉ in the posterior "
                f"(integration='shallow', shallow_input='posterior'; got integration={integration!r}, "
                f"shallow_input={getattr(world_model, 'shallow_input', None)!r})"
            )
        window = context.window if inferred else 0
        if history is None:
            history = window - 1 if inferred else 0
        if not isinstance(history, int) or history < 0:
            raise ValueError(f"history must be a non-negative integer, got {history!r}")
        self.context = context
        self.forward_model = forward_model
        self.cross_maps = cross_maps
        self.lambda_cross = lambda_cross
        self.lambda_fd = lambda_fd
        self.history = history
        self.window = window
        self.fd_targets = fd_targets
        self.fd_context = fd_context
        self.cross_targets = cross_targets
        self.cross_context = cross_context
        self.cross_context_norm = cross_context_norm
        self.cross_context_weight = float(cross_context_weight)
        self.posterior_context_gradient = bool(posterior_context_gradient)
        self.fd_feature_reduction = fd_feature_reduction
        self.zero_initial_state = zero_initial_state
        self.variant = variant
        self.inferred = inferred
        source = "inferred" if inferred else "none" if context is None else "ground_truth"
        self.steps = ContextSteps(
            source,
            history,
            window,
            fd_targets if inferred else None,
            cross_targets if inferred and lambda_cross else None,
        )
        """Which steps get ``ĉ``, with or without gradient."""
        # A tuple keeps the context losses (which hold this loss's own modules) out of the module tree, so
        # the state_dict keeps one entry per tensor ("forward_model.*", ...).
        fd_loss = cross_loss = None
        if inferred:
            fd_loss = ForwardDynamicsLoss(
                context.encoder, forward_model, window, feature_reduction=fd_feature_reduction
            )
        if inferred and lambda_cross:
            cross_loss = CrossModalLoss(
                cross_maps,
                lambda_cross=lambda_cross,
                feature_reduction=fd_feature_reduction,
                context_norm=cross_context_norm,
                context_weight=cross_context_weight,
            )
        self.context_losses = ContextLosses(fd_loss, cross_loss)
        if integration != "none":
            self.set_keys(context_embedding=world_model.context_key)

    def min_length(self, sequence_length: int = 1) -> int:
        """The sample length needed for ``sequence_length`` world-model steps."""
        return self.steps.min_length(sequence_length)

    def _get(self, tensordict: TensorDictBase, key: NestedKey) -> torch.Tensor:
        value = tensordict.get(key, None)
        if value is None:
            raise KeyError(f"{type(self).__name__} (variant {self.variant!r}): key {key!r} is missing from the sample")
        return value

    def _token_inputs(self, tensordict: TensorDictBase) -> tuple[torch.Tensor, torch.Tensor]:
        """``(o_t, o_{t+1})`` as the context encoder sees them: raw vectors, or the detached CNN embedding."""
        keys = self.tensor_keys
        observation = self._get(tensordict, keys.observation)
        next_observation = self._get(tensordict, _next(keys.observation))
        if getattr(self.world_model, "pixels", False):
            with torch.no_grad():
                observation = self.world_model.embed(observation)
                next_observation = self.world_model.embed(next_observation)
        return observation.detach(), next_observation.detach()

    def context_embeddings(self, tensordict: TensorDictBase, start: int | None = None) -> torch.Tensor:
        """The context the world model reads at steps ``start..T-1`` (default ``history``): entry ``j`` is the
        context of ``("next", observation)[j]`` (DALI's ``ĉ``, no gradient, or the normalised ground truth)."""
        start = self.history if start is None else start
        if isinstance(self.context, GroundTruthContext):
            return self.context.read(tensordict[..., start:], prefix=("next",))
        if not self.inferred:
            raise ValueError(f"variant {self.variant!r} has no context")
        with torch.no_grad():
            return self._contexts(self._context_inputs(tensordict), start)

    def _context_inputs(self, tensordict: TensorDictBase, update_statistics: bool = False) -> tuple:
        """``(o_t, a_t, is_init, o_{t+1})`` of the sample as the context encoder reads them."""
        keys = self.tensor_keys
        observation, next_observation = self._token_inputs(tensordict)
        action = self._get(tensordict, keys.action).detach()
        is_init = self._get(tensordict, keys.is_init)
        if update_statistics:  # the encoder's token statistics move before this batch is encoded
            mask = tensordict.get(keys.mask, None)
            self.context.update_statistics(observation, action, is_init, mask=mask)
        return observation, action, is_init, next_observation

    def _contexts(self, inputs: tuple, start: int, stop: int | None = None) -> torch.Tensor:
        """``ĉ`` of the windows ending at the next observations of steps ``start .. stop - 1`` (no windows built)."""
        return self.context.sequence_contexts(*inputs, start=start, stop=stop)

    def unroll_segment(self, tensordict: TensorDictBase, contexts: torch.Tensor) -> TensorDictBase:
        """The no-grad K-step RSSM unroll (Algorithms 2 / 4) of steps ``T-1-K .. T-2`` of a sample ``[*B, T]``,
        with their detached context ``[*B, K, C]``: the world model's latent outputs on those steps."""
        T, K = tensordict.shape[-1], self.window
        keys = self.tensor_keys
        segment = tensordict[..., T - 1 - K : T - 1].select(
            keys.action, keys.is_init, _next(keys.observation), strict=False
        )
        _zero_state(segment, keys, self.world_model)
        segment.set(_next(keys.context_embedding), contexts)
        with torch.no_grad():
            return self.world_model.latent_model(segment)

    def frozen_posterior_logits(
        self, belief: torch.Tensor, embedding: torch.Tensor, context: torch.Tensor
    ) -> torch.Tensor:
        """``q_θ``'s logits ``[..., stoch, classes]`` at ``(h, [e(o), ĉ])`` (TorchRL's posterior projector, no
        draw), θ frozen and ``h``, ``e(o)`` detached: gradient to ``context`` only."""
        posterior = self.world_model.nets.posterior
        projector = posterior.obs_rnn_to_post_projector
        frozen = {name: value.detach() for name, value in projector.named_parameters()}
        inputs = torch.cat([belief.detach(), embedding.detach(), context.to(embedding.dtype)], -1)
        logits = torch.func.functional_call(projector, frozen, (inputs,))
        return logits.unflatten(-1, (posterior.num_categoricals, posterior.num_classes))

    def posterior_sample_through_context(
        self, belief: torch.Tensor, embedding: torch.Tensor, context: torch.Tensor, sample: torch.Tensor
    ) -> torch.Tensor:
        """``sample`` (a flat one-hot posterior sample, its value kept) as the straight-through function of
        ``context`` through the unimix probabilities of :meth:`frozen_posterior_logits`, as TorchRL's posterior."""
        logits = self.frozen_posterior_logits(belief, embedding, context)
        probs = unimix_probs(logits, self.world_model.nets.posterior.unimix).reshape(sample.shape)
        return probs + (sample.detach() - probs).detach()

    def check_sample(self, tensordict: TensorDictBase) -> None:
        """Raises, before any work, on a sample this loss cannot read: not ``[B, T]`` (a flat ``[B * T]`` one
        would be read as one sequence across slices), or too short."""
        name = f"{type(self).__name__} (variant {self.variant!r})"
        if tensordict.batch_dims < 2:
            raise ValueError(
                f"{name} needs a [B, T] sample (slices x time, time last), got batch size "
                f"{list(tensordict.batch_size)}: a flat sample (SliceSampler's default output_layout) would be read "
                f"as one sequence across slice boundaries; sample with SliceSampler(..., output_layout='batch_time') "
                f"(make_replay_buffer does) or reshape it to [num_slices, slice_len] (one sequence: unsqueeze(0))"
            )
        # L_cross at every step needs a world-model step whose next transition is in the sample.
        T, needed = tensordict.shape[-1], self.steps.shortest()
        if T < needed:
            parts = [f"history={self.history} window steps + 1 world-model step"]
            if self.steps.cross_targets == "end":
                parts.append(f"the L_cross segment: max(2K - 1, K + 2) with K={self.window}")
            elif self.steps.cross_targets == "all":
                parts.append("L_cross at every step: 2 world-model steps")
            raise ValueError(
                f"{name}: the sample has T={T} steps, it needs at least {needed} ({'; '.join(parts)}): sample "
                f"slices of agent.sample_length(L) (= loss.min_length(L)) steps for L world-model steps"
            )

    def forward(self, tensordict: TensorDictBase) -> tuple[TensorDictBase, TensorDictBase]:
        """``(losses, world-model output)``: context, then world model, then context learning."""
        self.check_sample(tensordict)
        spans = self.steps.spans(tensordict.shape[-1])
        contexts = self._context(tensordict, spans)
        losses, output = self._world_model(tensordict, contexts)
        if self.inferred:
            self._context_learning(tensordict, spans, contexts, losses, output)
        return losses, output

    def _context(self, tensordict: TensorDictBase, spans: Spans) -> _Contexts:
        """Phase 1: the context of the world-model steps (detached), of the unroll, and ``ĉ`` with gradient."""
        if not self.inferred:
            if self.context is None:
                return _Contexts(None)
            return _Contexts(self.context.read(tensordict[..., spans.world_model], prefix=("next",)))
        inputs = self._context_inputs(tensordict, update_statistics=self.training)
        gradient = self._contexts(inputs, spans.gradient.start, spans.gradient.stop)
        if spans.no_gradient is None:  # one pass with gradient gives every ĉ needed
            detached, encoded = gradient.detach(), spans.gradient
        else:
            with torch.no_grad():
                detached = self._contexts(inputs, spans.no_gradient.start, spans.no_gradient.stop)
            encoded = spans.no_gradient
            if encoded.stop == spans.gradient.start:  # the earlier steps, then the pass with gradient
                detached, encoded = (
                    torch.cat([detached, gradient.detach()], -2),
                    slice(encoded.start, spans.gradient.stop),
                )
        unroll = None if spans.unroll is None else detached[..., position(spans.unroll, encoded), :]
        return _Contexts(detached[..., position(spans.world_model, encoded), :], gradient, unroll, inputs)

    def _world_model(self, tensordict: TensorDictBase, contexts: _Contexts) -> tuple[TensorDictBase, TensorDictBase]:
        """Phase 2: TorchRL's :meth:`DreamerV3ModelLoss.forward` on the world-model steps, ``h``, ``z`` from zero."""
        keys, wm, H = self.tensor_keys, self.world_model, self.history
        sample = (tensordict[..., H:] if H else tensordict).copy()
        if self.zero_initial_state and getattr(wm, "size", None) is not None:
            _zero_state(sample, keys, wm)
        if contexts.world_model is not None:
            sample.set(_next(keys.context_embedding), contexts.world_model.detach())
        return super().forward(sample)

    def _context_learning(
        self, tensordict: TensorDictBase, spans: Spans, contexts: _Contexts, losses: TensorDictBase, output
    ) -> None:
        """Phase 3: L_FD and λ_cross · L_cross into ``losses`` (φ, ``W_z``, ``W_ĉ`` only)."""
        # Step j's ĉ is the window ending at o_{j+1}: its transition is (o_{j+1}, a_{j+1}) -> o_{j+2}.
        _, action, _, next_observation = contexts.inputs  # detached (pixels: the CNN embedding)
        now, after = spans.fd, slice(spans.fd.start + 1, spans.fd.stop + 1)
        done = self._get(tensordict, _next(self.tensor_keys.done))[..., now, :]
        done = done.reshape(done.shape[:-1]).bool()
        context = contexts.gradient[..., position(now, spans.gradient), :]
        valid = ~done  # o_{j+1} and o_{j+2} in one episode
        if self.fd_context == "held":  # the first ĉ, for the transitions of its episode (no done since)
            context = context[..., :1, :].expand_as(context)
            valid = done.long().cumsum(-1) == 0
        terms = self.context_losses.forward_dynamics.transition_loss(
            next_observation[..., now, :],
            action[..., after, :],
            next_observation[..., after, :],
            context,
            valid,
            update_statistics=self.training,
        )
        losses.set("loss_forward_dynamics", self.lambda_fd * terms["loss_forward_dynamics"].reshape(1))
        losses.set("forward_dynamics_mse_raw", terms["forward_dynamics_mse_raw"].reshape(1))
        context = contexts.world_model
        losses.set("context_std", context.reshape(-1, context.shape[-1]).std(0).mean().reshape(1))
        if spans.cross is not None:
            losses.update(self._cross_modal(tensordict, spans, contexts, output).apply(lambda v: v.reshape(1)))

    def _cross_modal(self, tensordict: TensorDictBase, spans: Spans, contexts: _Contexts, output) -> TensorDictBase:
        """λ_cross · L_cross between ``ĉ_t`` and ``z_t``: from the world-model pass, or from the extra unroll."""
        if spans.unroll is None:
            latents, at = output, position(spans.cross, spans.world_model)
        else:
            latents, at = self.unroll_segment(tensordict, contexts.unroll), position(spans.cross, spans.unroll)
        context = contexts.gradient[..., position(spans.cross, spans.gradient), :]
        latent = latents.get(("next", self.tensor_keys.state))[..., at, :].detach()
        mask = None
        if self.cross_context == "held":  # the first ĉ, for the steps of its episode: no done before the step
            done = self._get(tensordict, _next(self.tensor_keys.done))[..., spans.cross, :]
            done = done.reshape(done.shape[:-1]).long()
            context, mask = context[..., :1, :].expand_as(context), (done.cumsum(-1) - done) == 0
        if self.posterior_context_gradient:
            belief = latents.get(("next", self.tensor_keys.belief))[..., at, :]
            embedding = latents.get(("next", "obs_embedding"))[..., at, :]
            latent = self.posterior_sample_through_context(belief, embedding, context, latent)
        cross_modal = self.context_losses.cross_modal
        return cross_modal.pair_loss(context, latent, mask, detach_latent=not self.posterior_context_gradient)
