"""The lean world-model terms of DALIWorldModelLoss (step 2) equal TorchRL's DreamerV3ModelLoss.forward.

Each case runs the loss twice from the same seed, lean and ``lean=False`` (TorchRL's
forward on the ContextWorldModel TensorDictSequential), and compares every loss, the
world-model output (keys, order, values) and every world-model parameter's gradient.

Tolerances: float32. Gradients reach the RSSM parameters through the 8-step backward,
where rounding differences of the heads' summation order grow; an element may differ
by ~1e-5 of its own size where the tensor holds much larger entries, so gradients are
compared against their tensor's largest entry (``atol = 1e-5 * max|g|``; measured worst
~7e-7). (float64 does not remove this: the model's reward logits are cast to float32.)
"""

import pytest
import torch
from tensordict import TensorDict
from torchrl.modules.models.model_based import _unimix_probs
from torchrl.objectives import categorical_kl_terms, two_hot_cross_entropy

from torchrl_dali.agent import make_agent
from torchrl_dali.envs import make_env
from torchrl_dali.modules.lean_mlp import MLPHeads
from torchrl_dali.objectives import lean_model_terms

pytestmark = pytest.mark.torch_compat

K, L, B, OBS, ACT = 4, 6, 2, 24, 6


def synthetic_sample(batch: int, time: int, seed: int = 0, pixels: bool = False) -> TensorDict:
    """Random walker-like sequences ``[batch, time]``: an episode boundary at step 3, a terminal step at 1."""
    g = torch.Generator().manual_seed(seed)
    obs = torch.randn(batch, time + 1, OBS, generator=g) * 2
    is_init = torch.zeros(batch, time, 1, dtype=torch.bool)
    done = torch.zeros(batch, time, 1, dtype=torch.bool)
    terminated = torch.zeros(batch, time, 1, dtype=torch.bool)
    is_init[:, 3], done[:, 2], terminated[0, 1] = True, True, True
    context = {"gravity": torch.full((batch, time, 1), 7.0), "actuator_strength": torch.full((batch, time, 1), 0.8)}
    td = TensorDict(
        {
            "action": torch.rand(batch, time, ACT, generator=g) * 2 - 1,
            "is_init": is_init,
            "context": context,
            "next": {
                "reward": torch.rand(batch, time, 1, generator=g) * 4 - 1,
                "done": done,
                "terminated": terminated,
                "context": dict(context),
            },
        },
        [batch, time],
    )
    if pixels:
        frames = torch.rand(batch, time + 1, 3, 64, 64, generator=g)
        td.set("pixels", frames[:, :-1])
        td.set(("next", "pixels"), frames[:, 1:])
    else:
        td.set("observation", obs[:, :-1])
        td.set(("next", "observation"), obs[:, 1:])
    return td


class _PixelEnvSpecs:
    """Just the specs make_agent reads, for a 64x64 pixel walker (no rendering)."""

    def __init__(self):
        from torchrl.data import Bounded, Composite, Unbounded

        self.batch_size = torch.Size([])
        self.observation_spec = Composite(pixels=Unbounded((3, 64, 64)))
        self.action_spec = Bounded(-1.0, 1.0, (ACT,))


@pytest.fixture(scope="module")
def env():
    return make_env("walker-walk")


def _agent(name, env, pixels=False, **overrides):
    torch.manual_seed(0)
    agent = make_agent(name, _PixelEnvSpecs() if pixels else env, size="tiny", window=K, **overrides)
    with torch.no_grad():  # non-trivial reward logits (the head starts at zero)
        for p in agent.world_model.nets.reward.parameters():
            p.normal_(0, 0.1)
    return agent


def _run(agent, sample, lean: bool):
    """Losses, world-model output and world-model gradients of one DALIWorldModelLoss call (seeded)."""
    loss = agent.world_model_loss
    loss.lean = lean
    params = list(agent.world_model.parameters())
    torch.manual_seed(1)
    losses, output = loss(sample)
    total = sum(value.sum() for key, value in losses.items() if key.startswith("loss_"))
    grads = torch.autograd.grad(total, params, allow_unused=True)
    return losses, output, grads


def _assert_same(agent, sample):
    (lean_losses, lean_out, lean_grads), (ref_losses, ref_out, ref_grads) = (
        _run(agent, sample, True),
        _run(agent, sample, False),
    )
    assert list(lean_losses.keys()) == list(ref_losses.keys())
    for key in ref_losses.keys():
        assert lean_losses[key].shape == ref_losses[key].shape, key
        torch.testing.assert_close(lean_losses[key], ref_losses[key], msg=f"{key}")
    assert list(lean_out.keys(True, True)) == list(ref_out.keys(True, True))
    assert lean_out.batch_size == ref_out.batch_size
    for key in ref_out.keys(True, True):
        torch.testing.assert_close(lean_out[key], ref_out[key], msg=f"output {key}")
        assert not lean_out[key].requires_grad, key  # detach_output
    names = [name for name, _ in agent.world_model.named_parameters()]
    for name, lean, ref in zip(names, lean_grads, ref_grads, strict=True):
        if ref is None:
            assert lean is None or not lean.any(), name
            continue
        assert lean is not None, name
        torch.testing.assert_close(lean, ref, rtol=1e-5, atol=1e-5 * float(ref.abs().max()), msg=name)
    return lean_losses, ref_losses


@pytest.mark.parametrize(
    ("name", "overrides"),
    [(name, {}) for name in ("dreamer-dr", "dali-s-x", "dali-d", "crssm-d")]
    + [("dali-s", {"shallow_input": "recurrence"})],
    ids=["dreamer-dr", "dali-s-x", "dali-d", "crssm-d", "dali-s-recurrence"],
)
def test_lean_world_model_terms_equal_torchrl(name, overrides, env):
    agent = _agent(name, env, **overrides)
    sample = synthetic_sample(B, agent.sample_length(L))
    _assert_same(agent, sample)
    # The agent's switch reaches the world-model loss's (now inert) attribute too.
    agent.lean = False
    assert not agent.world_model_loss.lean


def test_lean_world_model_terms_equal_torchrl_for_pixels():
    agent = _agent("dali-s", None, pixels=True, horizon=2)
    assert agent.world_model.pixels
    _assert_same(agent, synthetic_sample(B, agent.sample_length(3), pixels=True))


@pytest.mark.parametrize(
    "options",
    [
        {"kl_mode": "balanced", "kl_alpha": 0.7},
        {"reco_loss": "l1", "global_average": True, "continue_target_scale": 0.9, "free_bits": 0.0},
    ],
)
def test_lean_world_model_terms_follow_the_loss_options(options, env):
    agent = _agent("dreamer-dr", env)
    for key, value in options.items():
        setattr(agent.world_model_loss, key, value)
    _assert_same(agent, synthetic_sample(B, L))


def free_nats_between_rows(rows: torch.Tensor) -> float:
    """A free-nats threshold with about half of the KL rows below it, halfway between two rows.

    No row may sit on the clamp: there the gradient of ``clamp_min`` is a convention that changed
    (torch < 2.14 passes it, 2.14 does not), so a tie tests torch's version, not the lean path.
    The threshold is the midpoint of the widest gap in the middle half of the sorted rows, and it is
    far from every row compared with float32 rounding.
    """
    values = rows.detach().flatten().double().sort().values
    low, high = values.numel() // 4, 3 * values.numel() // 4
    gaps = values[low + 1 : high + 1] - values[low:high]
    i = low + int(gaps.argmax())
    assert float(gaps.max()) / 2 > 1e-4 * float(values.abs().max())
    return float((values[i] + values[i + 1]) / 2)


def test_lean_world_model_terms_with_free_bits_clamping_half_of_the_steps(env):
    agent = _agent("dali-s-x", env)
    loss = agent.world_model_loss
    sample = synthetic_sample(B, agent.sample_length(L))
    loss.lean = False
    with torch.no_grad():
        torch.manual_seed(1)
        _, output = loss(sample)
        post, prior = (_unimix_probs(output["next", key], loss.unimix) for key in ("posterior_logits", "prior_logits"))
        kl = (post * (post.log() - prior.log())).sum((-1, -2))
    loss.free_bits = free_nats_between_rows(kl)
    assert (kl < loss.free_bits).sum() >= kl.numel() // 4 and (kl > loss.free_bits).sum() >= kl.numel() // 4
    _assert_same(agent, sample)


def test_lean_terms_match_torchrl_functions():
    g = torch.Generator().manual_seed(0)
    post = torch.randn(5, 7, 4, 8, generator=g, dtype=torch.float64).requires_grad_()
    prior = torch.randn(5, 7, 4, 8, generator=g, dtype=torch.float64).requires_grad_()
    with torch.no_grad():  # free nats amid the KL rows: about half of them are clamped (no gradient)
        p, q = _unimix_probs(post, 0.01), _unimix_probs(prior, 0.01)
        rows = (p * (p.log() - q.log())).sum((-1, -2))
        free_nats = free_nats_between_rows(rows)
    assert (rows < free_nats).sum() >= rows.numel() // 4 and (rows > free_nats).sum() >= rows.numel() // 4
    for nats in (free_nats, 0.0):
        lean = lean_model_terms.kl_terms(post, prior, nats, 0.01)
        ref = categorical_kl_terms(post, prior, nats, 0.01)
        for lean_term, ref_term in zip(lean, ref, strict=True):
            torch.testing.assert_close(lean_term, ref_term, rtol=1e-12, atol=1e-12)
            lean_grads = torch.autograd.grad(lean_term, [post, prior], retain_graph=True, allow_unused=True)
            ref_grads = torch.autograd.grad(ref_term, [post, prior], retain_graph=True, allow_unused=True)
            for a, b, x in zip(lean_grads, ref_grads, (post, prior), strict=True):
                zeros = torch.zeros_like(x)  # one logit tensor gets no gradient from each term
                torch.testing.assert_close(zeros if a is None else a, zeros if b is None else b, rtol=1e-12, atol=1e-12)
    bins = torch.linspace(-3, 3, 11, dtype=torch.float64)
    logits = torch.randn(5, 7, 11, generator=g, dtype=torch.float64).requires_grad_()
    target = torch.randn(5, 7, 1, generator=g, dtype=torch.float64) * 4  # some outside the support
    loss, _ = lean_model_terms.two_hot_loss(logits, target, bins)
    ref_loss = two_hot_cross_entropy(logits, target, bins).mean()
    torch.testing.assert_close(loss, ref_loss, rtol=1e-12, atol=1e-12)
    torch.testing.assert_close(
        torch.autograd.grad(loss, logits)[0], torch.autograd.grad(ref_loss, logits)[0], rtol=1e-12, atol=1e-12
    )


def test_mlp_heads_backward_is_the_gradient():
    from torchrl.modules import DreamerV3MLP

    from torchrl_dali.modules.lean_mlp import _layout_and_weights, mlp_layers

    torch.manual_seed(0)
    heads = [DreamerV3MLP(5, 3, depth=2, num_cells=4).double(), DreamerV3MLP(5, None, depth=1, num_cells=4).double()]
    x = torch.randn(3, 5, dtype=torch.float64, requires_grad=True)
    layout, weights = _layout_and_weights([mlp_layers(head) for head in heads])
    weights = [w.detach().clone().requires_grad_() for w in weights]
    assert torch.autograd.gradcheck(lambda x, *w: MLPHeads.apply(layout, x, *w), (x, *weights))
    assert not MLPHeads.supports(torch.nn.Sequential(torch.nn.Linear(3, 3), torch.nn.ReLU()))
