"""Agent options on TorchRL's path: the recurrence backend, old configs' retired keys, opt-in compilation."""

import pytest
import torch
from tensordict import TensorDict

from torchrl_dali.agent import make_agent
from torchrl_dali.envs import make_env
from torchrl_dali.training.config import TrainConfig, make_config

OBS, ACT = 24, 6


def _sample(batch: int, time: int, boundary: int | None = None) -> TensorDict:
    g = torch.Generator().manual_seed(0)
    obs = torch.randn(batch, time + 1, OBS, generator=g, dtype=torch.float64)
    is_init = torch.zeros(batch, time, 1, dtype=torch.bool)
    done = torch.zeros(batch, time, 1, dtype=torch.bool)
    boundary = time // 2 if boundary is None else boundary
    is_init[:, boundary], done[:, boundary - 1] = True, True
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


def test_rollout_backend_is_a_config_field_and_a_training_override():
    env = make_env("walker-walk")
    agent = make_agent("dali-d", env, size="tiny", window=4, rollout_backend="loop")
    assert agent.config.rollout_backend == "loop" and agent.world_model.rollout_backend == "loop"
    default = make_agent("dali-d", env, size="tiny", window=4)
    assert default.config.rollout_backend == "fused" and default.world_model.rollout_backend == "fused"
    scan = make_agent("dali-d", env, size="tiny", window=4, rollout_backend="scan")
    assert scan.world_model.rollout_backend == "scan"
    assert scan.world_model.rollout._scan_fn is not None  # TorchRL's compile_rollout("scan") chose its scan
    assert agent.world_model.rollout._scan_fn is None
    config = make_config("dali-s-x", "walker-walk", preset="cpu", overrides=["agent.rollout_backend=scan"])
    assert config.agent.rollout_backend == "scan"


def test_a_bad_rollout_backend_is_refused_naming_the_allowed_ones():
    allowed = r"allowed values are \['loop', 'scan', 'fused'\]"
    with pytest.raises(ValueError, match=rf"unknown agent.rollout_backend 'triton'; {allowed}"):
        make_config("dali-s-x", "walker-walk", preset="test", overrides=["agent.rollout_backend=triton"])
    with pytest.raises(ValueError, match=rf"unknown rollout_backend 'lean'; {allowed}"):
        make_agent("dali-s-x", make_env("walker-walk"), size="tiny", window=4, rollout_backend="lean")


def test_an_old_config_with_the_retired_lean_key_loads():
    config = make_config("dali-s-x", "walker-walk", preset="test")
    for lean in (True, False):
        old = config.to_dict()
        old["agent"] = {**old["agent"], "lean": lean}
        del old["agent"]["rollout_backend"]
        loaded = TrainConfig.from_dict(old)
        assert loaded.differences(config) == {}
    with pytest.raises(ValueError, match="unknown agent key 'leen'"):
        TrainConfig.from_dict({**config.to_dict(), "agent": {**config.to_dict()["agent"], "leen": True}})


@pytest.mark.slow
def test_compiled_update_equals_eager_where_it_is_deterministic():
    """``Agent.compile("update")`` (the whole forward + backward) traces TorchRL's modules and our losses.

    Its random draws differ from eager mode, so it is compared where an update is deterministic: L_FD and the
    context group's gradients (dali-s: no L_cross, so nothing random reaches φ); the other losses must be finite.
    The graph is TorchDynamo's and AOTAutograd's (``backend="aot_eager"``), run without inductor's code
    generation: inductor's C++ compile of the whole update took 4-11 minutes on a 2-core CPU, most of the
    suite's time; ``tests/test_contextual_rssm.py`` compiles TorchRL's scan rollout with inductor.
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
    # The episode ends after the second world-model step: L_FD's held ĉ (the default) has two transitions.
    sample = _sample(2, agent.sample_length(6), boundary=6).apply(lambda x: x.float() if x.is_floating_point() else x)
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
