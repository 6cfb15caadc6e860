"""benchmarks/gpu_check.py on the CPU: the "no CUDA device" exit, and a dry run of every part at tiny sizes."""

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch

SCRIPT = Path(__file__).resolve().parents[1] / "benchmarks" / "gpu_check.py"


def _run(*args, timeout=400, env=None):
    command = [sys.executable, str(SCRIPT), *args]
    return subprocess.run(command, capture_output=True, text=True, timeout=timeout, env=env)


@pytest.mark.skipif(torch.cuda.is_available(), reason="this machine has a CUDA device")
def test_without_cuda_it_says_so_and_exits_2(tmp_path):
    result = _run("--out", str(tmp_path))
    assert result.returncode == 2, result.stderr[-2000:]
    assert "no CUDA device: torch.cuda.is_available() is False" in result.stdout
    report = json.loads((tmp_path / "gpu_check.json").read_text())
    assert report["selected"] == ["env"] and report["parts"]["env"]["status"] == "ok"
    assert report["parts"]["env"]["cuda_available"] is False
    sys.path.insert(0, str(SCRIPT.parent))
    import gpu_check

    assert report["budget_s"] == gpu_check.GPU_BUDGET  # the default without --cpu-dry-run (benchmarks/README.md)
    assert "no CUDA device" in (tmp_path / "gpu_check.md").read_text()


@pytest.mark.slow
def test_a_cpu_dry_run_runs_every_part_and_writes_one_report(tmp_path):
    env = {k: v for k, v in os.environ.items() if k != "OMP_NUM_THREADS"}  # (the tests set it to 1)
    result = _run("--cpu-dry-run", "--out", str(tmp_path), env=env)
    assert result.returncode == 0, result.stdout[-3000:] + result.stderr[-2000:]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["gpu_check.json", "gpu_check.log", "gpu_check.md"]
    report = json.loads((tmp_path / "gpu_check.json").read_text())
    parts = report["parts"]
    assert report["mode"] == "cpu-dry-run" and list(parts) == ["env", "tests", "update", "compiled", "training"]
    assert {name: part["status"] for name, part in parts.items()} == dict.fromkeys(parts, "ok")
    assert parts["env"]["torch_threads"] == 1  # a dry run's tiny models: one thread unless told otherwise
    assert parts["env"]["render"].startswith("ok: egl, frame (3, 64, 64)")  # pixels need EGL on the GPU machine
    assert parts["tests"]["returncode"] == 0 and "skipped" in parts["tests"]["summary"]  # no CUDA: all skip
    rows = parts["update"]["rows"]
    assert sorted(rows) == ["dali-s-x", "dreamer-dr", "torchrl-dreamer"]
    assert all(row["median_ms"] > 0 for row in rows.values())
    assert parts["update"]["x_dreamer_dr"]["dreamer-dr"] == 1.0
    assert list(parts["compiled"]["rows"]) == ["dali-s-x", "dreamer-dr", "torchrl-dreamer"]
    assert all(row["compiled_ms"] > 0 and row["phase"] == "done" for row in parts["compiled"]["rows"].values())
    training = parts["training"]
    assert training["env_steps"] == 80 and training["updates"] > 0 and training["updates_per_s"] > 0
    text = (tmp_path / "gpu_check.md").read_text()
    assert "## update" in text and "## compiled" in text and "## training" in text


def test_a_part_that_runs_out_of_time_is_killed_and_reported(tmp_path, monkeypatch):
    sys.path.insert(0, str(SCRIPT.parent))
    import gpu_check

    monkeypatch.setitem(gpu_check.DRY_BOXES, "update", 0.5)  # far too short: the part is killed mid-way
    assert gpu_check.main(["--cpu-dry-run", "--parts", "update", "--out", str(tmp_path)]) == 0
    report = json.loads((tmp_path / "gpu_check.json").read_text())
    assert report["parts"]["update"]["status"] == "timeout" and report["parts"]["update"]["seconds"] < 30
    assert "| update | timeout |" in (tmp_path / "gpu_check.md").read_text()
