"""``DALIWorldModelLoss``: TorchRL's DreamerV3 world-model loss with the context inside.

What one call does, for a replay sample ``[*B, T]`` (time last, at least one
batch dimension: :meth:`DALIWorldModelLoss.check_sample`) whose first
``history`` steps are used only to build context windows (``T = history + L``):

1. **Context** of every world-model step. DALI: ``ĉ`` of the window ending
   at each step's next observation (the observation whose latent the step
   computes), from the K-token windows of the whole sample
   (:meth:`InferredContext.sequence_windows`), so a window at the first
   world-model step still sees its ``K - 1`` predecessors: the ``ĉ`` the
   loss feeds the world model is the ``ĉ`` the acting policy computed online
   for the same trajectory. The encoder reads the windows without building
   them (:meth:`InferredContext.sequence_contexts`). cRSSM: the normalised ground truth
   ``("next", "context", <name>)``. It is written, **detached**, under
   ``("next", "context_embedding")`` of the last ``L`` steps.
2. **World model** (θ): TorchRL's :class:`~torchrl.objectives.DreamerV3ModelLoss`
   terms (reconstruction, two-hot reward, continue, dynamics / representation
   KL with free bits) on the last ``L`` steps, ``h`` and ``z`` starting at zero
   at the first of them (Algorithms 1-4: ``h_0 = 0``). φ gets no gradient:
   ``ĉ`` is detached.
3. **Context learning** (φ = encoder + forward model, and ``W_z``, ``W_ĉ``):
   ``loss_forward_dynamics`` = L_FD and ``loss_cross_z`` + ``loss_cross_context``
   = λ_cross · L_cross, the unroll of Algorithms 2 / 4. θ gets no gradient.

The context-learning segment (Algorithms 2 / 4). Its end ``t`` is the
second-to-last step of the sample (the last one whose transition
``(o_t, a_t) -> o_{t+1}`` is in the sample): L_FD on ``(o_t, a_t, ĉ_t)`` and
L_cross between ``ĉ_t`` and the posterior sample ``z_t`` of an RSSM started at
zero ``K`` steps back (``"state"`` and ``"belief"`` zeroed ``K`` entries
before, TorchRL's layout) and unrolled with ``h``, ``z`` and ``ĉ`` detached.
In that unroll every use of ``h_τ``, ``z_τ`` is detached and ``z_t`` enters
L_cross detached, so no gradient can flow through it at all (``ĉ_τ``'s path
through the shallow posterior ends in a detached ``z_τ``): it runs under
``torch.no_grad``, which gives the same values and the same gradients. If the
world-model sequence starts exactly ``K`` steps before ``t``
(``history = T - 1 - K``), the world-model pass *is* that unroll (same inputs,
same zero start): its posterior sample is reused and no extra unroll runs.
L_FD: by default over every world-model step whose next transition is in the
sample (``fd_targets="all"``, the sum over the K+1-step segments of
Algorithms 1 / 3), for the χ variants too (the encoder study chose it over
Algorithm 2's segment end only, ``"end"``: docs/results/encoder_learning/README.md).
L_cross: at the segment end
(``cross_targets="end"``, the default, one reading of Algorithm 2) or at every
world-model step whose next transition is in the sample (``"all"``, as the
authors' code does), then against the posterior sample ``z`` of the world-model
pass itself (one unroll from zero at the first world-model step, ``h``, ``z``
and ``ĉ`` detached: no extra unroll, and no ``2K - 1`` minimum sample length).
With ``posterior_context_gradient=True`` (shallow integration with ĉ in the
posterior only; not the default) L_cross reads §4.3's "ĉ gradients are preserved
in the world model's encoder" literally: ``z_t`` is that same sample, but as the
straight-through function of ``ĉ_t`` through ``q_θ(z_t | h_t, o_t, ĉ_t)`` with θ
frozen (``h_t`` and ``e(o_t)`` detached), so L_cross also trains φ through the
posterior; its values do not change and θ still gets nothing.

Padded history: a sample from :func:`~torchrl_dali.training.replay.make_replay_buffer`
may start before an episode start, its history steps there zeros and ``False`` in
``("collector", "mask")`` (key ``mask``). The windows and the unroll reset at the
episode's ``is_init`` so they never read those steps; only the encoder's token
statistics need the mask, and they skip the padded steps.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from tensordict import TensorDictBase
from tensordict.utils import NestedKey, unravel_key
from torch import nn
from torchrl.objectives import DreamerV3ModelLoss

from torchrl_dali._torchrl_private import unimix_probs
from torchrl_dali.modules.context_source import GroundTruthContext, InferredContext
from torchrl_dali.modules.world_model import ContextWorldModel
from torchrl_dali.objectives.functional import CONTEXT_NORMS, cross_modal_loss, forward_dynamics_loss

__all__ = ["DALIWorldModelLoss"]

FD_TARGETS = ("all", "end")
CROSS_TARGETS = ("end", "all")


def _next(key: NestedKey) -> tuple:
    return unravel_key(("next", key))


def _parameter_dtype(module: nn.Module) -> torch.dtype:
    """The dtype of the zero initial ``h`` and ``z``: the world model's (float64 models stay float64)."""
    return next(module.parameters()).dtype


class DALIWorldModelLoss(DreamerV3ModelLoss):
    """DreamerV3 world-model loss of a context-conditioned world model, plus DALI's context losses.

    A drop-in for :class:`~torchrl.objectives.DreamerV3ModelLoss` (a subclass:
    same constructor keywords, same ``(losses, world_model_output)`` return);
    with ``context=None`` and ``history=0`` it computes exactly TorchRL's loss
    (after zeroing ``"state"`` / ``"belief"``, see ``zero_initial_state``).

    Args:
        world_model: the world model (reads ``("next", context_embedding)`` when it integrates a context).
        context: ``None`` (Dreamer-DR), a :class:`GroundTruthContext` (cRSSM)
            or an :class:`InferredContext` (DALI).
        forward_model: the forward model ``f^w_φ`` (DALI).
        cross_maps: the :class:`CrossModalMaps` ``W_z``, ``W_ĉ`` (DALI with ``lambda_cross > 0``).
        lambda_cross: weight of L_cross.
        lambda_fd: weight of L_FD.
        history: leading steps of each sample used only for context windows
            (default: ``K - 1`` for DALI, 0 otherwise).
        fd_targets: ``"all"`` (the default) or ``"end"``.
        cross_targets: L_cross at the segment end (``"end"``, default) or at every world-model step
            whose next transition is in the sample (``"all"``).
        cross_context_norm: how L_cross reads ``ĉ``: ``"none"`` (Eq. 2 as written, the default)
            or ``"batch"`` (standardised over the batch: no pull on ``ĉ``'s scale; see
            :func:`~torchrl_dali.objectives.functional.cross_modal_loss`).
        cross_context_weight: weight of L_cross's ĉ-term ``||ĉ - W_ĉ z||²`` relative to its
            z-term (default 1, Eq. 2; :func:`~torchrl_dali.agent.make_agent` defaults to
            :data:`~torchrl_dali.agent.CROSS_CONTEXT_WEIGHT`, 0.1).
        posterior_context_gradient: let ``ĉ_t``'s gradient through the shallow posterior
            reach L_cross (θ frozen; see the module docstring). Default False: Algorithm 2's
            ``z_t.detach()``. Needs ``lambda_cross > 0`` and a world model with
            :attr:`~ContextWorldModel.context_in_posterior`.
        fd_feature_reduction: ``"sum"`` (squared L2 norm, the paper) or ``"mean"``.
        zero_initial_state: zero ``"state"`` and ``"belief"`` of the input
            (``h`` and ``z`` start at zero at the first world-model step).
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
        """Configurable tensordict keys (TorchRL's, plus the following).

        Attributes:
            observation (NestedKey): the observation the context windows read
                (root ``o_t`` and ``("next", ·)``). Defaults to ``"observation"``.
            action (NestedKey): ``a_t``. Defaults to ``"action"``.
            is_init (NestedKey): first step of an episode. Defaults to ``"is_init"``.
            state (NestedKey): RSSM stochastic state input. Defaults to ``"state"``.
            belief (NestedKey): RSSM deterministic state input. Defaults to ``"belief"``.
            context_embedding (NestedKey): the context the world model reads
                (under ``"next"``). Defaults to ``"context_embedding"``; it must
                be the key the world model was built with.
            mask (NestedKey): real (``True``) vs zero-padded history steps of the
                sample (optional). Defaults to TorchRL's ``("collector", "mask")``.
        """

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
        cross_targets: str | None = None,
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
        if fd_targets is None:
            fd_targets = "all"
        if fd_targets not in FD_TARGETS:
            raise ValueError(f"unknown fd_targets {fd_targets!r}; allowed values are {list(FD_TARGETS)}")
        cross_targets = "end" if cross_targets is None else cross_targets
        if cross_targets not in CROSS_TARGETS:
            raise ValueError(f"unknown cross_targets {cross_targets!r}; allowed values are {list(CROSS_TARGETS)}")
        if cross_context_norm not in CONTEXT_NORMS:
            raise ValueError(
                f"unknown cross_context_norm {cross_context_norm!r}; allowed values are {list(CONTEXT_NORMS)}"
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
        self.cross_targets = cross_targets
        self.cross_context_norm = cross_context_norm
        self.cross_context_weight = float(cross_context_weight)
        self.posterior_context_gradient = bool(posterior_context_gradient)
        self.fd_feature_reduction = fd_feature_reduction
        self.zero_initial_state = zero_initial_state
        self.variant = variant
        self.inferred = inferred
        if integration != "none":
            self.set_keys(context_embedding=world_model.context_key)

    # ------------------------------------------------------------------ helpers
    def min_length(self, sequence_length: int = 1) -> int:
        """The sample length needed for ``sequence_length`` world-model steps."""
        length = self.history + sequence_length
        if self.lambda_cross and self.cross_targets == "end":
            length = max(length, 2 * self.window - 1, self.window + 2)
        return length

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
        """The context the world model reads at steps ``start..T-1`` of a sample (default: ``history``).

        Entry ``j`` is the context of ``("next", observation)[j]``: DALI's ``ĉ``
        of the window ending there (no gradient), or the normalised ground truth.
        """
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
        if update_statistics:
            # The encoder standardises tokens with running statistics (buffers):
            # they move in training mode, before this batch is encoded, over the real steps.
            mask = tensordict.get(keys.mask, None)
            self.context.update_statistics(observation, action, is_init, mask=mask)
        return observation, action, is_init, next_observation

    def _contexts(self, inputs: tuple, start: int, stop: int | None = None) -> torch.Tensor:
        """``ĉ`` of the windows ending at the next observations of steps ``start .. stop - 1`` (no windows built)."""
        return self.context.sequence_contexts(*inputs, start=start, stop=stop)

    def unroll_segment(self, tensordict: TensorDictBase, contexts: torch.Tensor) -> TensorDictBase:
        """The no-grad K-step RSSM unroll of the context segment ending at ``T - 2`` (Algorithms 2 / 4).

        Args:
            tensordict: the sample ``[*B, T]``.
            contexts: the detached world-model context of steps ``T-1-K .. T-2``, ``[*B, K, C]``.

        Returns:
            The world model's latent outputs on those ``K`` steps (``("next", "state")``, logits, ...).
        """
        T, K = tensordict.shape[-1], self.window
        keys = self.tensor_keys
        segment = tensordict[..., T - 1 - K : T - 1].select(
            keys.action, keys.is_init, _next(keys.observation), strict=False
        )
        wm = self.world_model
        zeros = {"device": segment.device, "dtype": _parameter_dtype(wm)}
        segment.set(keys.state, torch.zeros(*segment.shape, wm.size.state_dim, **zeros))
        segment.set(keys.belief, torch.zeros(*segment.shape, wm.size.deter, **zeros))
        segment.set(_next(keys.context_embedding), contexts)
        with torch.no_grad():
            return wm.latent_model(segment)

    def frozen_posterior_logits(
        self, belief: torch.Tensor, embedding: torch.Tensor, context: torch.Tensor
    ) -> torch.Tensor:
        """``q_θ``'s logits ``[..., stoch, classes]`` at ``(h, [e(o), ĉ])``, θ frozen: gradient to ``context`` only.

        ``h`` and ``e(o)`` are detached. It evaluates what TorchRL's
        :class:`~torchrl.modules.RSSMPosteriorV3` computes before its draw (its
        projector on ``[h, e]``), so no random number is drawn.
        """
        posterior = self.world_model.nets.posterior
        projector = posterior.obs_rnn_to_post_projector
        frozen = {name: value.detach() for name, value in projector.named_parameters()}
        inputs = torch.cat([belief.detach(), embedding.detach(), context.to(embedding.dtype)], -1)
        logits = torch.func.functional_call(projector, frozen, (inputs,))
        return logits.unflatten(-1, (posterior.num_categoricals, posterior.num_classes))

    def posterior_sample_through_context(
        self, belief: torch.Tensor, embedding: torch.Tensor, context: torch.Tensor, sample: torch.Tensor
    ) -> torch.Tensor:
        """``sample`` (a flat one-hot posterior sample) as the straight-through function of ``context``.

        The value is ``sample``'s (up to rounding); the gradient is the straight-through
        gradient of the unimix probabilities of :meth:`frozen_posterior_logits`, as
        TorchRL's posterior passes it to its logits.
        """
        logits = self.frozen_posterior_logits(belief, embedding, context)
        probs = unimix_probs(logits, self.world_model.nets.posterior.unimix).reshape(sample.shape)
        return probs + (sample.detach() - probs).detach()

    # ------------------------------------------------------------------ world-model terms
    def model_loss(self, tensordict: TensorDictBase) -> tuple[TensorDictBase, TensorDictBase]:
        """TorchRL's :meth:`DreamerV3ModelLoss.forward <torchrl.objectives.DreamerV3ModelLoss.forward>` on a
        world-model sample: ``(losses, world-model output)``."""
        return super().forward(tensordict)

    # ------------------------------------------------------------------ forward
    def check_sample(self, tensordict: TensorDictBase) -> None:
        """Raises, before any work, on a sample this loss cannot read: not ``[B, T]``, or too short.

        A flat ``[B * T]`` sample (``SliceSampler``'s default ``output_layout``)
        would be read as one sequence running across the slice boundaries.
        """
        name = f"{type(self).__name__} (variant {self.variant!r})"
        if tensordict.batch_dims < 2:
            raise ValueError(
                f"{name} needs a [B, T] sample (slices x time, time last), got batch size "
                f"{list(tensordict.batch_size)}: a flat sample (SliceSampler's default output_layout) would be read "
                f"as one sequence across slice boundaries; sample with SliceSampler(..., output_layout='batch_time') "
                f"(make_replay_buffer does) or reshape it to [num_slices, slice_len] (one sequence: unsqueeze(0))"
            )
        # L_cross at every step needs a world-model step whose next transition is in the sample.
        T, needed = tensordict.shape[-1], self.min_length(2 if self.lambda_cross and self.cross_targets == "all" else 1)
        if T < needed:
            parts = [f"history={self.history} window steps + 1 world-model step"]
            if self.lambda_cross and self.cross_targets == "end":
                parts.append(f"the L_cross segment: max(2K - 1, K + 2) with K={self.window}")
            elif self.lambda_cross:
                parts.append("L_cross at every step: 2 world-model steps")
            raise ValueError(
                f"{name}: the sample has T={T} steps, it needs at least {needed} ({'; '.join(parts)}): sample "
                f"slices of agent.sample_length(L) (= loss.min_length(L)) steps for L world-model steps"
            )

    def forward(self, tensordict: TensorDictBase) -> tuple[TensorDictBase, TensorDictBase]:
        self.check_sample(tensordict)
        keys = self.tensor_keys
        T, H, K = tensordict.shape[-1], self.history, self.window
        cross = bool(self.lambda_cross)
        cross_end = cross and self.cross_targets == "end"  # the K-step unroll of Algorithms 2 / 4
        reuse = cross_end and H == T - 1 - K
        every_step = self.fd_targets == "all" or (cross and self.cross_targets == "all")

        # 1. context of the world-model steps (and of the unroll) --------------------
        context_wm = context_grad = context_unroll = None
        if self.inferred:
            inputs = self._context_inputs(tensordict, update_statistics=self.training)
            first = min(H, T - 1 - K) if cross_end and not reuse else H  # first step whose ĉ is needed
            if every_step:
                # One encoder pass with gradient over the world-model steps; the
                # world model gets it detached, the context losses use steps H .. T-2.
                context_steps = self._contexts(inputs, H)
                context_grad = context_steps[..., :-1, :]
                if first < H:
                    with torch.no_grad():
                        before = self._contexts(inputs, first, H)
                    context_steps = torch.cat([before, context_steps], -2)
                context_all = context_steps.detach()
            else:
                with torch.no_grad():
                    context_all = self._contexts(inputs, first)
                context_grad = self._contexts(inputs, T - 2, T - 1)  # the segment end T-2, [*B, 1, C]
            context_wm = context_all[..., H - first :, :]
            if cross_end and not reuse:
                context_unroll = context_all[..., T - 1 - K - first : T - 1 - first, :]
        elif self.context is not None:
            context_wm = self.context.read(tensordict[..., H:], prefix=("next",))

        # 2. world model --------------------------------------------------------
        sample = tensordict[..., H:] if H else tensordict
        sample = sample.copy()
        wm = self.world_model
        if self.zero_initial_state:
            size = getattr(wm, "size", None)
            if size is not None:
                zeros = {"device": sample.device, "dtype": _parameter_dtype(wm)}
                sample.set(keys.state, torch.zeros(*sample.shape, size.state_dim, **zeros))
                sample.set(keys.belief, torch.zeros(*sample.shape, size.deter, **zeros))
        if context_wm is not None:
            sample.set(_next(keys.context_embedding), context_wm.detach())
        losses, output = self.model_loss(sample)

        if not self.inferred:
            return losses, output

        # 3. context learning ----------------------------------------------------
        observation, action, _, next_observation = inputs  # detached (pixels: the CNN embedding, computed once)
        done = self._get(tensordict, _next(keys.done))
        span = slice(H, T - 1) if self.fd_targets == "all" else slice(T - 2, T - 1)
        nxt = slice(span.start + 1, span.stop + 1)
        fd_context = context_grad if self.fd_targets == "all" or not every_step else context_grad[..., -1:, :]
        fd_obs = next_observation[..., span, :]  # o_t: the next observation of step j
        fd_action = action[..., nxt, :]  # a_t: taken at o_t (entry j + 1)
        fd_target_obs = next_observation[..., nxt, :]  # o_{t+1}
        mask = ~done[..., span, :].reshape(fd_obs.shape[:-1]).bool()  # o_t and o_{t+1} in the same episode
        delta = fd_target_obs - fd_obs
        if self.training:
            self.forward_model.update_statistics(delta, mask=mask, observation=fd_obs)
        prediction = self.forward_model(fd_obs, fd_action, fd_context)
        target = self.forward_model.standardize_delta(delta)
        loss_fd = forward_dynamics_loss(prediction, target, mask, feature_reduction=self.fd_feature_reduction)
        losses.set("loss_forward_dynamics", self.lambda_fd * loss_fd.reshape(1))
        with torch.no_grad():
            raw = ((prediction - target) * self.forward_model.delta_std).pow(2).sum(-1)
            losses.set("forward_dynamics_mse_raw", (raw * mask).sum().div(mask.sum().clamp_min(1)).reshape(1))
            losses.set("context_std", context_wm.reshape(-1, context_wm.shape[-1]).std(0).mean().reshape(1))

        if cross:
            if not cross_end:  # every step H .. T-2: the world-model pass's posterior samples
                latents, step, cross_context = output, slice(None, -1), context_grad
            elif reuse:
                latents, step, cross_context = output, K - 1, context_grad[..., -1, :]
            else:
                latents, step = self.unroll_segment(tensordict, context_unroll), -1
                cross_context = context_grad[..., -1, :]
            latent = latents.get(("next", keys.state))[..., step, :].detach()
            if self.posterior_context_gradient:
                belief = latents.get(("next", keys.belief))[..., step, :]
                embedding = latents.get(("next", "obs_embedding"))[..., step, :]
                latent = self.posterior_sample_through_context(belief, embedding, cross_context, latent)
            loss_z, loss_c = cross_modal_loss(
                cross_context,
                latent,
                self.cross_maps,
                feature_reduction=self.fd_feature_reduction,
                detach_latent=not self.posterior_context_gradient,
                context_norm=self.cross_context_norm,
            )
            losses.set("loss_cross_z", self.lambda_cross * loss_z.reshape(1))
            losses.set("loss_cross_context", self.lambda_cross * self.cross_context_weight * loss_c.reshape(1))
        return losses, output
