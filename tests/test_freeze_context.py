"""``agent.freeze_context``: the context group keeps its initial weights (the authors' published code)."""

import re

import pytest
import torch

from torchrl_dali.agent import make_agent
from torchrl_dali.envs import make_env
from torchrl_dali.evaluation.rollouts.runs import initial_context_encoder, load_run
from torchrl_dali.modules.variants import VARIANTS
from torchrl_dali.training.config import make_config
from torchrl_dali.training.loop import Training

from .test_gradient_rules import B, K, L, synthetic_sample

LEARNED = [name for name, v in VARIANTS.items() if v.learns_context]


@pytest.fixture(scope="module")
def env():
    return make_env("walker-walk")


def _agent(name, env, **overrides):
    torch.manual_seed(0)
    return make_agent(name, env, size="tiny", window=K, horizon=4, **overrides)


@pytest.mark.parametrize("name", LEARNED)
def test_the_context_group_gets_no_gradient_and_every_other_group_trains(name, env):
    frozen, trained = _agent(name, env, freeze_context=True), _agent(name, env)
    # Seed for seed, the same initial weights: the ablation differs from the variant only in training φ.
    for (key, p), q in zip(frozen.modules().state_dict().items(), trained.modules().state_dict().values()):
        assert torch.equal(p, q), key
    sample = synthetic_sample(B, frozen.sample_length(L), boundary=5)
    values = {}
    for agent in (frozen, trained):
        torch.manual_seed(1)
        losses = agent.forward_backward(sample)
        values[agent is frozen] = losses
    for key in values[False].keys():  # the loss values (L_FD, L_cross included) are the variant's
        torch.testing.assert_close(values[True][key], values[False][key], msg=key)
    assert frozen.param_groups["context"] and all(p.grad is None for p in frozen.param_groups["context"])
    assert any(p.grad is not None and p.grad.abs().sum() > 0 for p in trained.param_groups["context"])
    for group in ("world_model", "actor", "critic"):
        assert any(p.grad is not None and p.grad.abs().sum() > 0 for p in frozen.param_groups[group]), group
    assert [g["name"] for g in frozen.optimizer().param_groups] == ["world_model", "actor", "critic"]
    assert [g["name"] for g in trained.optimizer().param_groups] == ["world_model", "context", "actor", "critic"]


def test_a_frozen_run_trains_the_rest_and_resumes_with_its_initial_encoder(tmp_path):
    cfg = make_config(
        "dali-s-x", "walker-walk", preset="test", overrides=["total_steps=120", "agent.freeze_context=true"]
    )
    run = Training(cfg, tmp_path)
    context = [p.detach().clone() for p in run.agent.param_groups["context"]]
    world_model = [p.detach().clone() for p in run.agent.param_groups["world_model"]]
    assert run.run()["finished"] and run.counters.updates > 0
    assert all(torch.equal(p, q) for p, q in zip(run.agent.param_groups["context"], context, strict=True))
    assert any(not torch.equal(p, q) for p, q in zip(run.agent.param_groups["world_model"], world_model, strict=True))
    loaded = Training(cfg, tmp_path, resume=True)
    assert not any(p.requires_grad for p in loaded.agent.param_groups["context"])
    assert all(torch.equal(p, q) for p, q in zip(loaded.agent.param_groups["context"], context, strict=True))
    # the probe's baseline encoder of a frozen run is the run's own encoder, buffers included
    trained = load_run(tmp_path)
    initial = initial_context_encoder(trained).state_dict()
    for name, value in trained.agent.context.encoder.state_dict().items():
        assert torch.equal(initial[name], value), name


@pytest.mark.parametrize(
    ("name", "overrides", "reason"),
    [
        ("crssm-s", {}, "variant 'crssm-s' has source 'ground_truth' (use a DALI variant)"),
        ("dreamer-dr", {}, "variant 'dreamer-dr' has source 'none' (use a DALI variant)"),
        (
            "dali-s-x",
            {"posterior_context_gradient": True},
            "posterior_context_gradient=True trains φ through the posterior (turn one of them off)",
        ),
    ],
)
def test_an_agent_the_option_cannot_act_on_is_refused(name, overrides, reason, env):
    with pytest.raises(ValueError, match=re.escape(reason)):
        make_agent(name, env, size="tiny", window=K, freeze_context=True, **overrides)
    settings = [f"agent.{key}={str(value).lower()}" for key, value in overrides.items()]
    message = "agent.freeze_context=True keeps the context encoder, forward model and cross-modal maps at their"
    with pytest.raises(ValueError, match=re.escape(message) + ".*" + re.escape(reason)):
        make_config(name, "walker-walk", preset="test", overrides=[*settings, "agent.freeze_context=true"])


def test_a_value_that_is_not_a_bool_is_refused(env):
    with pytest.raises(ValueError, match=re.escape("freeze_context must be True or False, got 1")):
        make_agent("dali-s-x", env, size="tiny", window=K, freeze_context=1)
    with pytest.raises(ValueError, match=re.escape("cannot parse agent.freeze_context='maybe': expected bool")):
        make_config("dali-s-x", "walker-walk", preset="test", overrides=["agent.freeze_context=maybe"])
