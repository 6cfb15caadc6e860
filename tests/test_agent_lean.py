"""``Agent.lean``: one switch for every lean evaluation path, and a whole update that does not depend on it."""

import pytest
import torch
from tensordict import TensorDict

from torchrl_dali.agent import make_agent
from torchrl_dali.envs import make_env

OBS, ACT = 24, 6
TIGHT = {"rtol": 1e-9, "atol": 1e-10}


def _sample(batch: int, time: int) -> TensorDict:
    g = torch.Generator().manual_seed(0)
    obs = torch.randn(batch, time + 1, OBS, generator=g, dtype=torch.float64)
    is_init = torch.zeros(batch, time, 1, dtype=torch.bool)
    done = torch.zeros(batch, time, 1, dtype=torch.bool)
    is_init[:, time // 2], done[:, time // 2 - 1] = True, True
    f64 = {"dtype": torch.float64}
    context = {
        "gravity": torch.full((batch, time, 1), 7.0, **f64),
        "actuator_strength": torch.full((batch, time, 1), 0.8, **f64),
    }
    return TensorDict(
        {
            "observation": obs[:, :-1],
            "action": torch.rand(batch, time, ACT, generator=g, dtype=torch.float64) * 2 - 1,
            "is_init": is_init,
            "context": context,
            "next": {
                "observation": obs[:, 1:],
                "reward": torch.rand(batch, time, 1, generator=g, dtype=torch.float64),
                "done": done,
                "terminated": torch.zeros(batch, time, 1, dtype=torch.bool),
                "context": dict(context),
            },
        },
        [batch, time],
    )


def _paths(agent) -> dict:
    """Which evaluation each piece of the next update will run."""
    return {
        "posterior rollout": agent.world_model.rollout.uses_lean_path(),
        "imagined prior": agent.actor_loss.imagination.lean,
        "actor": agent.actor_loss.lean_actor() is not None,
        "value loss": agent.value_loss.lean,
    }


#: On CUDA (other kernels, other summation orders) the two paths are held to float32's default tolerance.
DEVICES = [pytest.param("cpu", id="cpu"), pytest.param("cuda", id="cuda", marks=pytest.mark.cuda)]
CUDA_TOLERANCE = {"rtol": 1.3e-6, "atol": 1e-5}


@pytest.mark.parametrize("device", DEVICES)
@pytest.mark.parametrize("name", ["dali-s-x", "dali-d", "crssm-d"])
def test_agent_lean_switches_every_path_and_keeps_the_update(name, device, float64_rms_norm):
    torch.manual_seed(0)
    tolerance = TIGHT if device == "cpu" else CUDA_TOLERANCE
    agent = make_agent(name, make_env("walker-walk"), size="tiny", window=4, imagination_starts=16, device=device)
    with torch.no_grad():  # non-trivial rewards and values
        for net in (agent.world_model.nets.reward, agent.critic.module[0].module):
            for p in net.parameters():
                p.normal_(0, 0.1)
    modules = [agent.world_model_loss, agent.actor_loss, agent.value_loss]
    for module in modules:
        module.double().eval()  # eval: the running token statistics stay put between the two updates
    params = [p for group in agent.param_groups.values() for p in group]
    sample = _sample(3, agent.sample_length(8)).to(device)

    results = {}
    for lean in (False, True):
        agent.lean = lean
        assert agent.lean is lean
        assert _paths(agent) == dict.fromkeys(_paths(agent), lean)
        saved = {k: v.clone() for k, v in agent.actor_loss.retnorm.state_dict().items()}
        for p in params:
            p.grad = None
        torch.manual_seed(1)
        losses = agent.forward_backward(sample)
        agent.actor_loss.retnorm.load_state_dict(saved)
        results[lean] = (losses, [p.grad.clone() if p.grad is not None else None for p in params])

    (reference, ref_grads), (lean, lean_grads) = results[False], results[True]
    assert sorted(reference.keys()) == sorted(lean.keys())
    for key in reference.keys():
        assert lean[key].device == agent.device
        torch.testing.assert_close(lean[key], reference[key], **tolerance, msg=lambda m, key=key: f"{key}: {m}")
    assert sum(g is not None and bool(g.abs().sum() > 0) for g in ref_grads) > 0.9 * len(params)
    for p, a, b in zip(params, lean_grads, ref_grads, strict=True):
        assert (a is None) == (b is None)
        if a is not None:
            torch.testing.assert_close(a, b, **tolerance, msg=lambda m, shape=tuple(p.shape): f"grad {shape}: {m}")


def test_agent_lean_is_a_config_field_and_a_training_override():
    from torchrl_dali.training.config import make_config

    env = make_env("walker-walk")
    assert make_agent("dali-s-x", env, size="tiny", window=4).lean
    agent = make_agent("dali-s-x", env, size="tiny", window=4, lean=False)
    assert not agent.lean and not any(_paths(agent).values())
    assert make_config("dali-s-x", "walker-walk", preset="cpu", overrides=["agent.lean=false"]).agent.lean is False


@pytest.mark.slow
def test_compiled_update_equals_eager_where_it_is_deterministic():
    """``Agent.compile("update")`` (the whole forward + backward) traces through the lean paths' autograd Functions.

    Its random draws differ from eager mode, so it is compared where an update is deterministic: L_FD and the
    context group's gradients (dali-s: no L_cross, so nothing random reaches φ); the other losses must be finite.
    The graph is TorchDynamo's and AOTAutograd's (``backend="aot_eager"``), run without inductor's code
    generation: inductor's C++ compile of the whole update took 4-11 minutes on a 2-core CPU, most of the
    suite's time; ``tests/test_fused_rssm.py`` compiles a lean step with inductor.
    """
    torch.manual_seed(0)
    agent = make_agent(
        "dali-s",
        make_env("walker-walk"),
        size="tiny",
        window=4,
        horizon=3,
        imagination_starts=8,
    )
    agent.world_model_loss.eval()  # the running statistics stay put between the two passes
    sample = _sample(2, agent.sample_length(6)).apply(lambda x: x.float() if x.is_floating_point() else x)
    context = agent.param_groups["context"]

    def context_grads(fn):
        for group in agent.param_groups.values():
            for p in group:
                p.grad = None
        losses = fn(sample)
        return losses, [p.grad.clone() for p in context]

    eager_losses, eager_grads = context_grads(agent.forward_backward)
    agent.compile("update", backend="aot_eager")
    compiled_losses, compiled_grads = context_grads(agent._forward_backward_fn)
    assert sorted(compiled_losses.keys()) == sorted(eager_losses.keys())
    assert all(bool(torch.isfinite(value).all()) for value in compiled_losses.values())
    torch.testing.assert_close(compiled_losses["loss_forward_dynamics"], eager_losses["loss_forward_dynamics"])
    assert any(bool(g.abs().sum() > 0) for g in eager_grads)
    for a, b in zip(compiled_grads, eager_grads, strict=True):
        torch.testing.assert_close(a, b, rtol=1e-4, atol=1e-6)


def test_a_run_compiles_its_agent_only_when_asked(monkeypatch):
    from torchrl_dali.agent import Agent
    from torchrl_dali.training.config import make_config
    from torchrl_dali.training.loop import build_agent

    scopes = []
    monkeypatch.setattr(Agent, "compile", lambda self, scope="steps", **kwargs: scopes.append(scope))
    env = make_env("walker-walk")
    build_agent(make_config("dali-s-x", "walker-walk", preset="test"), env)
    assert scopes == []
    build_agent(make_config("dali-s-x", "walker-walk", preset="test", overrides=["compile=update"]), env)
    assert scopes == ["update"]
    allowed = r"\['none', 'steps', 'update', 'update\+cudagraphs'\]"
    with pytest.raises(ValueError, match=rf"unknown compile 'graph'; allowed values are {allowed}"):
        make_config("dali-s-x", "walker-walk", preset="test", overrides=["compile=graph"])
