"""Device choices, checked on the CPU: the device check, ``Agent.to``, the whole update and one acting step on
the ``meta`` device (a stray CPU tensor makes an op fail there, as it would on a GPU), checkpoints whose tensors
were saved on CUDA read on a CPU machine, and the CUDA random states of a checkpoint."""

import json

import pytest
import torch
from tensordict import TensorDict

from torchrl_dali.agent import make_agent
from torchrl_dali.devices import resolve_device
from torchrl_dali.envs import make_env
from torchrl_dali.testing import random_sequences
from torchrl_dali.training.config import make_config

OBS, ACT = 24, 6


@pytest.fixture
def no_cuda(monkeypatch):
    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)


@pytest.fixture
def swap_params():
    # cpu -> meta cannot move a parameter's data in place: swap it, so the Parameter objects survive the move.
    before = torch.__future__.get_swap_module_params_on_conversion()
    torch.__future__.set_swap_module_params_on_conversion(True)
    yield
    torch.__future__.set_swap_module_params_on_conversion(before)


def test_cuda_without_cuda_is_a_clear_error_before_any_work(no_cuda, tmp_path):
    with pytest.raises(ValueError, match=r"device 'cuda' is not available: CUDA is not available"):
        resolve_device("cuda")
    with pytest.raises(ValueError, match=r"device 'cuda:1' is not available: CUDA is not available"):
        make_config("dali-s-x", "walker-walk", preset="test", overrides=["device=cuda:1"])
    with pytest.raises(ValueError, match=r"invalid device 'gpu'"):
        make_config("dali-s-x", "walker-walk", preset="test", overrides=["device=gpu"])
    allowed = r"allowed device types are \['cpu', 'cuda', 'mps'\]"
    with pytest.raises(ValueError, match=rf"unsupported device 'meta'; {allowed}"):
        make_config("dali-s-x", "walker-walk", preset="test", overrides=["device=meta"])
    with pytest.raises(ValueError, match=r"compile='update\+cudagraphs' needs a CUDA device"):
        make_config("dali-s-x", "walker-walk", preset="test", overrides=["compile=update+cudagraphs"])
    with pytest.raises(ValueError, match=r"device 'cuda' is not available"):
        make_agent("dreamer-dr", make_env("walker-walk"), size="tiny", window=4, device="cuda")
    assert resolve_device("cpu") == torch.device("cpu")


def test_cudagraphs_need_the_agent_on_cuda():
    agent = make_agent("dreamer-dr", make_env("walker-walk"), size="tiny", window=4)
    with pytest.raises(ValueError, match=r"'update\+cudagraphs' records CUDA graphs: the agent is on 'cpu'"):
        agent.compile("update+cudagraphs")
    assert agent._forward_backward_fn is None


def _tensors(tree):
    return [v for v in tree.values(True, True) if isinstance(v, torch.Tensor)]


@pytest.mark.parametrize("name", ["dreamer-dr", "crssm-s", "dali-s-x", "dali-d-x"])
def test_a_whole_update_and_an_acting_step_stay_on_the_agent_device(name, swap_params):
    agent = make_agent(name, make_env("walker-walk"), size="tiny", window=4, imagination_starts=8)
    optimizer_params = [id(p) for group in agent.param_groups.values() for p in group]
    assert agent.to("meta") is agent and agent.device == torch.device("meta")
    assert [id(p) for group in agent.param_groups.values() for p in group] == optimizer_params
    everything = agent.modules()
    assert {t.device.type for t in [*everything.parameters(), *everything.buffers()]} == {"meta"}
    optimizer = agent.optimizer()
    losses = agent.update(
        random_sequences(2, agent.sample_length(6), obs_dim=OBS, action_dim=ACT).to("meta"), optimizer
    )
    assert {t.device.type for t in _tensors(losses)} == {"meta"}
    grads = [p.grad for group in agent.param_groups.values() for p in group if p.grad is not None]
    assert len(grads) > 0.9 * len(optimizer_params) and {g.device.type for g in grads} == {"meta"}
    moments = [v for state in optimizer.state.values() for k, v in state.items() if k != "step"]  # (step: CPU)
    assert moments and {m.device.type for m in moments} == {"meta"}

    td = TensorDict({"observation": torch.randn(3, OBS), "is_init": torch.ones(3, 1, dtype=torch.bool)}, [3])
    td.update(agent.policy.primer_spec().zero((3,)))
    if agent.policy.context is not None and not agent.policy.inferred:
        td["context"] = {"gravity": torch.full((3, 1), 7.0), "actuator_strength": torch.ones(3, 1)}
    out = agent.policy(td.to("meta"))
    assert {t.device.type for t in _tensors(out)} == {"meta"}
    assert out["action"].shape == (3, ACT)


def test_agent_to_refuses_to_leave_parameters_behind():
    # Without the swap, cpu -> meta makes new Parameter objects: param_groups (and optimizers) would miss them.
    agent = make_agent("dreamer-dr", make_env("walker-walk"), size="tiny", window=4)
    with pytest.raises(RuntimeError, match=r"Agent.to\('meta'\) left parameters behind: \['world_model"):
        agent.to("meta")


def _forge_cuda_locations(path, monkeypatch):
    """Rewrites a torch file so that every storage says it was saved on ``cuda:0``: a GPU run's checkpoint."""
    state = torch.load(path, weights_only=True)
    with monkeypatch.context() as m:
        m.setattr(torch.serialization, "location_tag", lambda storage: "cuda:0")
        torch.save(state, path)


def test_a_cuda_checkpoint_loads_on_a_cpu_machine(tmp_path, monkeypatch, no_cuda):
    from torchrl_dali.evaluation.rollouts.runs import load_run
    from torchrl_dali.training.checkpoint import CheckpointManager
    from torchrl_dali.training.loop import Training

    cfg = make_config("dali-s-x", "walker-walk", preset="test", overrides=["total_steps=80"])
    Training(cfg, tmp_path).run()
    state_path = tmp_path / "checkpoints" / "state.pt"
    config = json.loads((tmp_path / "config.json").read_text())
    config["device"] = "cuda"  # as a GPU run writes it
    (tmp_path / "config.json").write_text(json.dumps(config))
    state = torch.load(state_path, weights_only=True)
    state["config"]["device"] = "cuda"
    state["rng"]["cuda"] = [torch.zeros(16, dtype=torch.uint8)]  # a CUDA generator's state
    torch.save(state, state_path)
    _forge_cuda_locations(state_path, monkeypatch)
    with pytest.raises(RuntimeError, match="CUDA"):  # what a plain torch.load does with it here
        torch.load(state_path, weights_only=True)

    loaded = CheckpointManager(tmp_path / "checkpoints").load()
    assert {t.device.type for t in _tensors(TensorDict(loaded["modules"]))} == {"cpu"}
    run = load_run(tmp_path)
    assert run.config.device == "cuda" and run.agent.device == torch.device("cpu")
    for key, value in run.agent.world_model_loss.state_dict().items():
        torch.testing.assert_close(value, loaded["modules"][f"world_model_loss.{key}"], rtol=0, atol=0)
    with pytest.raises(ValueError, match="device 'cuda' is not available"):  # evaluating it there is not
        load_run(tmp_path, device="cuda")


def test_rng_states_of_a_gpu_run_restore_their_cpu_streams_without_cuda(no_cuda):
    from torchrl_dali.training.env_state import capture_rng, restore_rng

    state = capture_rng()
    assert "cuda" not in state  # CUDA unused here: nothing to record
    expected = torch.rand(3)
    state["cuda"] = [torch.zeros(16, dtype=torch.uint8)]
    restore_rng(state)
    torch.testing.assert_close(torch.rand(3), expected, rtol=0, atol=0)
