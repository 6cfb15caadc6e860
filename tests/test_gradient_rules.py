"""The gradient stops of Algorithms 1-4, checked loss by loss and parameter group by parameter group.

Each loss term is backpropagated alone; a group "gets a gradient" when some of
its parameters have a non-zero gradient, and "gets none" when every gradient
is ``None`` or exactly zero.
"""

import re

import pytest
import torch
from tensordict import TensorDict

from torchrl_dali.agent import make_agent
from torchrl_dali.envs import make_env
from torchrl_dali.modules.variants import VARIANTS
from torchrl_dali.objectives.world_model_loss import DALIWorldModelLoss
from torchrl_dali.training.config import make_config

pytestmark = pytest.mark.torch_compat

OBS, ACT, K, L, B = 24, 6, 6, 8, 3
NAMES = ("gravity", "actuator_strength")
WORLD_MODEL_TERMS = (
    "loss_model_reco",
    "loss_model_reward",
    "loss_model_continue",
    "loss_model_dynamic",
    "loss_model_representation",
)


def synthetic_sample(batch: int, time: int, boundary: int | None = None, seed: int = 0) -> TensorDict:
    """Random featurized walker-like sequences ``[batch, time]``; an episode ends at ``boundary - 1``."""
    g = torch.Generator().manual_seed(seed)
    obs = torch.randn(batch, time + 1, OBS, generator=g)
    next_obs = obs[:, 1:].clone()
    is_init = torch.zeros(batch, time, 1, dtype=torch.bool)
    done = torch.zeros(batch, time, 1, dtype=torch.bool)
    gravity = torch.full((batch, time, 1), 7.0)
    if boundary is not None:
        is_init[:, boundary] = True
        done[:, boundary - 1] = True
        next_obs[:, boundary - 1] = torch.randn(batch, OBS, generator=g)  # the terminal observation
        gravity[:, boundary:] = 12.0
    td = TensorDict(
        {
            "observation": obs[:, :-1],
            "action": torch.rand(batch, time, ACT, generator=g) * 2 - 1,
            "is_init": is_init,
            "context": {"gravity": gravity, "actuator_strength": torch.full((batch, time, 1), 0.8)},
            "next": {
                "observation": next_obs,
                "reward": torch.rand(batch, time, 1, generator=g),
                "done": done,
                "terminated": torch.zeros(batch, time, 1, dtype=torch.bool),
                "context": {"gravity": gravity.clone(), "actuator_strength": torch.full((batch, time, 1), 0.8)},
            },
        },
        [batch, time],
    )
    return td


@pytest.fixture(scope="module")
def env():
    return make_env("walker-walk")


@pytest.fixture(params=["cpu", pytest.param("cuda", marks=pytest.mark.cuda)])
def device(request):
    return request.param


def _norms(params):
    return [0.0 if p.grad is None else float(p.grad.abs().sum()) for p in params]


def _gets(params) -> bool:
    return any(n > 0 for n in _norms(params))


def _gets_none(params) -> bool:
    return all(n == 0 for n in _norms(params))


def _zero(agent):
    for params in agent.param_groups.values():
        for p in params:
            p.grad = None


def _check(agent, losses, term, gets, none):
    _zero(agent)
    losses[term].backward(retain_graph=True)
    for group in gets:
        assert _gets(agent.param_groups[group]), f"{agent.variant.name}: {term} must train {group}"
    for group in none:
        assert _gets_none(agent.param_groups[group]), f"{agent.variant.name}: {term} must not touch {group}"


def _agent_and_losses(name, env, device="cpu", **overrides):
    torch.manual_seed(0)
    agent = make_agent(name, env, size="tiny", window=K, horizon=4, device=device, **overrides)
    sample = synthetic_sample(B, agent.sample_length(L), boundary=5).to(device)
    return agent, sample, agent.losses(sample)


#: Every variant, and the shallow ones with their context in the recurrence (``shallow_input``).
PLACEMENTS = [(name, {}) for name in VARIANTS] + [
    (name, {"shallow_input": "recurrence"}) for name in VARIANTS if VARIANTS[name].shallow
]
PLACEMENT_IDS = [name + ("-recurrence" if overrides else "") for name, overrides in PLACEMENTS]


@pytest.mark.parametrize(("name", "overrides"), PLACEMENTS, ids=PLACEMENT_IDS)
def test_world_model_terms_train_theta_only(name, overrides, env, device):
    agent, _, losses = _agent_and_losses(name, env, device, **overrides)
    for term in WORLD_MODEL_TERMS:
        _check(agent, losses, term, gets=["world_model"], none=["context", "actor", "critic"])


@pytest.mark.parametrize(("name", "overrides"), PLACEMENTS, ids=PLACEMENT_IDS)
def test_behaviour_losses_change_neither_theta_nor_phi(name, overrides, env, device):
    agent, _, losses = _agent_and_losses(name, env, device, **overrides)
    _check(agent, losses, "loss_actor", gets=["actor"], none=["world_model", "context", "critic"])
    _check(agent, losses, "loss_value", gets=["critic"], none=["world_model", "context", "actor"])


@pytest.mark.parametrize("name", ["dali-s", "dali-d"])
@pytest.mark.parametrize("fd_targets", ["all", "end"])
def test_forward_dynamics_trains_encoder_and_forward_model_only(name, fd_targets, env, device):
    agent, _, losses = _agent_and_losses(name, env, device, fd_targets=fd_targets)
    assert "loss_cross_z" not in losses.keys()  # λ_cross = 0: no unroll, no cross-modal term
    _check(agent, losses, "loss_forward_dynamics", gets=["context"], none=["world_model", "actor", "critic"])
    assert _gets(agent.context.encoder.parameters()) and _gets(agent.forward_model.parameters())


@pytest.mark.parametrize("name", ["dali-s-x", "dali-d-x"])
@pytest.mark.parametrize("history", [None, "reuse"])
def test_cross_modal_trains_encoder_and_maps_only(name, history, env, device):
    overrides = {}
    if history == "reuse":  # the world-model pass starts K steps before the segment end: its z is reused
        overrides["history"] = K - 2
    torch.manual_seed(0)
    agent = make_agent(name, env, size="tiny", window=K, horizon=4, device=device, **overrides)
    T = max(agent.sample_length(L), 2 * K - 1) if history is None else (K - 2) + K + 1
    # The boundary after the first world-model step: L_FD's held ĉ (the default) has transitions before it.
    losses = agent.losses(synthetic_sample(B, T, boundary=7).to(device))
    maps = agent.cross_maps
    _check(agent, losses, "loss_cross_z", gets=["context"], none=["world_model", "actor", "critic"])
    assert _gets(agent.context.encoder.parameters()) and _gets(maps.w_z.parameters())
    assert _gets_none(maps.w_c.parameters()) and _gets_none(agent.forward_model.parameters())
    _check(agent, losses, "loss_cross_context", gets=["context"], none=["world_model", "actor", "critic"])
    assert _gets(agent.context.encoder.parameters()) and _gets(maps.w_c.parameters())
    assert _gets_none(maps.w_z.parameters())
    _check(agent, losses, "loss_forward_dynamics", gets=["context"], none=["world_model", "actor", "critic"])
    assert _gets_none(maps.parameters())


def test_groups_are_disjoint_and_cover_every_trainable_parameter(env):
    for name in VARIANTS:
        agent = make_agent(name, env, size="tiny", window=K)
        ids = [id(p) for params in agent.param_groups.values() for p in params]
        assert len(ids) == len(set(ids)), name
        trainable = {
            id(p)
            for module in (agent.world_model_loss, agent.actor_loss, agent.value_loss)
            for p in module.parameters()
            if p.requires_grad
        }
        assert trainable == set(ids), name


def test_the_unroll_equals_the_world_model_pass_when_they_start_together(env):
    """With history = T - 1 - K the world-model pass is the segment's unroll: same posterior logits."""
    torch.manual_seed(0)
    agent = make_agent("dali-s-x", env, size="tiny", window=K, history=K - 2)
    loss = agent.world_model_loss
    T = (K - 2) + K + 1
    sample = synthetic_sample(B, T, boundary=3)
    torch.manual_seed(7)  # the rollouts draw their categorical samples first thing: same stream
    _, output = loss(sample)
    contexts = loss.context_embeddings(sample, start=T - 1 - K)[:, :K]
    torch.manual_seed(7)
    unrolled = loss.unroll_segment(sample, contexts)
    for key in [("next", "posterior_logits"), ("next", "prior_logits"), ("next", "state"), ("next", "belief")]:
        torch.testing.assert_close(unrolled[key], output[key][:, :K])
    # ... down to the posterior sample z_t of the segment end that L_cross aligns ĉ_t with.
    torch.testing.assert_close(unrolled["next", "state"][:, -1], output["next", "state"][:, K - 1])


class _PixelEnvSpecs:
    """Just the specs make_agent reads, for a 64x64 pixel walker (no rendering in this test)."""

    def __init__(self):
        from torchrl.data import Bounded, Composite, Unbounded

        self.batch_size = torch.Size([])
        self.observation_spec = Composite(pixels=Unbounded((3, 64, 64)))
        self.action_spec = Bounded(-1.0, 1.0, (ACT,))


def test_pixel_context_reads_the_detached_cnn_embedding():
    torch.manual_seed(0)
    agent = make_agent("dali-s-x", _PixelEnvSpecs(), size="tiny", window=4, horizon=2)
    wm = agent.world_model
    assert wm.pixels and agent.context.token_dim == wm.embed_dim + ACT
    assert agent.forward_model.obs_dim == wm.embed_dim  # L_FD predicts the next embedding
    T = agent.sample_length(4)
    g = torch.Generator().manual_seed(0)
    sample = synthetic_sample(2, T, boundary=3)
    frames = torch.rand(2, T + 1, 3, 64, 64, generator=g)
    sample.set("pixels", frames[:, :-1])
    sample.set(("next", "pixels"), frames[:, 1:])
    losses = agent.losses(sample)
    for term in ("loss_forward_dynamics", "loss_cross_z", "loss_cross_context"):
        _check(agent, losses, term, gets=["context"], none=["world_model", "actor", "critic"])
    _check(agent, losses, "loss_model_reco", gets=["world_model"], none=["context", "actor", "critic"])
    assert _gets(wm.nets.encoder.parameters())  # the CNN learns from the world-model losses only
    # The acting policy pushes the same detached embedding into its window.
    td = TensorDict({"pixels": frames[0, :1], "is_init": torch.ones(1, 1, dtype=torch.bool)}, [1])
    td.update(agent.policy.primer_spec().zero((1,)))
    with torch.no_grad():
        out = agent.policy(td)
        embedding = wm.embed(frames[0, :1])
    torch.testing.assert_close(out["next", "context_window"][0, -1, : wm.embed_dim], embedding[0])


# ---------------------------------------------------------------- posterior_context_gradient
# §4.3's reading that ĉ's gradient is preserved in the world model's encoder: L_cross reads z_t as the
# straight-through function of ĉ_t through the shallow posterior, θ frozen. The values of every loss stay
# Algorithm 2's, θ still gets nothing, and φ gets a gradient that does not exist without the option
# (shown with W_z = 0, where L_cross's direct path to ĉ is zero).
#: Where L_cross takes its z_t: the K-step unroll (end), the world-model pass reused (end), every step (all).
SEGMENTS = {  # Eq. 2's ĉ_t (posterior_context_gradient needs it): the held default's off in both runs of a pair
    "end-unroll": {"cross_targets": "end"},
    "end-reuse": {"history": K - 2, "cross_targets": "end"},
    "all": {"cross_targets": "all", "cross_context": "window"},
}


def _length(agent, segment):
    return (K - 2) + K + 1 if segment == "end-reuse" else max(agent.sample_length(L), 2 * K - 1)


def _losses(env, segment, gradient, zero_w_z=False):
    torch.manual_seed(0)
    agent = make_agent(
        "dali-s-x", env, size="tiny", window=K, horizon=4, posterior_context_gradient=gradient, **SEGMENTS[segment]
    )
    if zero_w_z:
        with torch.no_grad():
            for p in agent.cross_maps.w_z.parameters():
                p.zero_()
    sample = synthetic_sample(B, _length(agent, segment), boundary=5)
    torch.manual_seed(1)
    return agent, agent.losses(sample)


@pytest.mark.parametrize("segment", list(SEGMENTS))
def test_the_values_are_algorithm_2s_and_theta_gets_nothing(segment, env):
    _, reference = _losses(env, segment, gradient=False)
    agent, losses = _losses(env, segment, gradient=True)
    assert agent.world_model_loss.posterior_context_gradient
    # Same values, every term (the posterior's draw runs on a forked stream: the behaviour losses match too).
    assert sorted(losses.keys()) == sorted(reference.keys())
    for key in reference.keys():
        torch.testing.assert_close(losses[key], reference[key], msg=key)
    for term in ("loss_cross_z", "loss_cross_context"):
        _zero(agent)
        losses[term].backward(retain_graph=True)
        assert _gets(agent.context.encoder.parameters()), term
        for group in ("world_model", "actor", "critic"):
            assert _gets_none(agent.param_groups[group]), f"{term} must not touch {group}"


@pytest.mark.parametrize("segment", list(SEGMENTS))
def test_the_gradient_reaches_the_encoder_through_the_posterior(segment, env):
    """With ``W_z = 0`` the direct gradient of ``||z - W_z ĉ||²`` to ĉ is zero: only the posterior path is left."""
    for gradient in (False, True):
        agent, losses = _losses(env, segment, gradient=gradient, zero_w_z=True)
        _zero(agent)
        losses["loss_cross_z"].backward(retain_graph=True)
        encoder = list(agent.context.encoder.parameters())
        assert _gets(encoder) is gradient, f"posterior_context_gradient={gradient}"
        assert _gets_none(agent.param_groups["world_model"])


def test_the_frozen_posterior_is_the_world_models_posterior(env):
    """Recomputed from the world-model output's h, e(o) and ĉ, the frozen logits are the pass's own."""
    agent, _ = _losses(env, "all", gradient=True)
    loss = agent.world_model_loss
    sample = synthetic_sample(B, _length(agent, "all"), boundary=5)
    _, output = loss(sample)
    context = output["next", "context_embedding"].clone().requires_grad_(True)
    logits = loss.frozen_posterior_logits(output["next", "belief"], output["next", "obs_embedding"], context)
    torch.testing.assert_close(logits, output["next", "posterior_logits"])
    _zero(agent)
    logits.square().sum().backward()
    assert context.grad is not None and context.grad.abs().sum() > 0
    assert _gets_none(agent.param_groups["world_model"])
    # The straight-through sample keeps the pass's one-hot value.
    state = output["next", "state"]
    z = loss.posterior_sample_through_context(output["next", "belief"], output["next", "obs_embedding"], context, state)
    torch.testing.assert_close(z, state)


@pytest.mark.parametrize(
    ("name", "overrides", "reason"),
    [
        ("dali-s", {}, "variant 'dali-s' has lambda_cross=0.0 (use a χ variant, or lambda_cross > 0)"),
        ("dali-s-x", {"lambda_cross": 0.0}, "variant 'dali-s-x' has lambda_cross=0.0"),
        ("dali-d-x", {}, "variant 'dali-d-x' has source 'inferred' and integration 'deep' (use dali-s-x)"),
        ("crssm-s", {}, "variant 'crssm-s' has source 'ground_truth' and integration 'shallow'"),
        ("dali-s-x", {"shallow_input": "recurrence"}, "shallow_input='recurrence' keeps ĉ out of the posterior"),
    ],
)
def test_a_variant_the_option_cannot_act_on_is_refused(name, overrides, reason, env):
    with pytest.raises(ValueError, match=re.escape(reason)):
        make_agent(name, env, size="tiny", window=K, posterior_context_gradient=True, **overrides)
    settings = [f"agent.{key}={value}" for key, value in overrides.items()]
    with pytest.raises(ValueError, match=re.escape("agent.posterior_context_gradient=True lets ĉ's gradient")):
        make_config(name, "walker-walk", preset="test", overrides=[*settings, "agent.posterior_context_gradient=true"])


def test_the_loss_refuses_a_world_model_without_the_context_in_its_posterior(env):
    agent = make_agent("dali-s-x", env, size="tiny", window=K, shallow_input="recurrence")
    wm_loss = agent.world_model_loss
    message = "posterior_context_gradient=True lets ĉ's gradient through the shallow posterior into L_cross; it needs"
    message += " lambda_cross > 0 (got 1.0) and ĉ in the posterior (integration='shallow', shallow_input='posterior';"
    message += " got integration='shallow', shallow_input='recurrence')"
    with pytest.raises(ValueError, match=re.escape(message)):
        DALIWorldModelLoss(
            agent.world_model,
            context=wm_loss.context,
            forward_model=wm_loss.forward_model,
            cross_maps=wm_loss.cross_maps,
            lambda_cross=1.0,
            posterior_context_gradient=True,
        )
