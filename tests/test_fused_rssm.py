"""The lean RSSM evaluation (FusedRSSM) computes what TorchRL's step-by-step modules compute."""

import pickle

import pytest
import torch
from tensordict import TensorDict
from torchrl.modules import RSSMPosteriorV3, RSSMPriorV3

from torchrl_dali.modules.contextual_rssm import ContextRSSMPriorV3
from torchrl_dali.modules.fused_rssm import FusedRSSM
from torchrl_dali.modules.presets import get_preset
from torchrl_dali.modules.world_model import ContextWorldModel

OBS, ACT, CTX = 5, 2, 3
# Two dynamics layers and a two-layer posterior: every branch of the re-layout runs.
SIZE = get_preset("tiny", deter=16, hidden=8, stoch=3, classes=4, blocks=4, dyn_layers=2, posterior_layers=2)
OUT_KEYS = [
    "state",
    "belief",
    "action",
    ("next", "prior_logits"),
    ("next", "posterior_logits"),
    ("next", "state"),
    ("next", "belief"),
]


def _close(actual, expected, what):
    # Same function, other summation order: compare at float32 rounding, relative to the tensor's scale.
    scale = expected.detach().abs().max().clamp_min(1e-6)
    torch.testing.assert_close(actual, expected, rtol=1e-4, atol=1e-5 * float(scale), msg=what)


def _model(integration):
    torch.manual_seed(0)
    return ContextWorldModel(
        (OBS,), ACT, size=SIZE, integration=integration, context_dim=0 if integration == "none" else CTX
    )


def _sequence(wm, batch=(2, 3), time=7):
    g = torch.Generator().manual_seed(1)
    embed = wm.embed_dim + (CTX if wm.shallow else 0)
    reset = torch.zeros(*batch, time, 1, dtype=torch.bool)
    reset[..., 3, :] = True  # an episode boundary mid-sequence
    reset[0, 1, 0] = True  # and one row starting a new episode at step 0
    return TensorDict(
        {
            "state": torch.randn(*batch, time, SIZE.state_dim, generator=g),
            "belief": torch.randn(*batch, time, SIZE.deter, generator=g),
            "action": 3 * torch.randn(*batch, time, ACT, generator=g),  # beyond ±1: the squashing matters
            "is_init": reset,
            "next": {
                "encoded_latents": torch.randn(*batch, time, embed, generator=g),
                "context_embedding": torch.randn(*batch, time, CTX, generator=g),
            },
        },
        [*batch, time],
    )


def _rollout_and_grads(wm, td, lean):
    wm.lean_rssm = lean
    assert wm.rollout.uses_lean_path() == lean
    torch.manual_seed(5)
    out = wm.rollout(td)
    g = torch.Generator().manual_seed(2)
    loss = sum((out.get(k) * torch.randn(out.get(k).shape, generator=g)).sum() for k in OUT_KEYS)
    params = [p for p in wm.rollout.parameters()]
    grads = torch.autograd.grad(loss, params, allow_unused=True)
    return [out.get(k) for k in OUT_KEYS], grads


@pytest.mark.parametrize("integration", ["none", "shallow", "deep"])
def test_lean_rollout_equals_torchrl_rollout(integration, monkeypatch):
    wm = _model(integration)
    td = _sequence(wm)
    calls = []
    rollout = FusedRSSM.rollout
    monkeypatch.setattr(FusedRSSM, "rollout", lambda self, *a, **k: calls.append(1) or rollout(self, *a, **k))
    lean_out, lean_grads = _rollout_and_grads(wm, td, lean=True)
    assert calls == [1]  # the lean path ran ...
    ref_out, ref_grads = _rollout_and_grads(wm, td, lean=False)
    assert calls == [1]  # ... and the reference did not
    for key, a, b in zip(OUT_KEYS, lean_out, ref_out, strict=True):
        assert a.shape == b.shape, key
        _close(a, b, f"{integration}: {key}")
    # The samples (one-hot) and the reset-masked inputs are the same values, not only close.
    for key in ["state", ("next", "state"), "action"]:
        torch.testing.assert_close(lean_out[OUT_KEYS.index(key)], ref_out[OUT_KEYS.index(key)], rtol=0, atol=0)
    assert (ref_out[OUT_KEYS.index("belief")][..., 3, :] == 0).all()  # the reset really zeroed h
    names = [name for name, _ in wm.rollout.named_parameters()]
    checked = 0
    for name, a, b in zip(names, lean_grads, ref_grads, strict=True):
        assert (a is None) == (b is None), name
        if b is not None:
            assert b.abs().sum() > 0, name
            _close(a, b, f"{integration}: gradient of {name}")
            checked += 1
    assert checked == len(names)  # every parameter of the prior and the posterior gets its gradient


@pytest.mark.parametrize("deep", [False, True])
def test_lean_prior_step_equals_the_prior_module(deep):
    torch.manual_seed(0)
    kwargs = dict(hidden_dim=8, rnn_hidden_dim=16, num_categoricals=3, num_classes=4, num_blocks=4, num_layers=2)
    kwargs.update(action_dim=ACT, unimix=0.01)
    if deep:
        prior = ContextRSSMPriorV3(context_dim=CTX, **kwargs)
    else:
        prior = RSSMPriorV3(action_shape=(ACT,), recurrent_model="block_gru", **kwargs)
    state = torch.randn(6, 12, requires_grad=True)
    belief = torch.randn(6, 16, requires_grad=True)
    action = (3 * torch.randn(6, ACT)).requires_grad_()
    context = torch.randn(6, CTX)
    results = []
    for lean in (True, False):
        torch.manual_seed(4)
        if lean:
            fused = FusedRSSM(prior, with_action=True)
            out = fused.prior_step(state, belief, action, context if deep else None)
        else:
            out = prior(state, belief, action, context) if deep else prior(state, belief, action)
        loss = sum((o * torch.linspace(-1, 2, o.numel()).view(o.shape)).sum() for o in out)
        grads = torch.autograd.grad(loss, [state, belief, action, *prior.parameters()], allow_unused=True)
        results.append((out, grads))
    (lean_out, lean_grads), (ref_out, ref_grads) = results
    for a, b in zip(lean_out, ref_out, strict=True):
        _close(a, b, "prior step output")
    torch.testing.assert_close(lean_out[1], ref_out[1], rtol=0, atol=0)  # the same straight-through draw
    for a, b in zip(lean_grads, ref_grads, strict=True):
        assert (a is None) == (b is None)
        if b is not None:
            _close(a, b, "prior step gradient")


def test_unsupported_modules_fall_back_to_torchrl():
    wm = _model("none")
    assert wm.rollout.uses_lean_path()
    prior = RSSMPriorV3(action_shape=(ACT,), hidden_dim=8, rnn_hidden_dim=16, action_dim=ACT)  # "gru" core
    posterior = RSSMPosteriorV3(hidden_dim=8, num_categoricals=3, num_classes=4)  # lazy first layer
    assert not FusedRSSM.supports(prior)
    assert not FusedRSSM.supports(wm.nets.prior, posterior)
    assert not FusedRSSM.supports(wm.nets.prior.to(torch.bfloat16))
    assert not wm.rollout.uses_lean_path()
    wm.nets.prior.float()
    assert wm.rollout.uses_lean_path()
    wm.rollout._step_fn = wm.rollout._step  # what compile_rollout("step") installs: the reference loop runs it
    assert not wm.rollout.uses_lean_path()


def _compiled_vs_eager(wm, td, compile):
    results = []
    for compiled in (False, True):
        if compiled:
            wm.rollout.compile_rollout("step", compile=compile)
        assert wm.rollout.uses_lean_path()
        torch.manual_seed(5)
        out = wm.rollout(td)
        results.append([out.get(k) for k in OUT_KEYS])
    wm.rollout._step_fn = wm.rollout._lean_step_fn = None
    for key, a, b in zip(OUT_KEYS, *results, strict=True):
        _close(a, b, f"compiled step: {key}")


def test_compile_rollout_keeps_the_lean_path():
    wm = _model("deep")
    _compiled_vs_eager(wm, _sequence(wm), compile=False)  # the wiring, without compiling
    assert pickle.loads(pickle.dumps(wm.rollout))._lean_step_fn is None


@pytest.mark.slow
def test_compiled_lean_step_equals_eager():
    wm = _model("shallow")
    _compiled_vs_eager(wm, _sequence(wm), compile=True)


@pytest.mark.parametrize("integration", ["none", "deep"])
def test_lean_imagination_equals_the_reference(integration, monkeypatch):
    from torchrl.objectives.utils import ValueEstimators

    from torchrl_dali.modules.actor_critic import make_actor, make_critic
    from torchrl_dali.objectives.behaviour import DALIActorLoss

    wm = _model(integration)
    key = "context_embedding" if wm.deep else None
    features = SIZE.feature_dim + (CTX if wm.deep else 0)
    actor = make_actor(features, ACT, hidden=8, layers=1, context_key=key)
    critic = make_critic(features, hidden=8, layers=1, context_key=key)
    loss = DALIActorLoss(actor, critic, wm, imagination_horizon=5, use_reinforce=False)
    loss.make_value_estimator(ValueEstimators.TDLambda, gamma=0.99, lmbda=0.95)
    g = torch.Generator().manual_seed(3)
    start = {"state": torch.randn(6, SIZE.state_dim, generator=g), "belief": torch.randn(6, SIZE.deter, generator=g)}
    if wm.deep:
        start["context_embedding"] = torch.randn(6, CTX, generator=g)
    start = TensorDict(start, [6])
    calls = []
    prior_step = FusedRSSM.prior_step
    monkeypatch.setattr(FusedRSSM, "prior_step", lambda self, *a, **k: calls.append(1) or prior_step(self, *a, **k))
    results = []
    for lean in (True, False):
        loss.imagination.lean = lean
        torch.manual_seed(7)
        losses, imagined = loss(start.clone())
        assert len(calls) == 5  # the horizon's steps ran lean, the reference's did not
        # Backpropagation through the imagined dynamics (use_reinforce=False) reaches the actor through the prior.
        grads = torch.autograd.grad(losses["loss_actor"], list(actor.parameters()))
        results.append((imagined, grads))
    (lean_td, lean_grads), (ref_td, ref_grads) = results
    for k in [("next", "state"), "action"]:
        torch.testing.assert_close(lean_td[k], ref_td[k], rtol=0, atol=1e-6 if k == "action" else 0)
    for k in [("next", "belief"), ("next", "reward"), "lambda_target"]:
        _close(lean_td[k], ref_td[k], k)
    for a, b in zip(lean_grads, ref_grads, strict=True):
        _close(a, b, "actor gradient")
