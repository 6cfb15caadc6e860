"""The posterior rollout and the prior step of :class:`~torchrl_dali.modules.fused_rssm.FusedRSSM` as autograd nodes.

At the tiny preset a posterior step is a few dozen tiny matmuls and
elementwise operators, and autograd's bookkeeping (one node per operator,
saved tensors, the graph walk) costs more than the arithmetic.
:class:`PosteriorRollout` runs the ``T`` steps without autograd and
backpropagates them by hand in one reverse loop:

- fused elementwise derivatives (RMSNorm, SiLU, the GRU's sigmoid / tanh /
  lerp, softmax with the unimix mixture), with the straight-through sample's
  gradient taken as the gradient of its probabilities (as TorchRL's
  ``probs + (one_hot - probs).detach()``);
- the weight, bias and norm-scale gradients summed over all steps after the
  loop, one matmul (or reduction) per tensor, from the stacked per-step
  inputs and output gradients.

The weights come in as the re-laid-out tensors :class:`FusedRSSM` builds
differentiably from the module parameters, so autograd maps their gradients
back to the parameters. ``hard=False`` replaces the sample by its
probabilities (a smooth function whose exact derivative the backward
computes): that is what ``torch.autograd.gradcheck`` can check.

:class:`PriorStep` is one imagined step (recurrence, prior head,
straight-through sample) as one node, from the same pieces. In imagination
the prior's parameters are held out (``requires_grad=False``): its backward
then computes the gradients of the state, belief, action (and ``shared``)
only; the weight gradients are computed only when a weight requires grad.
"""

from __future__ import annotations

import functools
from typing import NamedTuple

import torch
import torch.nn.functional as F

__all__ = ["PosteriorRollout", "PriorPlan", "PriorStep", "RSSMSpec"]


class RSSMSpec(NamedTuple):
    """The static layout of the weights :class:`PosteriorRollout` and :class:`PriorStep` receive.

    Attributes:
        stoch, classes: the categorical latent.
        groups, hidden: the input projections (``[h, z]``, or ``[h, z, a]`` for a prior step: groups of ``hidden``).
        proj_eps: their RMSNorm eps.
        dyn_eps: the eps of each dynamics layer's RMSNorm.
        head: ``(has_norm, eps, silu)`` of each layer of the head that samples ``z`` (the posterior's, or the
            prior's for a prior step; the last one gives the logits).
        unimix: the uniform mixture of the sample.
        hard: draw the straight-through one-hot sample (False: use the probabilities, for gradcheck).
    """

    stoch: int
    classes: int
    groups: int
    hidden: int
    proj_eps: float
    dyn_eps: tuple
    head: tuple
    unimix: float
    hard: bool = True


@functools.lru_cache(maxsize=64)
def _norm_constants(groups: int, width: int, eps: float, dtype: torch.dtype, device: torch.device):
    """The eps vector and the block-diagonal mean matrix of :class:`_Norm` (cached: a prior step builds them often)."""
    ones = torch.full((width, 1), 1 / width, dtype=dtype, device=device)
    return torch.full((groups,), eps, dtype=dtype, device=device), torch.block_diag(*[ones] * groups)


class _Norm:
    """RMSNorm over ``groups`` equal slices of the last dim, the mean of squares as one matmul."""

    def __init__(self, groups: int, width: int, eps: float, like: torch.Tensor):
        self.groups, self.width = groups, width
        self.eps, self.mean = _norm_constants(groups, width, eps, like.dtype, like.device)

    def inverse(self, value: torch.Tensor) -> torch.Tensor:
        """``1 / rms`` of each slice, ``[N, groups]``."""
        return torch.addmm(self.eps, value * value, self.mean).rsqrt_()

    def apply(self, value: torch.Tensor, inv: torch.Tensor, scale: torch.Tensor) -> torch.Tensor:
        if self.groups == 1:
            return value * inv * scale
        n = value.shape[0]
        return (value.view(n, self.groups, self.width) * inv.unsqueeze(-1) * scale).view(n, -1)


_silu_backward = torch.ops.aten.silu_backward.default
_sigmoid_backward = torch.ops.aten.sigmoid_backward.default  # (grad, sigmoid's output)
_tanh_backward = torch.ops.aten.tanh_backward.default  # (grad, tanh's output)


def _silu_derivative(value: torch.Tensor) -> torch.Tensor:
    sig = torch.sigmoid(value)
    return sig * (1 + value * (1 - sig))


class _Layer:
    """One ``Linear [-> RMSNorm] [-> SiLU]`` layer, matrix ``(in, out)``; ``bias`` None: a per-step bias."""

    def __init__(self, weight, bias, scale, norm: _Norm | None, act: bool):
        self.weight, self.weight_t, self.bias = weight, weight.t(), bias
        self.scale, self.norm, self.act = scale, norm, act

    def forward(self, value: torch.Tensor, bias: torch.Tensor | None = None):
        """``(output, saved)`` with ``saved = (input, pre-activation, inverse rms)``."""
        y = torch.addmm(self.bias if bias is None else bias, value, self.weight)
        inv = out = None
        if self.norm is not None:
            inv = self.norm.inverse(y)
            out = self.norm.apply(y, inv, self.scale)
        out = y if out is None else out
        return (F.silu(out) if self.act else out), (value, y, inv)

    def local(self, saved: list) -> dict:
        """The backward's per-step factors, computed for all ``T`` steps at once: ``[T, N, groups, width]``."""
        ys = torch.stack([y for _, y, _ in saved])
        if self.norm is None:
            return {"act": _silu_derivative(ys).unbind(0)} if self.act else {}
        t, n = ys.shape[:2]
        g, w = self.norm.groups, self.norm.width
        inv = torch.stack([inv for _, _, inv in saved]).unsqueeze(-1)
        normed = ys.view(t, n, g, w) * inv
        scale = self.scale.view(-1, w)
        act = _silu_derivative(normed * scale) if self.act else None
        slope = scale if act is None else act * scale
        return {
            "normed": normed,
            "act": act,
            # Per-step views (unbound once: indexing a stacked tensor per step costs an op each time).
            "direct": (slope * inv).view(t, n, -1).unbind(0),
            "dot": (slope * normed / w).unbind(0),
            "back": (normed * inv).unbind(0),
        }

    def backward(self, grad: torch.Tensor, factors: dict, t: int) -> torch.Tensor:
        """The gradient of the pre-activation at step ``t`` from the gradient of the output."""
        if self.norm is None:
            return grad * factors["act"][t] if self.act else grad
        n = grad.shape[0]
        g, w = self.norm.groups, self.norm.width
        dot = (grad.view(n, g, w) * factors["dot"][t]).sum(-1, keepdim=True)
        return torch.addcmul((grad * factors["direct"][t]).view(n, g, w), factors["back"][t], dot, value=-1).view(n, -1)

    def grads(self, saved: list, g_out: list, g_pre: list, factors: dict) -> tuple[list, torch.Tensor]:
        """``([weight, (bias), (scale)] gradients summed over the steps, per-step bias gradient [T, N, out])``."""
        g_pre = torch.stack(g_pre)
        flat = g_pre.flatten(0, 1)
        grads = [torch.mm(torch.stack([x for x, _, _ in saved]).flatten(0, 1).t(), flat)]
        if self.bias is not None:
            grads.append(flat.sum(0))
        if self.norm is not None:
            g = torch.stack(g_out).view(factors["normed"].shape)
            if factors["act"] is not None:
                g = g * factors["act"]
            grads.append((g * factors["normed"]).sum((0, 1)).view(self.scale.shape))
        return grads, g_pre

    # One step (PriorStep): the forward keeps the normalized and pre-SiLU values, the backward uses fused kernels.

    def forward_step(self, value: torch.Tensor, bias: torch.Tensor | None = None):
        """``(output, saved)`` with ``saved = (input, normalized [N, (groups,) width], pre-SiLU [N, out], 1 / rms)``."""
        y = torch.addmm(self.bias if bias is None else bias, value, self.weight)
        u = inv = None
        v = y
        if self.norm is not None:
            inv = self.norm.inverse(y)
            if self.norm.groups == 1:
                u = y * inv
                v = u * self.scale
            else:
                inv = inv.unsqueeze(-1)
                u = y.view(y.shape[0], self.norm.groups, self.norm.width) * inv
                v = (u * self.scale).view(y.shape)
        return (F.silu(v) if self.act else v), (value, u, v, inv)

    def backward_step(self, grad: torch.Tensor, saved: tuple) -> tuple[torch.Tensor, torch.Tensor]:
        """``(gradient of the pre-activation, gradient of the pre-SiLU value)`` from the output's gradient."""
        _, u, v, inv = saved
        g_v = _silu_backward(grad, v) if self.act else grad
        if self.norm is None:
            return g_v, g_v
        g_u = (g_v if self.norm.groups == 1 else g_v.view(u.shape)) * self.scale
        dot = (g_u * u).mean(-1, keepdim=True)
        return (torch.addcmul(g_u, u, dot, value=-1) * inv).view(grad.shape), g_v

    def grads_step(self, saved: tuple, g_pre: torch.Tensor, g_v: torch.Tensor, x: torch.Tensor | None = None) -> list:
        """``[weight, (bias), (scale)]`` gradients of one step (``x``: the input, if not saved)."""
        x = saved[0] if x is None else x
        grads = [torch.mm(x.t(), g_pre)]
        if self.bias is not None:
            grads.append(g_pre.sum(0))
        if self.norm is not None:
            u = saved[1]
            grads.append((g_v.view(u.shape) * u).sum(0).view(self.scale.shape))
        return grads


def _unpack(spec, weights, like: torch.Tensor, head_layers: tuple, head_first_bias: bool):
    """The flat weights as layers: ``proj, dynamics layers, (gate weight, gate bias), head layers``.

    The head is the posterior (its first bias comes per step) or the prior head (own biases).
    """
    weights = iter(weights)

    def layer(bias: bool, norm: bool, eps: float, act: bool, groups: int = 1):
        weight = next(weights)
        b = next(weights) if bias else None
        scale = next(weights) if norm else None
        width = weight.shape[1] // groups
        return _Layer(weight, b, scale, _Norm(groups, width, eps, like) if norm else None, act)

    proj = layer(True, True, spec.proj_eps, True, spec.groups)
    dyn = [layer(i > 0, True, eps, True) for i, eps in enumerate(spec.dyn_eps)]
    gates = (next(weights), next(weights))
    head = [layer(head_first_bias or j > 0, norm, eps, act) for j, (norm, eps, act) in enumerate(head_layers)]
    return proj, dyn, gates, head


def _gru(gate_in, belief, wg, bg):
    """The block GRU's output ``h' = lerp(h, tanh(sigmoid(r) * c), sigmoid(u))`` and what its backward needs."""
    reset, candidate, update = torch.addmm(bg, gate_in, wg).chunk(3, -1)
    reset = torch.sigmoid(reset)
    cand = torch.tanh(reset * candidate)
    update = torch.sigmoid(update)
    return torch.lerp(belief, cand, update), (gate_in, belief, reset, candidate, cand, update)


def _gru_factors(h, reset, candidate, cand, update):
    """``(d gates / d h' [..., N, 3, deter], d h' / d h [..., N, deter])`` from :func:`_gru`'s record."""
    j_cand = update * (1 - cand * cand)
    jacobian = torch.stack(
        [j_cand * candidate * reset * (1 - reset), j_cand * reset, (cand - h) * update * (1 - update)], -2
    )
    return jacobian, 1 - update


@functools.lru_cache(maxsize=64)
def _sampler(stoch: int, classes: int, unimix: float, hard: bool, dtype: torch.dtype, device: torch.device):
    return _Sampler(stoch, classes, unimix, hard, torch.empty(0, dtype=dtype, device=device))


class _Sampler:
    """Softmax (by hand: the kernel is slow on short rows), the unimix mixture and TorchRL's straight-through draw."""

    def __init__(self, stoch: int, classes: int, unimix: float, hard: bool, like: torch.Tensor):
        self.stoch, self.classes, self.unimix, self.hard = stoch, classes, unimix, hard
        self.mix = torch.tensor(1 - unimix, dtype=like.dtype, device=like.device)
        self.floor = torch.tensor(unimix / classes, dtype=like.dtype, device=like.device)
        self.arange = torch.arange(classes, device=like.device)

    def draw(self, logits: torch.Tensor, uniform: torch.Tensor):
        """``(sample, (exp, total))`` from logits ``[N, stoch, classes]`` and uniforms ``[N, stoch, 1]``."""
        exp = (logits - logits.amax(-1, keepdim=True)).exp_()
        total = exp.sum(-1, keepdim=True)
        mixed = torch.addcmul(self.floor, exp, torch.div(self.mix, total)) if self.unimix else exp / total
        if not self.hard:
            return mixed, (exp, total)
        # Left insertion index in the cdf's first classes - 1 entries: TorchRL's count clamped to classes - 1.
        index = torch.searchsorted(mixed[..., :-1].cumsum(-1), uniform)
        # probs + (one_hot - probs) is exactly one_hot (0 or 1 in floating point).
        return (index == self.arange).to(mixed.dtype), (exp, total)

    def factors(self, exp: torch.Tensor, total: torch.Tensor):
        """``(probabilities, d mixed / d probabilities)``: the softmax backward's factors."""
        probs = exp / total
        return probs, probs * (1 - self.unimix)

    @staticmethod
    def backward(g_z: torch.Tensor, probs: torch.Tensor, slope: torch.Tensor) -> torch.Tensor:
        """Straight-through: d z / d logits is d mixed / d logits. ``g_z`` ``[N, stoch, classes]``."""
        return slope * (g_z - (g_z * probs).sum(-1, keepdim=True))


class PosteriorRollout(torch.autograd.Function):
    """``T`` posterior filtering steps of a block-GRU RSSM with a hand-written backward.

    ``forward(spec, state, belief, keep, shared, post_embed, draws, *weights)``
    with ``keep`` ``[T, N, 1]`` (``1 - reset``), ``shared`` ``[T, N, deter]``
    (the first dynamics layer's precomputed inputs and bias), ``post_embed``
    ``[T, N, ·]`` (the embedding's share of the first posterior layer, bias
    included), ``draws`` ``[T, N, stoch]`` and the weights in
    :func:`_unpack`'s order (matrices ``(in, out)``). Returns the stacked
    ``(masked states, masked beliefs, posterior logits, next beliefs, next
    states)``, each ``[T, N, ·]``. Not differentiable twice.
    """

    @staticmethod
    def forward(ctx, spec, state, belief, keep, shared, post_embed, draws, *weights):
        proj, dyn, (wg, bg), post = _unpack(spec, weights, belief, spec.head, False)
        n = belief.shape[0]
        time = keep.shape[0]
        # Steps with no reset in the batch skip the mask (x * 1 is x). Off the CPU every step is masked:
        # reading the flags would wait for the device (and break CUDA-graph capture); the values are the same.
        resets = (keep == 0).flatten(1).any(1).tolist() if keep.device.type == "cpu" else [True] * time
        keeps, shareds, embeds = keep.unbind(0), shared.unbind(0), post_embed.unbind(0)
        uniforms = draws.unsqueeze(-1).unbind(0)
        sampler = _Sampler(spec.stoch, spec.classes, spec.unimix, spec.hard, belief)
        saved = {"proj": [], "dyn": [[] for _ in dyn], "post": [[] for _ in post], "gru": [], "sample": []}
        masked_s, masked_h, logits_all, next_h, next_z = [], [], [], [], []
        for t in range(time):
            if resets[t]:
                state, belief = state * keeps[t], belief * keeps[t]
            value, record = proj.forward(torch.cat([belief, state], -1))
            saved["proj"].append(record)
            value = torch.cat([belief, value], -1)
            for i, layer in enumerate(dyn):
                value, record = layer.forward(value, shareds[t] if i == 0 else None)
                saved["dyn"][i].append(record)
            h_next, record = _gru(value, belief, wg, bg)
            saved["gru"].append(record)
            value = h_next
            for j, layer in enumerate(post):
                value, record = layer.forward(value, embeds[t] if j == 0 else None)
                saved["post"][j].append(record)
            z, record = sampler.draw(value.view(n, spec.stoch, spec.classes), uniforms[t])
            saved["sample"].append(record)
            masked_s.append(state)
            masked_h.append(belief)
            logits_all.append(value)
            next_h.append(h_next)
            state, belief = z.view(n, -1), h_next
            next_z.append(state)
        ctx.saved = (resets, keeps, saved, sampler)
        ctx.spec = spec
        ctx.set_materialize_grads(False)
        ctx.save_for_backward(*weights)
        return tuple(torch.stack(v) for v in (masked_s, masked_h, logits_all, next_h, next_z))

    @staticmethod
    @torch.autograd.function.once_differentiable
    def backward(ctx, g_states, g_beliefs, g_logits, g_next_beliefs, g_next_states):
        spec = ctx.spec
        resets, keeps, saved, sampler = ctx.saved
        like = saved["gru"][0][1]  # a belief: [N, deter]
        n, deter = like.shape
        time = len(keeps)
        proj, dyn, (wg, _), post = _unpack(spec, ctx.saved_tensors, like, spec.head, False)

        # Local derivatives of all steps at once.
        probs, mixed_slope = sampler.factors(*(torch.stack(v) for v in zip(*saved["sample"], strict=True)))
        probs, mixed_slope = probs.unbind(0), mixed_slope.unbind(0)  # [N, stoch, classes] per step
        gru = [torch.stack(v) for v in zip(*saved["gru"], strict=True)]
        gate_in = gru[0]
        jacobian, keep_belief = (v.unbind(0) for v in _gru_factors(*gru[1:]))
        f_proj = proj.local(saved["proj"])
        f_dyn = [layer.local(saved["dyn"][i]) for i, layer in enumerate(dyn)]
        f_post = [layer.local(saved["post"][j]) for j, layer in enumerate(post)]

        g_out = {"proj": [], "dyn": [[] for _ in dyn], "post": [[] for _ in post]}
        g_pre = {"proj": [], "dyn": [[] for _ in dyn], "post": [[] for _ in post], "gate": []}
        wg_t = wg.t()
        carry_z = carry_h = None
        for t in reversed(range(time)):
            g_z = _add(g_next_states, t, carry_z, like)
            g_h = _add(g_next_beliefs, t, carry_h, like)
            g_value = sampler.backward(g_z.reshape(n, spec.stoch, -1), probs[t], mixed_slope[t]).view(n, -1)
            if g_logits is not None:
                g_value = g_value + g_logits[t]
            for j in reversed(range(len(post))):
                g_out["post"][j].append(g_value)
                g_value = post[j].backward(g_value, f_post[j], t)
                g_pre["post"][j].append(g_value)
                if j:
                    g_value = torch.mm(g_value, post[j].weight_t)
                else:
                    g_h = torch.addmm(g_h, g_value, post[j].weight_t)
            g_gate = (g_h.unsqueeze(1) * jacobian[t]).view(n, -1)
            g_pre["gate"].append(g_gate)
            g_belief = g_h * keep_belief[t]
            g_value = torch.mm(g_gate, wg_t)
            for i in reversed(range(len(dyn))):
                g_out["dyn"][i].append(g_value)
                g_value = dyn[i].backward(g_value, f_dyn[i], t)
                g_pre["dyn"][i].append(g_value)
                g_value = torch.mm(g_value, dyn[i].weight_t)
            g_belief = g_belief + g_value[:, :deter]
            g_value = g_value[:, deter:]
            g_out["proj"].append(g_value)
            g_value = proj.backward(g_value, f_proj, t)
            g_pre["proj"].append(g_value)
            g_x = torch.mm(g_value, proj.weight_t)
            carry_h = _add(g_beliefs, t, g_belief + g_x[:, :deter], like)
            carry_z = _add(g_states, t, g_x[:, deter:], like)
            if resets[t]:
                carry_h, carry_z = carry_h * keeps[t], carry_z * keeps[t]

        def forward_order(values):
            return values[::-1]

        grads, _ = proj.grads(saved["proj"], forward_order(g_out["proj"]), forward_order(g_pre["proj"]), f_proj)
        g_shared = None
        for i, layer in enumerate(dyn):
            layer_grads, g_y = layer.grads(
                saved["dyn"][i], forward_order(g_out["dyn"][i]), forward_order(g_pre["dyn"][i]), f_dyn[i]
            )
            grads += layer_grads
            if i == 0:
                g_shared = g_y
        g_gate = torch.stack(forward_order(g_pre["gate"])).flatten(0, 1)
        grads += [torch.mm(gate_in.flatten(0, 1).t(), g_gate), g_gate.sum(0)]
        g_embed = None
        for j, layer in enumerate(post):
            layer_grads, g_y = layer.grads(
                saved["post"][j], forward_order(g_out["post"][j]), forward_order(g_pre["post"][j]), f_post[j]
            )
            grads += layer_grads
            if j == 0:
                g_embed = g_y
        return (None, carry_z, carry_h, None, g_shared, g_embed, None, *grads)


class PriorPlan:
    """The layers of :class:`PriorStep` for one set of weights, built once for all the steps of an imagination."""

    def __init__(self, spec: RSSMSpec, weights):
        self.spec, self.weights = spec, tuple(weights)
        self.proj, self.dyn, self.gates, self.head = _unpack(spec, self.weights, self.weights[0], spec.head, True)
        self.gate_weight_t = self.gates[0].t()
        like = self.weights[0]
        self.sampler = _sampler(spec.stoch, spec.classes, spec.unimix, spec.hard, like.dtype, like.device)


class PriorStep(torch.autograd.Function):
    """One prior step of a block-GRU RSSM (recurrence, prior head, straight-through sample), hand-written backward.

    ``forward(plan, state, belief, action, shared, uniform, *weights)`` with
    ``plan`` a :class:`PriorPlan` of these ``weights`` (or their
    the :class:`RSSMSpec`: the plan is then built per call), ``state`` ``[N,
    stoch * classes]``, ``belief`` ``[N, deter]``, ``action`` ``[N, ·]``
    (squashed inside as the prior module does: ``a / max(|a|, 1)``),
    ``shared`` ``[deter]`` or ``[N, deter]`` (the first dynamics layer's
    precomputed inputs and bias), ``uniform`` ``[N, stoch]`` (the sample's
    draws) and the weights in :func:`_unpack`'s order with the prior head's
    layers (all with biases). Returns ``(logits [N, stoch, classes], z' [N,
    stoch * classes], h' [N, deter])``. The weight gradients are computed only
    when a weight requires grad (imagination holds the prior out: it
    backpropagates to the inputs only). Not differentiable twice.
    :meth:`~torchrl_dali.modules.fused_rssm.FusedRSSM.prior_step` builds the plan and calls it.

    Examples:
        >>> import torch
        >>> from torchrl.modules import RSSMPriorV3
        >>> from torchrl_dali.modules.fused_rssm import FusedRSSM
        >>> prior = RSSMPriorV3(action_shape=(1,), hidden_dim=8, rnn_hidden_dim=8, num_categoricals=2,
        ...                     num_classes=2, action_dim=1, recurrent_model="block_gru", num_blocks=2)
        >>> fused = FusedRSSM(prior.requires_grad_(False), with_action=True)  # held out, as in imagination
        >>> state, belief, action = torch.zeros(5, 4), torch.randn(5, 8), torch.randn(5, 1, requires_grad=True)
        >>> _ = torch.manual_seed(0); logits, z, h = fused.prior_step(state, belief, action)
        >>> type(h.grad_fn).__name__
        'PriorStepBackward'
        >>> _ = torch.manual_seed(0); reference = fused.prior_step_autograd(state, belief, action)
        >>> torch.equal(z, reference[1])  # the same draw
        True
        >>> torch.testing.assert_close(torch.autograd.grad(h.sum(), action),
        ...                            torch.autograd.grad(reference[2].sum(), action))
    """

    @staticmethod
    def forward(ctx, plan, state, belief, action, shared, uniform, *weights):
        if isinstance(plan, RSSMSpec):
            plan = PriorPlan(plan, weights)
        elif len(weights) != len(plan.weights) or any(a is not b for a, b in zip(weights, plan.weights, strict=True)):
            raise ValueError("PriorStep: the weights are not the ones its PriorPlan was built from")
        spec, proj, (wg, bg) = plan.spec, plan.proj, plan.gates
        n = belief.shape[0]
        scale = action.abs().clamp_min(1)
        value, r_proj = proj.forward_step(torch.cat([belief, state, action / scale], -1))
        value = torch.cat([belief, value], -1)
        r_dyn = []
        for i, layer in enumerate(plan.dyn):
            value, record = layer.forward_step(value, shared if i == 0 else None)
            r_dyn.append(record)
        h_next, r_gru = _gru(value, belief, wg, bg)
        value = h_next
        r_head = []
        for layer in plan.head:
            value, (x, u, v, inv) = layer.forward_step(value)
            # A plain linear's backward needs its input only (weight gradient), not its output (the logits).
            r_head.append((x, u, None if layer.norm is None and not layer.act else v, inv))
        logits = value.view(n, spec.stoch, spec.classes)
        z, r_sample = plan.sampler.draw(logits, uniform.unsqueeze(-1))
        ctx.set_materialize_grads(False)
        weight_grads = any(ctx.needs_input_grad[6:])
        # The head's input is the output h': kept through save_for_backward (an attribute would make a cycle).
        r_head[0] = (None, *r_head[0][1:])
        ctx.save_for_backward(*weights, *([h_next] if weight_grads else []))
        ctx.saved = (plan, r_proj, r_dyn, r_gru, r_head, r_sample, scale, weight_grads, shared.shape)
        return logits, z.view(n, -1), h_next

    @staticmethod
    @torch.autograd.function.once_differentiable
    def backward(ctx, g_logits, g_z, g_h):
        plan, r_proj, r_dyn, r_gru, r_head, r_sample, scale, weight_grads, shared_shape = ctx.saved
        saved = ctx.saved_tensors  # checks that no weight changed in place since the forward
        spec, proj, head, dyn = plan.spec, plan.proj, plan.head, plan.dyn
        gate_in, h, reset, candidate, cand, update = r_gru
        n, deter = h.shape

        # Straight-through sample: d z / d logits is d mixed / d logits = (1 - unimix) * softmax's.
        if g_z is not None:
            exp, total = r_sample
            probs = exp / total
            g_probs = g_z.view(probs.shape) * probs
            g_value = torch.addcmul(g_probs, probs, g_probs.sum(-1, keepdim=True), value=-1).view(n, -1)
            if spec.unimix:
                g_value = g_value * (1 - spec.unimix)
            if g_logits is not None:
                g_value = g_value + g_logits.reshape(n, -1)
        elif g_logits is not None:
            g_value = g_logits.reshape(n, -1)
        else:
            g_value = torch.zeros(n, spec.stoch * spec.classes, dtype=h.dtype, device=h.device)
        g_head = []
        for j in reversed(range(len(head))):
            layer = head[j]
            g_pre, g_v = layer.backward_step(g_value, r_head[j])
            g_head.append((g_pre, g_v))
            if j:
                g_value = torch.mm(g_pre, layer.weight_t)
            else:
                g_h = torch.mm(g_pre, layer.weight_t) if g_h is None else torch.addmm(g_h, g_pre, layer.weight_t)
        # GRU: h' = h + sigmoid(u) * (tanh(sigmoid(r) * c) - h).
        g_cand = g_h * update
        g_belief = g_h - g_cand
        g_tanh = _tanh_backward(g_cand, cand)
        g_gate = torch.cat(
            [
                _sigmoid_backward(g_tanh * candidate, reset),
                g_tanh * reset,
                _sigmoid_backward(g_h * (cand - h), update),
            ],
            -1,
        )
        g_value = torch.mm(g_gate, plan.gate_weight_t)
        g_dyn = []
        for i in reversed(range(len(dyn))):
            g_pre, g_v = dyn[i].backward_step(g_value, r_dyn[i])
            g_dyn.append((g_pre, g_v))
            g_value = torch.mm(g_pre, dyn[i].weight_t)
        g_proj_pre, g_proj_v = proj.backward_step(g_value[:, deter:], r_proj)
        g_x = torch.mm(g_proj_pre, proj.weight_t)
        g_belief = g_belief + g_value[:, :deter] + g_x[:, :deter]
        stoch = spec.stoch * spec.classes
        g_state = g_x[:, deter : deter + stoch] if ctx.needs_input_grad[1] else None
        g_action = g_x[:, deter + stoch :] / scale if ctx.needs_input_grad[3] else None
        g_shared = None
        if ctx.needs_input_grad[4]:
            g_shared = g_dyn[-1][0]
            if tuple(shared_shape) != tuple(g_shared.shape):
                g_shared = g_shared.sum_to_size(shared_shape)
        if not weight_grads:
            return (None, g_state, g_belief, g_action, g_shared, None, *[None] * (len(saved)))

        grads = proj.grads_step(r_proj, g_proj_pre, g_proj_v)
        for i, layer in enumerate(dyn):
            grads += layer.grads_step(r_dyn[i], *g_dyn[len(dyn) - 1 - i])
        grads += [torch.mm(gate_in.t(), g_gate), g_gate.sum(0)]
        for j, layer in enumerate(head):
            grads += layer.grads_step(r_head[j], *g_head[len(head) - 1 - j], x=saved[-1] if j == 0 else None)
        return (None, g_state, g_belief, g_action, g_shared, None, *grads)


def _add(grads: torch.Tensor | None, t: int, value: torch.Tensor | None, like: torch.Tensor) -> torch.Tensor:
    """``grads[t] + value`` where either may be missing (None: zero)."""
    if grads is None:
        return torch.zeros_like(like) if value is None else value
    return grads[t] if value is None else grads[t] + value
