"""benchmarks/soak_resume.py, small: a run killed twice with kill -9 and auto-resumed ends as the uninterrupted one;
and its comparison notices a changed log row, weight or replay step."""

import importlib.util
import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch

SCRIPT = Path(__file__).resolve().parents[1] / "benchmarks" / "soak_resume.py"


def _script():
    spec = importlib.util.spec_from_file_location("soak_resume", SCRIPT)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


@pytest.mark.slow
def test_two_kills_and_resumes_end_as_the_uninterrupted_run(tmp_path):
    env = dict(os.environ, OMP_NUM_THREADS="1")
    command = [sys.executable, str(SCRIPT), "--kills", "2", "--total-steps", "160", "--workdir", str(tmp_path)]
    result = subprocess.run(command, capture_output=True, text=True, env=env, timeout=1500)
    out = result.stdout
    assert result.returncode == 0, out + result.stderr
    for line in ("weights: match", "replay: match (160 steps)", "logs: match", "PASS: weights, replay and logs"):
        assert line in out, out
    assert len([row for row in out.splitlines() if row.strip().split(" ")[0] in ("1", "2")]) == 2, out  # the kills

    # The comparison is not vacuous: a changed log row, weight or replay step is reported.
    soak = _script()
    straight, killed = tmp_path / "straight", tmp_path / "killed"
    returns = killed / "logs" / "scalars" / "train" / "episode_return.csv"
    returns.write_text(returns.read_text().replace(",", ",1", 1))
    state_path = killed / "checkpoints" / "state.pt"
    state = torch.load(state_path, weights_only=True)
    name = next(iter(state["modules"]))
    state["modules"][name] = state["modules"][name] + 1
    torch.save(state, state_path)
    chunk = sorted((killed / "checkpoints" / "replay").glob("chunk_*.pt"))[-1]
    data = torch.load(chunk, weights_only=True)
    data["data"]["action"] = data["data"]["action"] * 0.5
    torch.save(data, chunk)
    results = soak.compare(straight, killed)
    assert results["logs"] == "differ: ['train/episode_return.csv']", results
    assert results["weights"].startswith("1 tensors differ"), results
    assert results["replay"] == "differs in ['action']", results
