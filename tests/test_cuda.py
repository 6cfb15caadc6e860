"""On a CUDA device (skipped without one; ``pytest -m cuda`` selects these and the ``cuda`` cases of
tests/test_rollout_backend.py and tests/test_gradient_rules.py): a short training run of the command line, its
checkpoint read on the CPU and evaluated on both devices, and the CUDA-graphed update."""

import json
import subprocess
import sys

import pytest
import torch
from tensordict import TensorDict

from torchrl_dali.agent import make_agent
from torchrl_dali.envs import make_env
from torchrl_dali.testing import random_sequences

pytestmark = pytest.mark.cuda

OBS, ACT = 24, 6


@pytest.fixture(scope="module")
def cuda_run(tmp_path_factory):
    """A few hundred updated steps of ``torchrl-dali train --preset cpu --set device=cuda`` (1,500 env steps,
    1,000 of them the random prefill, then 125 updates), with its final zero-shot evaluation."""
    run_dir = tmp_path_factory.mktemp("cuda_run")
    command = [
        sys.executable,
        "-m",
        "torchrl_dali",
        "train",
        "--variant",
        "dali-s-x",
        "--task",
        "walker-walk",
        "--preset",
        "cpu",
        "--set",
        "device=cuda",
        "--set",
        "total_steps=1500",
        "--set",
        "progress=false",
        "--run-dir",
        str(run_dir),
    ]
    result = subprocess.run(command, capture_output=True, text=True, timeout=400)
    assert result.returncode == 0, result.stderr[-3000:]
    return run_dir


def test_training_on_cuda_runs_and_checkpoints(cuda_run):
    config = json.loads((cuda_run / "config.json").read_text())
    assert config["device"] == "cuda"
    state = torch.load(cuda_run / "checkpoints" / "state.pt", weights_only=True)  # as saved, on the GPU
    assert state["counters"]["env_steps"] == 1500 and state["counters"]["updates"] >= 100
    devices = {v.device.type for v in TensorDict(state["modules"]).values(True, True)}
    assert devices == {"cuda"}
    assert "cuda" in state["rng"]  # the CUDA generator's state is part of the checkpoint


def test_a_cuda_checkpoint_loads_and_evaluates_on_the_cpu_and_on_cuda(cuda_run):
    from torchrl_dali.evaluation.rollouts.runs import load_run
    from torchrl_dali.evaluation.rollouts.zero_shot import evaluate

    on_cpu = load_run(cuda_run)
    on_gpu = load_run(cuda_run, device="cuda")
    assert on_cpu.agent.device == torch.device("cpu") and on_gpu.agent.device.type == "cuda"
    gpu_weights = on_gpu.agent.world_model_loss.state_dict()
    for key, value in on_cpu.agent.world_model_loss.state_dict().items():
        torch.testing.assert_close(value, gpu_weights[key].cpu(), rtol=0, atol=0)
    for run in (on_cpu, on_gpu):  # a CUDA agent acts in CPU envs (each step cast to its device and back)
        results = evaluate(run.agent, "walker-walk", "default", episodes=1, max_episode_steps=50, seed=3)
        assert 0 <= results[0].mean <= 50  # dm_control rewards lie in [0, 1]
    obs = torch.randn(7, OBS)
    with torch.no_grad():  # the same weights on both devices compute the same (deterministic) embedding
        torch.testing.assert_close(
            on_gpu.agent.world_model.embed(obs.cuda()).cpu(), on_cpu.agent.world_model.embed(obs), rtol=1e-4, atol=1e-5
        )


@pytest.mark.slow
def test_the_cuda_graphed_update_equals_eager_where_it_is_deterministic():
    """As tests/test_rollout_backend.py's compiled test: random draws differ, L_FD and the context grads must not."""
    torch.manual_seed(0)
    agent = make_agent(
        "dali-s", make_env("walker-walk"), size="tiny", window=4, horizon=3, imagination_starts=8, device="cuda"
    )
    agent.world_model_loss.eval()
    sample = random_sequences(2, agent.sample_length(6), obs_dim=OBS, action_dim=ACT, context=False).to("cuda")
    context = agent.param_groups["context"]
    eager = agent.forward_backward(sample)
    eager_grads = [p.grad.clone() for p in context]
    agent.compile("update+cudagraphs", warmup=3)
    for _ in range(5):  # 2 compiled calls, the capture, 2 replays
        graphed = agent._forward_backward_fn(sample)
        torch.testing.assert_close(graphed["loss_forward_dynamics"], eager["loss_forward_dynamics"])
        for a, b in zip([p.grad for p in context], eager_grads, strict=True):
            torch.testing.assert_close(a, b, rtol=1e-4, atol=1e-6)
    assert all(bool(torch.isfinite(v).all()) for v in graphed.values())
    before = [p.detach().clone() for p in agent.param_groups["world_model"]]
    optimizer = agent.optimizer()
    agent.update(sample, optimizer)
    assert any(not torch.equal(a, b) for a, b in zip(agent.param_groups["world_model"], before, strict=True))
