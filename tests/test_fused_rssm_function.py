"""The hand-written backwards of the one-node posterior rollout (PosteriorRollout) and prior step (PriorStep)
are the derivatives of their forwards."""

import pytest
import torch

from torchrl_dali.modules.fused_rssm import FusedRSSM
from torchrl_dali.modules.fused_rssm_function import PosteriorRollout, PriorPlan, PriorStep
from torchrl_dali.modules.presets import get_preset
from torchrl_dali.modules.world_model import ContextWorldModel

pytestmark = pytest.mark.torch_compat

# Two dynamics and two posterior layers, two GRU blocks: every layer kind of the backward runs.
SIZE = get_preset("tiny", deter=6, hidden=4, stoch=2, classes=3, blocks=2, dyn_layers=2, posterior_layers=2)
T, N = 5, 3


def _fused(integration):
    torch.manual_seed(0)
    wm = ContextWorldModel((4,), 2, size=SIZE, integration=integration, context_dim=0 if integration == "none" else 2)
    wm.double()
    return FusedRSSM(wm.nets.prior, wm.nets.posterior)


def _inputs(fused):
    g = torch.Generator().manual_seed(1)
    keep = torch.ones(T, N, 1, dtype=torch.float64)
    keep[2, 1] = 0  # a reset mid-sequence
    weights = [w.detach().clone().requires_grad_() for w in fused._rollout_weights()]
    # Random norm scales and biases: a backward that mixed them up would not pass by symmetry.
    with torch.no_grad():
        for w in weights:
            w.add_(0.3 * torch.randn(w.shape, generator=g, dtype=w.dtype))
    return [
        torch.randn(N, SIZE.state_dim, generator=g, dtype=torch.float64).softmax(-1).requires_grad_(),
        torch.randn(N, SIZE.deter, generator=g, dtype=torch.float64).requires_grad_(),
        keep,
        torch.randn(T, N, SIZE.deter, generator=g, dtype=torch.float64).requires_grad_(),
        torch.randn(T, N, fused.post_embed_weight.shape[0], generator=g, dtype=torch.float64).requires_grad_(),
        torch.rand(T, N, SIZE.stoch, generator=g, dtype=torch.float64),
        *weights,
    ]


@pytest.mark.parametrize("integration", ["none", "deep"])
def test_backward_passes_gradcheck(integration):
    fused = _fused(integration)
    spec = fused._rollout_spec(hard=False)  # the sample's probabilities: a smooth function of everything
    inputs = _inputs(fused)
    assert torch.autograd.gradcheck(lambda *x: PosteriorRollout.apply(spec, *x), inputs, eps=1e-6, atol=1e-6)


def test_straight_through_backward_equals_the_autograd_loop():
    # With the one-hot draw, the backward must be TorchRL's straight-through gradient: compare with the
    # per-step autograd loop (FusedRSSM.posterior_step) on the same weights and draws, in float64.
    fused = _fused("deep")
    g = torch.Generator().manual_seed(3)
    state = torch.zeros(N, SIZE.state_dim, dtype=torch.float64, requires_grad=True)
    belief = torch.randn(N, SIZE.deter, generator=g, dtype=torch.float64, requires_grad=True)
    action = torch.randn(N, T, 2, generator=g, dtype=torch.float64, requires_grad=True)
    embedding = torch.randn(N, T, fused.post_embed_weight.shape[1], generator=g, dtype=torch.float64)
    embedding.requires_grad_()
    reset = torch.zeros(N, T, 1, dtype=torch.bool)
    reset[1, 2] = reset[0, 0] = True
    context = torch.randn(N, T, 2, generator=g, dtype=torch.float64)
    uniforms = torch.rand(T, 2, N, SIZE.stoch, generator=g, dtype=torch.float64)
    params = list(fused.prior.parameters()) + list(fused.posterior.parameters())
    leaves = [state, belief, action, embedding, *params]
    results = []
    for step_fn in (None, FusedRSSM.posterior_step):
        fused = FusedRSSM(fused.prior, fused.posterior)
        out = fused.rollout(state, belief, action, embedding, reset, context, uniforms, step_fn=step_fn)
        weights = torch.Generator().manual_seed(4)
        loss = sum((o * torch.randn(o.shape, generator=weights, dtype=o.dtype)).sum() for o in out)
        results.append((out, torch.autograd.grad(loss, leaves, allow_unused=True)))
    (out, grads), (ref_out, ref_grads) = results
    for a, b in zip(out, ref_out, strict=True):
        torch.testing.assert_close(a, b, rtol=1e-9, atol=1e-10)
    assert (out[5].sum(-1) == SIZE.stoch).all()  # one-hot draws
    for a, b in zip(grads, ref_grads, strict=True):
        assert (a is None) == (b is None)
        if b is not None:
            assert b.abs().sum() > 0
            torch.testing.assert_close(a, b, rtol=1e-9, atol=1e-10)


def test_weights_changed_in_place_after_the_forward_raise():
    fused = _fused("none")
    spec = fused._rollout_spec()
    inputs = _inputs(fused)
    out = PosteriorRollout.apply(spec, *inputs)
    with torch.no_grad():
        inputs[6].mul_(2)  # e.g. an optimizer step between forward and backward
    with pytest.raises(RuntimeError, match="modified by an inplace operation"):
        sum(o.sum() for o in out).backward()


# The prior step (imagination): recurrence, prior head and straight-through sample as one node.
ACT = 2


def _prior(integration, weights_grad=True):
    torch.manual_seed(0)
    wm = ContextWorldModel((4,), ACT, size=SIZE, integration=integration, context_dim=0 if integration == "none" else 2)
    wm.double()
    prior = wm.nets.prior
    with torch.no_grad():  # non-trivial norm scales and biases (they start at 1 and 0)
        g = torch.Generator().manual_seed(2)
        for p in prior.parameters():
            p.add_(0.3 * torch.randn(p.shape, generator=g, dtype=p.dtype))
    prior.requires_grad_(weights_grad)  # False: held out, as in imagination (hold_out_net)
    return prior


def _step_inputs(fused, deep, n=N):
    g = torch.Generator().manual_seed(1)
    state = torch.randn(n, SIZE.state_dim, generator=g, dtype=torch.float64).softmax(-1).requires_grad_()
    belief = torch.randn(n, SIZE.deter, generator=g, dtype=torch.float64).requires_grad_()
    action = torch.randn(n, ACT, generator=g, dtype=torch.float64).mul_(2).requires_grad_()  # some beyond +-1
    context = torch.randn(n, 2, generator=g, dtype=torch.float64) if deep else None
    return state, belief, action, context


@pytest.mark.parametrize("weights_grad", [False, True])
@pytest.mark.parametrize("integration", ["none", "deep"])
def test_prior_step_backward_passes_gradcheck(integration, weights_grad):
    fused = FusedRSSM(_prior(integration), with_action=True)
    spec = fused._prior_spec(hard=False)  # the sample's probabilities: a smooth function of everything
    state, belief, action, context = _step_inputs(fused, integration == "deep")
    # |a| < 1: beyond, the squashing a / max(|a|, 1) has the detached denominator's gradient 1 / |a| (the prior
    # module's), not the derivative 0 of sign(a); test_prior_step_equals_the_autograd_prior_step checks that one.
    action = action.detach().tanh().mul(0.9).requires_grad_()
    shared = fused.shared(context).detach().clone().requires_grad_()  # [deter] (none) or [N, deter] (deep)
    uniform = torch.rand(N, SIZE.stoch, dtype=torch.float64)
    weights = [w.detach().clone().requires_grad_(weights_grad) for w in fused._prior_weights()]
    inputs = [state, belief, action, shared, uniform, *weights]
    assert torch.autograd.gradcheck(lambda *x: PriorStep.apply(spec, *x), inputs, eps=1e-6, atol=1e-6)


@pytest.mark.parametrize("weights_grad", [False, True])
@pytest.mark.parametrize("integration", ["none", "deep"])
def test_prior_step_equals_the_autograd_prior_step(integration, weights_grad):
    # The one-hot draw's straight-through gradient: compare with the per-operator autograd prior step on the
    # same weights and random stream, in float64, to the inputs (and to the parameters when they require grad).
    prior = _prior(integration, weights_grad)
    state, belief, action, context = _step_inputs(None, integration == "deep", n=7)
    params = [p for p in prior.parameters() if p.requires_grad]
    assert len(params) == (len(list(prior.parameters())) if weights_grad else 0)
    results = []
    for method in ("prior_step", "prior_step_autograd"):
        fused = FusedRSSM(prior, with_action=True)
        torch.manual_seed(5)
        out = getattr(fused, method)(state, belief, action, context)
        g = torch.Generator().manual_seed(4)
        loss = sum((o * torch.randn(o.shape, generator=g, dtype=o.dtype)).sum() for o in out)
        results.append((out, torch.autograd.grad(loss, [state, belief, action, *params])))
    (out, grads), (ref_out, ref_grads) = results
    for a, b in zip(out, ref_out, strict=True):
        torch.testing.assert_close(a, b, rtol=1e-9, atol=1e-10)
    torch.testing.assert_close(out[1], ref_out[1], rtol=0, atol=0)  # the same one-hot draws
    assert (out[1].sum(-1) == SIZE.stoch).all()
    for a, b in zip(grads, ref_grads, strict=True):
        assert b.abs().sum() > 0
        torch.testing.assert_close(a, b, rtol=1e-9, atol=1e-10)


def test_prior_step_gradient_to_one_output_alone():
    # Imagination may use z' or h' alone (and never the logits): each missing gradient is a zero one.
    fused = FusedRSSM(_prior("deep", False), with_action=True)
    state, belief, action, context = _step_inputs(fused, True)
    shared = fused.shared(context)
    for index in range(3):
        results = []
        for method in (fused.prior_step, fused.prior_step_autograd):
            torch.manual_seed(5)
            out = method(state, belief, action, shared=shared)
            results.append(torch.autograd.grad(out[index].pow(2).sum(), [state, belief, action]))
        for a, b in zip(*results, strict=True):
            torch.testing.assert_close(a, b, rtol=1e-9, atol=1e-10)


def test_prior_step_batch_shapes():
    fused = FusedRSSM(_prior("deep", False), with_action=True)
    state, belief, action, context = _step_inputs(fused, True, n=6)
    torch.manual_seed(5)
    flat = fused.prior_step(state, belief, action, context)
    torch.manual_seed(5)
    nested = fused.prior_step(*(v.view(2, 3, -1) for v in (state, belief, action, context)))
    for a, b in zip(flat, nested, strict=True):
        assert b.shape == (2, 3, *a.shape[1:])
        torch.testing.assert_close(b.reshape(a.shape), a, rtol=0, atol=0)


def test_prior_step_misuse_raises():
    prior = _prior("none")
    with pytest.raises(ValueError, match="with_action=True"):
        FusedRSSM(prior).prior_step(*_step_inputs(None, False)[:3])
    fused = FusedRSSM(prior, with_action=True)
    state, belief, action, _ = _step_inputs(fused, False)
    plan = PriorPlan(fused._prior_spec(), fused._prior_weights())
    other = [w.detach().clone() for w in plan.weights]
    with pytest.raises(ValueError, match="not the ones its PriorPlan"):
        PriorStep.apply(plan, state, belief, action, fused.shared(), torch.rand(N, SIZE.stoch), *other)
    out = fused.prior_step(state, belief, action)
    with torch.no_grad():
        prior.rnn_to_prior_projector[0].weight.mul_(2)  # an optimizer step between forward and backward
    with pytest.raises(RuntimeError, match="modified by an inplace operation"):
        out[2].sum().backward()
