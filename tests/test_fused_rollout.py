"""``rollout_backend="fused"`` computes TorchRL's loop: the same rollout, draws, losses and gradients."""

import pytest
import torch

from torchrl_dali.agent import make_agent
from torchrl_dali.envs import make_env
from torchrl_dali.modules.fused_rollout import FusedPrior, fused_rollout, supports_fused_rollout
from torchrl_dali.modules.world_model import ContextWorldModel
from torchrl_dali.testing import random_sequences

PLACEMENTS = {
    "none": {},
    "shallow": {"integration": "shallow", "context_dim": 3},
    "deep": {"integration": "deep", "context_dim": 3},
    "recurrence": {"integration": "shallow", "context_dim": 3, "shallow_input": "recurrence"},
}


def _weighted_sum(values):
    return sum((v.double() * torch.linspace(-1, 1, v.numel(), dtype=torch.float64).view(v.shape)).sum() for v in values)


@pytest.mark.parametrize("placement", PLACEMENTS)
def test_the_fused_rollout_is_torchrls_loop(placement):
    torch.manual_seed(0)
    wm = ContextWorldModel((5,), 2, size="tiny", **PLACEMENTS[placement])
    assert supports_fused_rollout(wm.rollout)
    step_input = 2 + (3 if wm.context_in_recurrence else 0)
    g = torch.Generator().manual_seed(1)
    args = [
        torch.randn(2, 4, 64, generator=g),  # two batch dimensions: flattened inside, restored
        torch.randn(2, 4, 64, generator=g),
        torch.randn(2, 4, 7, step_input, generator=g),
        torch.randn(2, 4, 7, wm.nets.posterior.obs_rnn_to_post_projector[0].in_features - 64, generator=g),
        torch.rand(2, 4, 7, 1, generator=g) < 0.25,
    ]
    for value in args[:4]:
        value.requires_grad_(True)
    leaves = list(wm.parameters()) + args[:4]
    results = []
    for rollout in (lambda *a: fused_rollout(wm.rollout, *a), wm.rollout._loop):
        torch.manual_seed(5)
        outputs = rollout(*args)
        results.append((outputs, torch.autograd.grad(_weighted_sum(outputs), leaves, allow_unused=True)))
        results[-1] += (torch.rand(1),)  # the random stream after the rollout
    (fused, fused_grads, fused_next), (loop, loop_grads, loop_next) = results
    assert [o.shape for o in fused] == [o.shape for o in loop]
    for a, b in zip(fused, loop, strict=True):
        torch.testing.assert_close(a, b, rtol=1e-5, atol=1e-5)
    assert torch.equal(fused_next, loop_next)  # the same uniforms were drawn
    for a, b in zip(fused_grads, loop_grads, strict=True):
        assert (a is None) == (b is None)
        if b is not None:
            torch.testing.assert_close(a, b, rtol=1e-5, atol=1e-5 * float(b.abs().max().clamp_min(1)))


@pytest.mark.parametrize("placement", ["none", "deep"])
def test_the_fused_prior_is_torchrls_prior_step(placement):
    torch.manual_seed(0)
    wm = ContextWorldModel((5,), 2, size="tiny", **PLACEMENTS[placement])
    prior = wm.nets.prior
    step_input = torch.randn(16, 2 + (3 if wm.context_in_recurrence else 0))
    state, belief = torch.randn(16, 64), torch.randn(16, 64)
    outputs = []
    for fn in (FusedPrior(prior), prior):
        torch.manual_seed(3)
        outputs.append(fn(state, belief, step_input))
    for a, b in zip(*outputs, strict=True):
        torch.testing.assert_close(a, b, rtol=1e-5, atol=1e-5)


@pytest.mark.parametrize("variant", ["dreamer-dr", "dali-s-x", "dali-d-x"])
def test_an_update_on_the_fused_backend_has_the_loops_losses_and_gradients(variant):
    env = make_env("walker-walk")
    results = []
    for backend in ("fused", "loop"):
        torch.manual_seed(0)
        agent = make_agent(variant, env, size="tiny", window=4, horizon=4, rollout_backend=backend)
        assert agent.world_model.rollout_backend == backend
        sample = random_sequences(3, agent.sample_length(8), seed=1)
        torch.manual_seed(7)
        losses = agent.forward_backward(sample)
        grads = {n: p.grad.clone() for n, p in agent.modules().named_parameters() if p.grad is not None}
        results.append((losses, grads))
    (fused_losses, fused_grads), (loop_losses, loop_grads) = results
    assert sorted(fused_losses.keys()) == sorted(loop_losses.keys())
    for key in loop_losses.keys():
        torch.testing.assert_close(fused_losses[key], loop_losses[key], rtol=1e-4, atol=1e-5)
    assert fused_grads.keys() == loop_grads.keys() and len(loop_grads) > 20
    for name, grad in loop_grads.items():
        scale = float(grad.abs().max().clamp_min(1e-3))
        torch.testing.assert_close(fused_grads[name], grad, rtol=1e-4, atol=1e-4 * scale, msg=name)


def test_switching_back_to_the_loop_restores_torchrls_method():
    wm = ContextWorldModel((5,), 2, size="tiny")
    wm.set_rollout_backend("fused")
    assert wm.rollout_backend == "fused" and "_loop" in wm.rollout.__dict__
    wm.set_rollout_backend("loop")
    assert wm.rollout_backend == "loop" and "_loop" not in wm.rollout.__dict__
