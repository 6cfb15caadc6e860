"""The context-conditioned world model: each variant reads its context where it says, and nowhere else."""

import pytest
import torch
from tensordict import TensorDict
from torchrl.modules import RSSMPriorV3

from torchrl_dali.agent import make_agent
from torchrl_dali.modules.contextual_rssm import ContextRSSMPriorV3, prior_input
from torchrl_dali.modules.presets import MODEL_SIZES, get_preset
from torchrl_dali.modules.world_model import ContextWorldModel

OBS, ACT, CTX = 24, 6, 8
CTX_KEY = ("next", "context_embedding")


def _sample(wm, batch=3, time=5, context=None, seed=0):
    g = torch.Generator().manual_seed(seed)
    td = TensorDict(
        {
            "state": torch.zeros(batch, time, wm.size.state_dim),
            "belief": torch.zeros(batch, time, wm.size.deter),
            "action": torch.rand(batch, time, ACT, generator=g) * 2 - 1,
            "is_init": torch.zeros(batch, time, 1, dtype=torch.bool),
            "next": {"observation": torch.randn(batch, time, OBS, generator=g)},
        },
        [batch, time],
    )
    if context is not None:
        td.set(CTX_KEY, context.expand(batch, time, -1).clone())
    return td


def _run(wm, td, seed=1):
    torch.manual_seed(seed)
    with torch.no_grad():
        return wm(td.clone())


def _context_readers(wm):
    return [
        type(m).__name__ for m in wm.module if CTX_KEY in [tuple(k) if isinstance(k, tuple) else k for k in m.in_keys]
    ]


@pytest.fixture(scope="module")
def models():
    torch.manual_seed(0)
    return {
        integration: ContextWorldModel(
            (OBS,), ACT, size="tiny", integration=integration, context_dim=0 if integration == "none" else CTX
        )
        for integration in ("none", "shallow", "deep")
    }


def test_paper_values_not_torchrl_defaults(models):
    for wm in models.values():
        assert wm.nets.prior.recurrent_model == "block_gru"
        assert wm.nets.prior.unimix == 0.01 and wm.nets.posterior.unimix == 0.01
    small = get_preset("small")
    assert (small.deter, small.hidden, small.layers, small.stoch, small.classes, small.cnn_depth) == (
        512,
        512,
        2,
        32,
        32,
        32,
    )
    assert set(MODEL_SIZES) == {"small", "tiny"}


def test_dreamer_dr_reads_no_context(models):
    wm = models["none"]
    assert type(wm.nets.prior) is RSSMPriorV3
    assert all("context" not in str(k) for m in wm.module for k in m.in_keys)
    td = _sample(wm)
    with_context = td.clone()
    with_context.set(CTX_KEY, torch.randn(3, 5, CTX))
    a, b = _run(wm, td), _run(wm, with_context)
    for key in [
        ("next", "posterior_logits"),
        ("next", "prior_logits"),
        ("next", "reco_observation"),
        ("next", "reward_logits"),
        ("next", "continue_pred"),
    ]:
        torch.testing.assert_close(a[key], b[key])


def test_shallow_context_enters_the_posterior_only(models):
    wm = models["shallow"]
    assert type(wm.nets.prior) is RSSMPriorV3  # the recurrence has no context input
    c1, c2 = torch.zeros(CTX), torch.full((CTX,), 3.0)
    a, b = _run(wm, _sample(wm, context=c1)), _run(wm, _sample(wm, context=c2))
    # First step: same (h, z, a) = (0, 0, a_0): the prior is unchanged, the posterior moves.
    torch.testing.assert_close(a["next", "prior_logits"][:, 0], b["next", "prior_logits"][:, 0])
    assert not torch.allclose(a["next", "posterior_logits"][:, 0], b["next", "posterior_logits"][:, 0])
    # Readers: the detaching module and the [e(o), c] concatenation feeding the posterior.
    assert _context_readers(wm) == ["TensorDictModule", "TensorDictModule"]
    # The heads read (z, h) only: the same state gives the same outputs whatever the context.
    z, h = a["next", "state"], a["next", "belief"]
    for net in (wm.nets.reward, wm.nets.cont, wm.nets.decoder):
        torch.testing.assert_close(
            net(*wm.head_inputs(z, h, c1.expand(3, 5, -1))), net(*wm.head_inputs(z, h, c2.expand(3, 5, -1)))
        )


def test_deep_context_enters_the_recurrence_and_the_heads(models):
    wm = models["deep"]
    assert isinstance(wm.nets.prior, ContextRSSMPriorV3)
    c1, c2 = torch.zeros(CTX), torch.full((CTX,), 3.0)
    a, b = _run(wm, _sample(wm, context=c1)), _run(wm, _sample(wm, context=c2))
    # The GRU output (h of the first step, from the same (0, 0, a_0)) changes, hence the prior.
    assert not torch.allclose(a["next", "belief"][:, 0], b["next", "belief"][:, 0])
    assert not torch.allclose(a["next", "prior_logits"][:, 0], b["next", "prior_logits"][:, 0])
    # The posterior reads c only through h: same h and embedding, same posterior.
    h = a["next", "belief"][:, 0]
    e = wm.embed(_sample(wm)["next", "observation"][:, 0])
    torch.testing.assert_close(
        wm.nets.posterior._logits(h, wm.posterior_input(e, c1.expand(3, -1))),
        wm.nets.posterior._logits(h, wm.posterior_input(e, c2.expand(3, -1))),
    )
    # Reward, continue and decoder outputs from the same (z, h) change with the context.
    z, h = a["next", "state"], a["next", "belief"]
    for net in (wm.nets.reward, wm.nets.cont, wm.nets.decoder):
        with torch.no_grad():  # the hidden layers: the reward's output layer starts at zero
            out1 = net.model[:-1](torch.cat(wm.head_inputs(z, h, c1.expand(3, 5, -1)), -1))
            out2 = net.model[:-1](torch.cat(wm.head_inputs(z, h, c2.expand(3, 5, -1)), -1))
        assert not torch.allclose(out1, out2), type(net).__name__
    # Readers: the detaching module (it also writes the prior's [a, ĉ]), the decoder, reward and continue heads.
    assert _context_readers(wm) == ["TensorDictModule"] * 4
    assert type(wm.rollout).__name__ == "ContextRSSMRolloutV3" and wm.rollout.action_key == "action_context"


def test_shallow_recurrence_context_enters_the_recurrence_only():
    """``shallow_input="recurrence"`` (the authors' placement): ĉ reaches the GRU input, not the posterior or heads."""
    torch.manual_seed(0)
    wm = ContextWorldModel((OBS,), ACT, size="tiny", integration="shallow", context_dim=CTX, shallow_input="recurrence")
    assert isinstance(wm.nets.prior, ContextRSSMPriorV3)
    # No context columns in the posterior: it reads [h, e(o)].
    assert wm.nets.posterior.obs_rnn_to_post_projector[0].in_features == wm.size.deter + wm.embed_dim
    assert (wm.context_in_posterior, wm.context_in_recurrence, wm.context_in_heads) == (False, True, False)
    c1, c2 = torch.zeros(CTX), torch.full((CTX,), 3.0)
    a, b = _run(wm, _sample(wm, context=c1)), _run(wm, _sample(wm, context=c2))
    # The GRU output of the first step, from the same (0, 0, a_0), changes with the context.
    assert not torch.allclose(a["next", "belief"][:, 0], b["next", "belief"][:, 0])
    z, h, act = a["next", "state"][:, 0], a["next", "belief"][:, 0], _sample(wm)["action"][:, 0]
    h1, h2 = (wm.update_belief(z, h, act, c.expand(3, -1)) for c in (c1, c2))  # the acting path
    assert not torch.allclose(h1, h2)
    # Same h and embedding, same posterior; same (z, h), same heads.
    e = wm.embed(_sample(wm)["next", "observation"][:, 0])
    assert torch.equal(wm.posterior_input(e, c1.expand(3, -1)), e)
    z, h = a["next", "state"], a["next", "belief"]
    for net in (wm.nets.reward, wm.nets.cont, wm.nets.decoder):
        torch.testing.assert_close(
            net(*wm.head_inputs(z, h, c1.expand(3, 5, -1))), net(*wm.head_inputs(z, h, c2.expand(3, 5, -1)))
        )
    # Readers: the detaching module only (it also writes the prior's [a, ĉ]).
    assert _context_readers(wm) == ["TensorDictModule"]
    assert "shallow_input='recurrence'" in wm.extra_repr()


def test_deep_recurrence_detaches_the_context():
    prior = ContextRSSMPriorV3(
        context_dim=2, action_dim=1, hidden_dim=8, rnn_hidden_dim=8, num_categoricals=2, num_classes=2, num_blocks=2
    )
    context = torch.randn(3, 2, requires_grad=True)
    _, state, belief = prior(torch.zeros(3, 4), torch.zeros(3, 8), prior_input(torch.zeros(3, 1), context))
    (belief.sum() + state.sum()).backward()
    assert context.grad is None
    assert prior.rnn.context_projection[0].weight.grad.abs().sum() > 0  # θ still learns from c


def test_world_model_detaches_a_context_with_gradient(models):
    recurrence = ContextWorldModel(
        (OBS,), ACT, size="tiny", integration="shallow", context_dim=CTX, shallow_input="recurrence"
    )
    for integration, wm in [*((i, models[i]) for i in ("shallow", "deep")), ("shallow-recurrence", recurrence)]:
        context = torch.randn(3, 5, CTX, requires_grad=True)
        td = _sample(wm)
        td.set(CTX_KEY, context)
        out = wm(td)
        total = sum(
            out.get(k).float().sum()
            for k in [
                ("next", "posterior_logits"),
                ("next", "prior_logits"),
                ("next", "reco_observation"),
                ("next", "reward_logits"),
            ]
        )
        total.backward()
        assert context.grad is None, integration


def test_deep_fast_and_tensordict_rollouts_agree(models):
    wm = models["deep"]
    td = _sample(wm, context=torch.randn(CTX))
    inputs = list(wm.module)[: list(wm.module).index(wm.rollout)]  # ĉ detached with [a, ĉ], then e(o)
    with torch.no_grad():
        for module in inputs:
            td = module(td)
    torch.manual_seed(3)
    with torch.no_grad():
        fast = wm.rollout(td.clone())
    assert wm.rollout._fast_path
    wm.rollout._fast_path = False
    try:
        torch.manual_seed(3)
        with torch.no_grad():
            slow = wm.rollout(td.clone())
    finally:
        wm.rollout._fast_path = True
    for key in [("next", "belief"), ("next", "posterior_logits")]:
        torch.testing.assert_close(fast[key][:, 0], slow[key][:, 0])


def test_bad_configuration_is_rejected():
    with pytest.raises(ValueError, match="integration"):
        ContextWorldModel((OBS,), ACT, size="tiny", integration="sideways", context_dim=8)
    with pytest.raises(ValueError, match="context_dim"):
        ContextWorldModel((OBS,), ACT, size="tiny", integration="deep", context_dim=0)
    with pytest.raises(ValueError, match=r"unknown shallow_input 'gru'; allowed values are \['posterior', 're"):
        ContextWorldModel((OBS,), ACT, size="tiny", integration="shallow", context_dim=8, shallow_input="gru")
    with pytest.raises(ValueError, match="integration='deep' has its own placement"):
        ContextWorldModel((OBS,), ACT, size="tiny", integration="deep", context_dim=8, shallow_input="recurrence")
    with pytest.raises(ValueError, match="allowed presets"):
        get_preset("huge")
    with pytest.raises(ValueError, match="divisible"):
        get_preset("tiny", deter=30)


def test_pixel_world_model_shapes():
    wm = ContextWorldModel((3, 64, 64), ACT, size="tiny", integration="shallow", context_dim=CTX, obs_key="pixels")
    td = TensorDict(
        {
            "state": torch.zeros(2, 3, wm.size.state_dim),
            "belief": torch.zeros(2, 3, wm.size.deter),
            "action": torch.zeros(2, 3, ACT),
            "is_init": torch.zeros(2, 3, 1, dtype=torch.bool),
            "next": {"pixels": torch.rand(2, 3, 3, 64, 64), "context_embedding": torch.randn(2, 3, CTX)},
        },
        [2, 3],
    )
    with torch.no_grad():
        out = wm(td)
    assert out["next", "reco_pixels"].shape == (2, 3, 3, 64, 64)
    assert wm.embed(td["next", "pixels"]).shape == (2, 3, wm.embed_dim)


def test_parameter_overhead_is_the_context_pieces_only():
    from torchrl_dali.envs import make_env

    env = make_env("walker-walk")
    count = lambda params: sum(p.numel() for p in params)  # noqa: E731
    dr = make_agent("dreamer-dr", env, size="tiny")
    dali = make_agent("dali-s", env, size="tiny")
    extra_posterior_input = CTX * dali.size.hidden  # the posterior's first layer reads [e, ĉ]
    assert count(dali.param_groups["world_model"]) == count(dr.param_groups["world_model"]) + extra_posterior_input
    assert count(dali.param_groups["actor"]) == count(dr.param_groups["actor"])
    assert count(dali.param_groups["context"]) > 0 and not dr.param_groups["context"]


def _dv3_kwargs():
    return dict(kl_mode="separate", unimix=0.01, free_bits=1.0, lambda_continue=1.0)


def _loss_sample(batch=2, time=9, seed=0):
    g = torch.Generator().manual_seed(seed)
    return TensorDict(
        {
            "observation": torch.randn(batch, time, OBS, generator=g),
            "action": torch.rand(batch, time, ACT, generator=g),
            "is_init": torch.zeros(batch, time, 1, dtype=torch.bool),
            "next": {
                "observation": torch.randn(batch, time, OBS, generator=g),
                "reward": torch.rand(batch, time, 1, generator=g),
                "done": torch.zeros(batch, time, 1, dtype=torch.bool),
                "terminated": torch.zeros(batch, time, 1, dtype=torch.bool),
            },
        },
        [batch, time],
    )


def test_loss_without_context_is_torchrls_model_loss(models):
    from torchrl.objectives import DreamerV3ModelLoss

    from torchrl_dali.objectives.world_model_loss import DALIWorldModelLoss

    wm = models["none"]
    ours, theirs = DALIWorldModelLoss(wm, **_dv3_kwargs()), DreamerV3ModelLoss(wm, **_dv3_kwargs())
    assert isinstance(ours, DreamerV3ModelLoss)
    for loss in (ours, theirs):
        loss.set_keys(pixels="observation", reco_pixels="reco_observation")
    sample = _loss_sample()
    sample.set("state", torch.zeros(2, 9, wm.size.state_dim))
    sample.set("belief", torch.zeros(2, 9, wm.size.deter))
    torch.manual_seed(0)
    a, _ = ours(sample.clone())
    torch.manual_seed(0)
    b, _ = theirs(sample.clone())
    assert set(a.keys()) == set(b.keys())
    for key in a.keys():
        torch.testing.assert_close(a[key], b[key])


@pytest.mark.parametrize("integration", ["shallow", "deep"])
def test_set_keys_with_nested_keys(integration):
    from torchrl_dali.modules.context_encoder import ContextEncoder
    from torchrl_dali.modules.context_source import InferredContext
    from torchrl_dali.modules.cross_modal import CrossModalMaps
    from torchrl_dali.modules.forward_model import ForwardModel
    from torchrl_dali.objectives.world_model_loss import DALIWorldModelLoss

    def build(prefix):
        key = (lambda name: (prefix, name)) if prefix else (lambda name: name)
        torch.manual_seed(0)
        wm = ContextWorldModel(
            (OBS,),
            ACT,
            size="tiny",
            integration=integration,
            context_dim=CTX,
            obs_key=key("observation"),
            action_key=key("action"),
            reset_key=key("is_init"),
            context_key=key("context_embedding"),
        )
        loss = DALIWorldModelLoss(
            wm,
            context=InferredContext(ContextEncoder(OBS + ACT, CTX, hidden=16), window=4),
            forward_model=ForwardModel(OBS, ACT, CTX, hidden=16),
            cross_maps=CrossModalMaps(CTX, wm.size.state_dim),
            lambda_cross=1.0,
            **_dv3_kwargs(),
        )
        loss.set_keys(
            pixels=key("observation"),
            reco_pixels="reco_observation",
            observation=key("observation"),
            action=key("action"),
            is_init=key("is_init"),
        )
        return loss

    flat, nested = build(None), build("agent")
    nested.load_state_dict(flat.state_dict())
    sample = _loss_sample()
    moved = sample.clone()
    for name in ("observation", "action", "is_init"):
        moved.set(("agent", name), moved.pop(name))
    moved.set(("next", "agent", "observation"), moved.pop(("next", "observation")))
    torch.manual_seed(0)
    a, _ = flat(sample)
    torch.manual_seed(0)
    b, out = nested(moved)
    assert ("next", "agent", "context_embedding") in out.keys(True)
    assert {"loss_forward_dynamics", "loss_cross_z", "loss_cross_context"} <= set(a.keys())
    for key in a.keys():
        torch.testing.assert_close(a[key], b[key])
