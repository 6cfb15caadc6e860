"""A lean evaluation of TorchRL's DreamerV3 RSSM: same parameters, same results, far fewer operators.

TorchRL's block-GRU RSSM (:class:`~torchrl.modules.RSSMPriorV3` with
``recurrent_model="block_gru"``, :class:`~torchrl.modules.RSSMPosteriorV3`)
runs about 500 small ATen operators per posterior step (per-projection
``Linear -> RMSNorm -> SiLU`` with dtype casts, the block linears as
reshape / transpose / ``bmm``, the input concatenation repeated per block, the
prior head and a discarded prior draw in the loop). At the tiny preset they
are nearly all overhead. :class:`FusedRSSM` reads the **same parameters** and
computes the same function with

- the weights re-laid out once per call (outside the time loop, so autograd
  still reaches every parameter): the belief and state projections as one
  block-diagonal matmul, the first GRU layer (``[h_k, features]`` per block)
  as one dense matmul, the gates as one block-diagonal matmul whose columns
  are ordered ``[reset | candidate | update]``;
- everything that does not depend on the recurrence computed for all steps
  at once: the reset-masked and squashed actions and their projection, the
  context projection (deep integration), the observation embedding's share
  of the posterior's first layer, and the prior head (the prior logits do not
  feed the posterior rollout);
- the straight-through categorical sample drawing from the same uniforms
  (TorchRL's ``torch.rand(T, 2, *batch, stoch)`` layout, draw ``[t, 1]``).

Results equal the reference up to floating-point summation order
(tests/test_fused_rssm.py compares outputs and parameter gradients);
the random stream is unchanged. Only float32 (or float64) modules of the expected types
and layouts are supported (:meth:`FusedRSSM.supports`); the rollouts fall
back to the reference otherwise, or when ``lean`` is off.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn
from torchrl.modules.models.model_based import (
    RSSMPosteriorV3,
    RSSMPriorV3,
    RSSMRolloutV3,
    _DreamerV3BlockLinear,
    _DreamerV3RMSNorm,
)

from torchrl_dali.modules.fused_rssm_function import PosteriorRollout, PriorPlan, PriorStep, RSSMSpec

__all__ = ["FusedRSSM", "FusedRSSMRolloutV3", "unimix_probs"]

_UPDATE_BIAS = -1.0  # TorchRL's block GRU: sigmoid(update - 1)


def _mlp_spec(sequential: nn.Module) -> list[tuple[nn.Linear, _DreamerV3RMSNorm | None, bool]] | None:
    """``[(linear, rms_norm or None, silu)]`` of a ``Linear [-> RMSNorm] [-> SiLU]`` stack, None for anything else."""
    if not isinstance(sequential, nn.Sequential):
        return None
    spec = []
    for module in sequential:
        if type(module) is nn.Linear:
            spec.append([module, None, False])
        elif isinstance(module, _DreamerV3RMSNorm) and spec and spec[-1][1] is None and not spec[-1][2]:
            spec[-1][1] = module
        elif type(module) is nn.SiLU and spec and not spec[-1][2]:
            spec[-1][2] = True
        else:
            return None
    return [tuple(layer) for layer in spec] or None


def _norm_act(value: torch.Tensor, norm: _DreamerV3RMSNorm | None, act: bool) -> torch.Tensor:
    if norm is not None:
        value = F.rms_norm(value, (value.shape[-1],), norm.weight, norm.eps)
    return F.silu(value) if act else value


def _mlp(value: torch.Tensor, spec, first: torch.Tensor | None = None) -> torch.Tensor:
    """Run an MLP spec; ``first`` replaces the first linear's output (precomputed)."""
    for index, (linear, norm, act) in enumerate(spec):
        value = first if index == 0 and first is not None else F.linear(value, linear.weight, linear.bias)
        value = _norm_act(value, norm, act)
    return value


def _block_columns(weight: torch.Tensor) -> torch.Tensor:
    """A block linear's ``(blocks, in, out)`` kernel applied to a shared input, as one ``(in, blocks * out)`` matrix."""
    return weight.permute(1, 0, 2).reshape(weight.shape[1], weight.shape[0] * weight.shape[2])


def unimix_probs(logits: torch.Tensor, unimix: float) -> torch.Tensor:
    """The categorical probabilities DreamerV3 samples from: softmax mixed with ``unimix`` of the uniform."""
    probs = torch.softmax(logits, -1)
    if unimix:
        probs = (1 - unimix) * probs + unimix / logits.shape[-1]
    return probs


def _sample(logits: torch.Tensor, unimix: float, uniform: torch.Tensor) -> torch.Tensor:
    """TorchRL's ``_straight_through_categorical`` for given uniforms (same draw, same values)."""
    probs = unimix_probs(logits, unimix)
    with torch.no_grad():
        # (uniform > cdf).sum(-1): the cdf is non-decreasing, so this is its left insertion index.
        cdf = probs.cumsum(-1)
        index = torch.searchsorted(cdf, uniform.to(cdf.dtype).unsqueeze(-1)).clamp_max_(logits.shape[-1] - 1)
        delta = torch.zeros_like(probs).scatter_(-1, index, 1.0).sub_(probs)
    return probs + delta


class FusedRSSM:
    """The re-laid-out weights of a block-GRU prior and a posterior, for one rollout or one imagination.

    Build one per call (:meth:`from_modules` reads the current parameters,
    differentiably) and use :meth:`rollout` (posterior filtering over a
    sequence, as :class:`~torchrl.modules.RSSMRolloutV3`'s loop) or
    :meth:`prior_step` (one prior sample, as the prior module's forward).

    Args:
        prior: an :class:`~torchrl.modules.RSSMPriorV3` (``block_gru``) or
            :class:`~torchrl_dali.modules.contextual_rssm.ContextRSSMPriorV3`.
        posterior: an :class:`~torchrl.modules.RSSMPosteriorV3` (needed for :meth:`rollout` only).
        with_action: also fuse the action projection into the per-step matmul
            (imagination, where the action comes from the actor); otherwise
            the actions are projected for all steps at once (:meth:`rollout`).

    Examples:
        >>> import torch
        >>> from torchrl.modules import RSSMPosteriorV3, RSSMPriorV3
        >>> prior = RSSMPriorV3(action_shape=(1,), hidden_dim=8, rnn_hidden_dim=8, num_categoricals=2,
        ...                     num_classes=2, action_dim=1, recurrent_model="block_gru", num_blocks=2)
        >>> posterior = RSSMPosteriorV3(hidden_dim=8, num_categoricals=2, num_classes=2, rnn_hidden_dim=8,
        ...                             obs_embed_dim=3, use_rms_norm=True)
        >>> FusedRSSM.supports(prior, posterior)
        True
        >>> fused = FusedRSSM(prior, posterior)
        >>> out = fused.rollout(torch.zeros(5, 4), torch.zeros(5, 8), torch.randn(5, 7, 1), torch.randn(5, 7, 3),
        ...                     torch.zeros(5, 7, 1, dtype=torch.bool), None, torch.rand(7, 2, 5, 2))
        >>> [tuple(o.shape) for o in out]
        [(5, 7, 4), (5, 7, 8), (5, 7, 1), (5, 7, 2, 2), (5, 7, 2, 2), (5, 7, 4), (5, 7, 8)]
    """

    @staticmethod
    def supports(prior: nn.Module, posterior: nn.Module | None = None) -> bool:
        """Whether the modules have the types and layouts this evaluation reproduces (float32 or float64 parameters)."""
        if not isinstance(prior, RSSMPriorV3) or getattr(prior, "recurrent_model", None) != "block_gru":
            return False
        rnn = prior.rnn
        projections = [rnn.belief_projection, rnn.state_projection, rnn.action_projection]
        if hasattr(rnn, "context_projection"):
            projections.append(rnn.context_projection)
        for projection in projections:
            spec = _mlp_spec(projection)
            if spec is None or len(spec) != 1 or spec[0][1] is None or not spec[0][2]:
                return False
        layers = list(rnn.hidden_layers)
        if not layers or len(layers) % 3:
            return False
        for index in range(0, len(layers), 3):
            linear, norm, act = layers[index : index + 3]
            if type(linear) is not _DreamerV3BlockLinear or not isinstance(norm, _DreamerV3RMSNorm):
                return False
            if type(act) is not nn.SiLU:
                return False
        if type(rnn.gates) is not _DreamerV3BlockLinear or _mlp_spec(prior.rnn_to_prior_projector) is None:
            return False
        modules = [prior]
        if posterior is not None:
            if not isinstance(posterior, RSSMPosteriorV3) or _mlp_spec(posterior.obs_rnn_to_post_projector) is None:
                return False
            if posterior.num_categoricals != prior.num_categoricals or posterior.num_classes != prior.num_classes:
                return False
            modules.append(posterior)
        dtypes = {p.dtype for m in modules for p in m.parameters()}
        return dtypes in ({torch.float32}, {torch.float64})

    def __init__(self, prior: nn.Module, posterior: nn.Module | None = None, *, with_action: bool = False):
        rnn = prior.rnn
        self.prior, self.posterior = prior, posterior
        self.stoch, self.classes = prior.num_categoricals, prior.num_classes
        self.num_blocks = nb = rnn.num_blocks
        self.deter = deter = rnn.belief_dim
        block = deter // nb
        self.belief_proj = rnn.belief_projection[0]
        self.state_proj = rnn.state_projection[0]
        self.action_spec = _mlp_spec(rnn.action_projection)
        self.context_spec = _mlp_spec(rnn.context_projection) if hasattr(rnn, "context_projection") else None
        hidden = self.belief_proj.out_features
        self.hidden = hidden
        self.with_action = with_action

        # Per-step projections of the recurrent inputs: [h, z] (and a) -> block-diagonal matmul.
        projections = [rnn.belief_projection, rnn.state_projection] + ([rnn.action_projection] if with_action else [])
        fused, norms = [p[0] for p in projections], [p[1] for p in projections]
        self.proj_weight = torch.block_diag(*[linear.weight.t() for linear in fused])
        self.proj_bias = torch.cat([linear.bias for linear in fused])
        self.proj_norm = torch.stack([norm.weight for norm in norms])
        self.proj_eps = norms[0].eps
        if any(norm.eps != self.proj_eps for norm in norms):
            raise ValueError(f"the fused projections need one RMSNorm eps, got {[norm.eps for norm in norms]}")

        # First dynamics layer: block k reads [h_k, b, s, a(, c)] with b, s, a, c shared by all blocks.
        layers = list(rnn.hidden_layers)
        first = layers[0].weight  # (blocks, block + projections * hidden, block)
        recurrent_rows = (len(fused)) * hidden
        self.layer0_weight = torch.cat(
            [torch.block_diag(*first[:, :block].unbind(0)), _block_columns(first[:, block : block + recurrent_rows])]
        )
        self.layer0_bias = layers[0].bias
        self.layer0_inputs = _block_columns(first[:, block + recurrent_rows :])  # rows of the precomputed inputs
        self.layer0_norm = layers[1]
        self.more_layers = [
            (torch.block_diag(*layers[i].weight.unbind(0)), layers[i].bias, layers[i + 1])
            for i in range(3, len(layers), 3)
        ]

        # Gates: block-diagonal, columns reordered to [reset | candidate | update], update bias folded in.
        gates = rnn.gates.weight.reshape(nb, block, 3, block)
        self.gate_weight = torch.cat([torch.block_diag(*gates[:, :, j].unbind(0)) for j in range(3)], 1)
        bias = rnn.gates.bias.reshape(nb, 3, block).transpose(0, 1).reshape(3, deter)
        self.gate_bias = torch.cat([bias[0], bias[1], bias[2] + _UPDATE_BIAS])

        self.prior_spec = _mlp_spec(prior.rnn_to_prior_projector)
        self._prior_plan = None  # PriorStep's layers, built on the first prior_step
        if posterior is not None:
            self.post_spec = _mlp_spec(posterior.obs_rnn_to_post_projector)
            first_post = self.post_spec[0][0]
            self.post_belief_weight = first_post.weight[:, :deter]
            self.post_embed_weight = first_post.weight[:, deter:]

    def _shared_inputs(self, action: torch.Tensor | None, context: torch.Tensor | None) -> torch.Tensor:
        """The first dynamics layer's share of the non-recurrent inputs, plus its bias: ``[..., deter]``."""
        features = []
        if not self.with_action:
            action = action / action.detach().abs().clamp_min(1)
            features.append(_mlp(action, self.action_spec))
        if self.context_spec is not None:
            features.append(_mlp(context.detach().to(self.layer0_bias.dtype), self.context_spec))
        if not features:
            return self.layer0_bias
        return torch.addmm(self.layer0_bias, torch.cat(features, -1).flatten(0, -2), self.layer0_inputs).unflatten(
            0, features[0].shape[:-1]
        )

    def _belief(self, state, belief, shared, action=None):
        """One recurrence step ``h' = f(h, z[, a], ·)``, ``shared`` from :meth:`_shared_inputs`."""
        inputs = [belief, state] if action is None else [belief, state, action]
        proj = torch.addmm(self.proj_bias, torch.cat(inputs, -1), self.proj_weight)
        proj = F.rms_norm(proj.unflatten(-1, (len(inputs), self.hidden)), (self.hidden,), eps=self.proj_eps)
        proj = F.silu(proj * self.proj_norm).flatten(-2)
        hidden = torch.addmm(shared, torch.cat([belief, proj], -1), self.layer0_weight)
        hidden = _norm_act(hidden, self.layer0_norm, True)
        for weight, bias, norm in self.more_layers:
            hidden = _norm_act(torch.addmm(bias, hidden, weight), norm, True)
        reset, candidate, update = torch.addmm(self.gate_bias, hidden, self.gate_weight).chunk(3, -1)
        candidate = torch.tanh(torch.sigmoid(reset) * candidate)
        return torch.lerp(belief, candidate, torch.sigmoid(update))

    def prior_step(self, state, belief, action, context=None, *, shared=None, hard=True):
        """``(prior_logits, z', h')`` as the prior module's forward (its straight-through draw included).

        Needs ``with_action=True``; pass ``shared=self.shared(context)`` to reuse the context's projection.
        Runs as one :class:`~torchrl_dali.modules.fused_rssm_function.PriorStep` node with a hand-written
        backward (same values, gradients and draws), except under ``torch.compile`` tracing, which gets
        :meth:`prior_step_autograd`. ``hard=False`` samples the probabilities (for gradcheck; Function only).
        """
        if not self.with_action:
            raise ValueError("FusedRSSM.prior_step needs FusedRSSM(prior, with_action=True), got with_action=False")
        if torch.compiler.is_compiling():
            return self.prior_step_autograd(state, belief, action, context, shared=shared)
        if not action.is_floating_point():
            action = action.to(belief.dtype)
        if shared is None:
            shared = self.shared(context)
        batch = belief.shape[:-1]
        if len(batch) != 1:
            state, belief, action = (v.reshape(-1, v.shape[-1]) for v in (state, belief, action))
            if shared.ndim > 1:
                shared = shared.reshape(-1, shared.shape[-1])
        # The prior module's draw (after the recurrence, which draws nothing: the same stream).
        uniform = torch.rand((*batch, self.stoch), device=belief.device).to(belief.dtype)
        if len(batch) != 1:
            uniform = uniform.reshape(-1, self.stoch)
        plan = self._prior_plan
        if plan is None or plan.spec.hard != hard:
            plan = self._prior_plan = PriorPlan(self._prior_spec(hard), self._prior_weights())
        logits, state, belief = PriorStep.apply(plan, state, belief, action, shared, uniform, *plan.weights)
        if len(batch) != 1:
            logits, state, belief = (v.reshape(*batch, *v.shape[1:]) for v in (logits, state, belief))
        return logits, state, belief

    def prior_step_autograd(self, state, belief, action, context=None, *, shared=None):
        """:meth:`prior_step` as autograd operators (the compiled path; the reference of the Function's tests)."""
        if not action.is_floating_point():
            action = action.to(belief.dtype)
        action = action / action.detach().abs().clamp_min(1)
        if shared is None:
            shared = self.shared(context)
        belief = self._belief(state, belief, shared, action)
        logits = _mlp(belief, self.prior_spec).unflatten(-1, (self.stoch, self.classes))
        uniform = torch.rand(logits.shape[:-1], device=logits.device)
        return logits, _sample(logits, self.prior.unimix, uniform).flatten(-2), belief

    def _spec(self, head: list, unimix: float, hard: bool) -> RSSMSpec:
        """The :class:`RSSMSpec` of the recurrence with ``head`` (an :func:`_mlp_spec`) sampling ``z``."""
        return RSSMSpec(
            stoch=self.stoch,
            classes=self.classes,
            groups=self.proj_norm.shape[0],
            hidden=self.hidden,
            proj_eps=self.proj_eps,
            dyn_eps=(self.layer0_norm.eps, *(norm.eps for _, _, norm in self.more_layers)),
            head=tuple((norm is not None, norm.eps if norm is not None else 0.0, act) for _, norm, act in head),
            unimix=unimix,
            hard=hard,
        )

    def _prior_spec(self, hard: bool = True) -> RSSMSpec:
        return self._spec(self.prior_spec, self.prior.unimix, hard)

    def _rollout_spec(self, hard: bool = True) -> RSSMSpec:
        return self._spec(self.post_spec, self.posterior.unimix, hard)

    def _recurrent_weights(self) -> list[torch.Tensor]:
        """The projection, dynamics and gate weights of the Functions, matrices as ``(in, out)``."""
        weights = [self.proj_weight, self.proj_bias, self.proj_norm, self.layer0_weight, self.layer0_norm.weight]
        for weight, bias, norm in self.more_layers:
            weights += [weight, bias, norm.weight]
        return weights + [self.gate_weight, self.gate_bias]

    def _prior_weights(self) -> list[torch.Tensor]:
        """The flat weights of :class:`PriorStep` (views: autograd maps back)."""
        weights = self._recurrent_weights()
        for linear, norm, _ in self.prior_spec:
            weights += [linear.weight.t(), linear.bias]
            if norm is not None:
                weights.append(norm.weight)
        return weights

    def shared(self, context: torch.Tensor | None = None) -> torch.Tensor:
        """The per-call constant input of :meth:`prior_step` (the fixed context's projection, or the bias)."""
        return self._shared_inputs(None, context)

    def posterior_step(self, state, belief, keep, shared, post_embed, draw):
        """One filtering step: ``(masked z, masked h, posterior logits, h', z')``.

        ``keep`` is ``1 - reset``; ``shared`` and ``post_embed`` are the step's
        precomputed inputs of the first dynamics and posterior layers; ``draw``
        the posterior sample's uniforms. A pure function of its tensors (and
        of this object's weights): :meth:`rollout` can run it compiled.
        """
        state = state * keep
        belief = belief * keep
        next_belief = self._belief(state, belief, shared)
        first = torch.addmm(post_embed, next_belief, self.post_belief_weight.t())
        logits = _mlp(None, self.post_spec, first=first).unflatten(-1, (self.stoch, self.classes))
        next_state = _sample(logits, self.posterior.unimix, draw).flatten(-2)
        return state, belief, logits, next_belief, next_state

    def rollout(self, state, belief, action, embedding, reset, context, uniforms, step_fn=None, *, hard=True):
        """Posterior filtering over ``T`` steps: the seven tensors of :class:`~torchrl.modules.RSSMRolloutV3`'s loop.

        Args:
            state, belief: ``[*B, stoch * classes]``, ``[*B, deter]`` (before step 0).
            action, embedding: ``[*B, T, ·]``; reset: ``[*B, T, 1]`` (bool).
            context: ``[*B, T, ·]`` for a context prior, else None.
            uniforms: ``[T, 2, *B, stoch]`` (TorchRL's layout: ``[t, 1]`` draws the posterior sample).
            step_fn: :meth:`posterior_step` or a compiled version of it (called as ``step_fn(self, ...)``):
                an autograd loop over the steps. None (default) runs the rollout as one
                :class:`~torchrl_dali.modules.fused_rssm_function.PosteriorRollout` node with a
                hand-written backward (same values and gradients, far less overhead), except under
                ``torch.compile`` tracing, which gets the autograd loop.
            hard: the straight-through one-hot sample (False: its probabilities, for gradcheck; Function path only).

        Returns:
            ``(states, beliefs, actions, prior_logits, posterior_logits, next_states, next_beliefs)``:
            the reset-masked inputs of each step, the logits ``[*B, T, stoch, classes]`` and the outputs.
        """
        batch, time = action.shape[:-2], action.shape[-2]
        flat = lambda value: value.reshape(-1, *value.shape[len(batch) :])  # noqa: E731
        state, belief = flat(state), flat(belief)
        reset = flat(reset)
        masked_action = torch.where(reset, 0, flat(action))
        if not masked_action.is_floating_point():
            masked_action = masked_action.to(belief.dtype)
        shared = self._shared_inputs(masked_action, None if context is None else flat(context))
        if shared.ndim < 3:
            shared = shared.expand(belief.shape[0], time, -1)
        post_embed = F.linear(flat(embedding), self.post_embed_weight, self.post_spec[0][0].bias)
        # x * keep is torch.where(reset, 0, x), gradient included (up to the sign of zero), in one cheap op.
        keep = (~reset).to(belief.dtype)
        shared, post_embed, keep = (v.transpose(0, 1) for v in (shared, post_embed, keep))
        draws = uniforms[:, 1].reshape(time, -1, self.stoch)
        if step_fn is None and not torch.compiler.is_compiling():
            outputs = PosteriorRollout.apply(
                self._rollout_spec(hard), state, belief, keep, shared, post_embed, draws, *self._rollout_weights()
            )
            states, beliefs, post_logits, next_beliefs, next_states = (v.transpose(0, 1) for v in outputs)
            post_logits = post_logits.unflatten(-1, (self.stoch, self.classes))
            return self._rollout_outputs(batch, states, beliefs, masked_action, post_logits, next_states, next_beliefs)
        shared, post, keeps, draws = (v.unbind(0) for v in (shared, post_embed, keep, draws))
        states, beliefs, post_logits, next_states, next_beliefs = [], [], [], [], []
        step = step_fn or FusedRSSM.posterior_step
        for t in range(time):
            state, belief_in, logits, belief, next_state = step(
                self, state, belief, keeps[t], shared[t], post[t], draws[t]
            )
            states.append(state)
            beliefs.append(belief_in)
            post_logits.append(logits)
            next_beliefs.append(belief)
            state = next_state
            next_states.append(state)
        states, beliefs, post_logits, next_states, next_beliefs = (
            torch.stack(bucket, 1) for bucket in (states, beliefs, post_logits, next_states, next_beliefs)
        )
        return self._rollout_outputs(batch, states, beliefs, masked_action, post_logits, next_states, next_beliefs)

    def _rollout_outputs(self, batch, states, beliefs, masked_action, post_logits, next_states, next_beliefs):
        # The prior logits do not feed the recurrence: one batched prior head for all steps.
        prior_logits = _mlp(next_beliefs, self.prior_spec).unflatten(-1, (self.stoch, self.classes))
        unflat = lambda value: value.reshape(*batch, *value.shape[1:])  # noqa: E731
        return tuple(
            unflat(v) for v in (states, beliefs, masked_action, prior_logits, post_logits, next_states, next_beliefs)
        )

    def _rollout_weights(self) -> list[torch.Tensor]:
        """The flat weights of :class:`PosteriorRollout`, matrices as ``(in, out)`` (views: autograd maps back)."""
        weights = self._recurrent_weights()
        for index, (linear, norm, _) in enumerate(self.post_spec):
            weights += [self.post_belief_weight.t()] if index == 0 else [linear.weight.t(), linear.bias]
            if norm is not None:
                weights.append(norm.weight)
        return weights


class FusedRSSMRolloutV3(RSSMRolloutV3):
    """:class:`~torchrl.modules.RSSMRolloutV3` whose tensor path runs :class:`FusedRSSM` (same results, faster).

    Set ``lean = False`` for TorchRL's own loop; it is used anyway for modules
    :meth:`FusedRSSM.supports` rejects. ``compile_rollout("step")`` compiles
    both steps, TorchRL's and :meth:`FusedRSSM.posterior_step` (a small graph:
    about 20 s on a 2-core CPU), and the ``lean`` flag picks which one runs.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from tensordict.nn import TensorDictModule
        >>> from torchrl.modules import RSSMPosteriorV3, RSSMPriorV3
        >>> prior = TensorDictModule(
        ...     RSSMPriorV3(action_shape=(1,), hidden_dim=8, rnn_hidden_dim=8, num_categoricals=2, num_classes=2,
        ...                 action_dim=1, recurrent_model="block_gru", num_blocks=2),
        ...     in_keys=["state", "belief", "action"],
        ...     out_keys=[("next", "prior_logits"), ("next", "state"), ("next", "belief")])
        >>> posterior = TensorDictModule(
        ...     RSSMPosteriorV3(hidden_dim=8, num_categoricals=2, num_classes=2, rnn_hidden_dim=8, obs_embed_dim=3,
        ...                     use_rms_norm=True),
        ...     in_keys=[("next", "belief"), ("next", "encoded_latents")],
        ...     out_keys=[("next", "posterior_logits"), ("next", "state")])
        >>> rollout = FusedRSSMRolloutV3(prior, posterior)
        >>> td = TensorDict({"state": torch.zeros(2, 5, 4), "belief": torch.zeros(2, 5, 8),
        ...                  "action": torch.randn(2, 5, 1), "next": {"encoded_latents": torch.randn(2, 5, 3)}}, [2, 5])
        >>> _ = torch.manual_seed(0); lean = rollout(td)
        >>> rollout.lean = False
        >>> _ = torch.manual_seed(0); reference = rollout(td)
        >>> torch.testing.assert_close(lean["next", "posterior_logits"], reference["next", "posterior_logits"])
    """

    lean: bool = True
    _lean_step_fn = None

    def uses_lean_path(self) -> bool:
        """Whether the next tensor-path call runs :class:`FusedRSSM`."""
        return (
            self.lean
            and self._fast_path
            # A step compiled by TorchRL's compile_rollout alone is the reference step: run it.
            and (self._step_fn is None or self._lean_step_fn is not None)
            and FusedRSSM.supports(self.rssm_prior.module, self.rssm_posterior.module)
        )

    def compile_rollout(self, scope="step", *, compile: bool = True, **kwargs) -> None:
        """TorchRL's :meth:`~torchrl.modules.RSSMRolloutV3.compile_rollout`; ``"step"`` also compiles
        :meth:`FusedRSSM.posterior_step` (``dynamic=False`` by default), which the lean path then runs."""
        super().compile_rollout(scope, compile=compile, **kwargs)
        self._lean_step_fn = None
        if scope == "step":
            kwargs = {k: v for k, v in kwargs.items() if k != "unroll"}
            kwargs.setdefault("dynamic", False)
            step = FusedRSSM.posterior_step
            self._lean_step_fn = torch.compile(step, **kwargs) if compile else step

    def _lean_loop(self, state, belief, action, embedding, reset, context, uniforms):
        fused = FusedRSSM(self.rssm_prior.module, self.rssm_posterior.module)
        return fused.rollout(state, belief, action, embedding, reset, context, uniforms, step_fn=self._lean_step_fn)

    def _loop(self, state, belief, action, embedding, reset):
        if not self.uses_lean_path():
            return super()._loop(state, belief, action, embedding, reset)
        prior = self.rssm_prior.module
        uniforms = torch.rand(action.shape[-2], 2, *action.shape[:-2], prior.num_categoricals, device=action.device)
        return self._lean_loop(state, belief, action, embedding, reset, None, uniforms)

    def __getstate__(self) -> dict:
        state = super().__getstate__()
        state["_lean_step_fn"] = None  # a compiled callable does not pickle: the copy starts eager
        return state
