"""Imagination from a random subset of start states (``imagination_starts``)."""

import pytest
import torch
from tensordict import TensorDict

from torchrl_dali.agent import make_agent
from torchrl_dali.envs import make_env
from torchrl_dali.testing import random_sequences
from torchrl_dali.training.config import make_config

K, L, B, OBS, ACT = 6, 8, 3, 24, 6


def _check(agent, losses, term, gets, none):
    """Backpropagates ``term`` alone: the ``gets`` groups get a non-zero gradient, the ``none`` groups none."""
    for params in agent.param_groups.values():
        for p in params:
            p.grad = None
    losses[term].backward(retain_graph=True)
    norms = {
        group: [0.0 if p.grad is None else float(p.grad.abs().sum()) for p in agent.param_groups[group]]
        for group in gets + none
    }
    for group in gets:
        assert any(n > 0 for n in norms[group]), f"{agent.variant.name}: {term} must train {group}"
    for group in none:
        assert all(n == 0 for n in norms[group]), f"{agent.variant.name}: {term} must not touch {group}"


@pytest.fixture(scope="module")
def env():
    return make_env("walker-walk")


def _output(agent, batch: int, time: int) -> TensorDict:
    """A fake world-model output whose posterior states are all distinct (belief[..., 0] numbers them)."""
    size = agent.size
    belief = torch.randn(batch, time, size.deter)
    belief[..., 0] = torch.arange(batch * time, dtype=torch.float).reshape(batch, time)
    nxt = {"state": torch.randn(batch, time, size.state_dim), "belief": belief}
    if agent.variant.deep:
        nxt["context_embedding"] = torch.randn(batch, time, agent.world_model.context_dim)
    return TensorDict({"next": nxt}, [batch, time])


@pytest.mark.parametrize("name", ["dreamer-dr", "dali-d-x"])
def test_imagination_starts_is_a_random_subset_without_replacement(name, env):
    agent = make_agent(name, env, size="tiny", window=K, imagination_starts=5)
    output = _output(agent, 4, 3)
    agent.actor_loss.imagination_starts = None  # the default keeps every state (DreamerV3)
    full = agent.actor_loss.start_states(output)
    assert full.shape == (12,)
    agent.actor_loss.imagination_starts = 5
    starts = [agent.actor_loss.start_states(output) for _ in range(2)]
    for start in starts:
        assert start.shape == (5,)
        index = start["belief"][:, 0].long()
        assert index.unique().numel() == 5  # no state twice
        for key in start.keys():  # each row is the full set's row of that number, every entry with it
            torch.testing.assert_close(start[key], full[key][index], rtol=0, atol=0)
    assert not torch.equal(starts[0]["belief"][:, 0], starts[1]["belief"][:, 0])  # drawn anew at each call
    agent.actor_loss.imagination_starts = 50  # more than the sample holds: all of them
    assert agent.actor_loss.start_states(output).shape == (12,)


@pytest.mark.parametrize("bad", [0, -3, 2.5, True, "8"])
def test_imagination_starts_rejects_bad_values(bad, env):
    with pytest.raises(ValueError, match=r"imagination_starts.*positive integer"):
        make_agent("dreamer-dr", env, size="tiny", imagination_starts=bad)


@pytest.mark.parametrize("name", ["dreamer-dr", "dali-s-x", "dali-d-x"])
def test_subset_imagination_keeps_the_gradient_rules_and_its_size(name, env):
    torch.manual_seed(0)
    agent = make_agent(name, env, size="tiny", window=K, horizon=4, imagination_starts=7)
    sample = random_sequences(B, agent.sample_length(L), obs_dim=OBS, action_dim=ACT, boundary=5)
    imagined_shapes = []
    imagine = agent.actor_loss.imagine

    def recording(start):
        imagined = imagine(start)
        imagined_shapes.append(tuple(imagined.shape))
        return imagined

    agent.actor_loss.imagine = recording
    losses = agent.losses(sample)
    assert imagined_shapes == [(7, 4)]
    _check(agent, losses, "loss_actor", gets=["actor"], none=["world_model", "context", "critic"])
    _check(agent, losses, "loss_value", gets=["critic"], none=["world_model", "context", "actor"])


def test_cpu_preset_imagines_from_a_subset_and_it_can_be_turned_off():
    cfg = make_config("dali-s-x", "walker-walk", preset="cpu")
    assert cfg.agent.imagination_starts is not None
    assert cfg.agent.imagination_starts < cfg.batch_size * cfg.sequence_length
    assert make_config("dali-s-x", "walker-walk").agent.imagination_starts is None  # the paper's setting
    off = make_config("dali-s-x", "walker-walk", preset="cpu", overrides=["agent.imagination_starts=none"])
    assert off.agent.imagination_starts is None
    n = make_config("dali-s-x", "walker-walk", preset="cpu", overrides=["agent.imagination_starts=64"])
    assert n.agent.imagination_starts == 64
