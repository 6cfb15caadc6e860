"""One process per run directory (torchrl_dali.training.run_lock): Training, train.py and evaluate_runs."""

import os
import re
import socket
import subprocess
import sys
from pathlib import Path

import pytest

from torchrl_dali.envs import ContextSet
from torchrl_dali.evaluation.rollouts.grid_evaluation import evaluate_runs
from torchrl_dali.training.config import make_config
from torchrl_dali.training.loop import Training
from torchrl_dali.training.run_lock import LOCK_FILE, RunLock, RunLockedError, lock_holder

ROOT = Path(__file__).parents[1]
# The holder loads run_lock.py alone (standard library only): it holds the lock within a second.
HOLDER = """
import importlib.util, sys, time
spec = importlib.util.spec_from_file_location("run_lock", sys.argv[1])
run_lock = importlib.util.module_from_spec(spec)
spec.loader.exec_module(run_lock)
lock = run_lock.RunLock(sys.argv[2], purpose=sys.argv[3]).acquire()
print("locked", flush=True)
time.sleep(300)
"""


@pytest.fixture
def holder():
    """Starts a process holding a directory's lock; killed (``kill -9``) at the end."""
    procs = []

    def start(directory, purpose="training"):
        path = ROOT / "torchrl_dali" / "training" / "run_lock.py"
        proc = subprocess.Popen(
            [sys.executable, "-c", HOLDER, str(path), str(directory), purpose], stdout=subprocess.PIPE, text=True
        )
        procs.append(proc)
        assert proc.stdout.readline().strip() == "locked"
        return proc

    yield start
    for proc in procs:
        proc.kill()
        proc.wait()


def _config(variant="dreamer-dr", **overrides):
    items = [f"{k}={v}" for k, v in {"total_steps": 80, "logger": "csv", **overrides}.items()]
    return make_config(variant, "walker-walk", preset="test", overrides=items)


@pytest.mark.slow
@pytest.mark.timeout(300)
def test_a_second_process_is_refused_and_a_dead_holders_lock_is_taken_over(tmp_path, holder):
    run_dir = tmp_path / "run"
    proc = holder(run_dir)
    who = f"PID {proc.pid} on {socket.gethostname()} (training since "
    assert lock_holder(run_dir)["pid"] == proc.pid
    with pytest.raises(RunLockedError, match=re.escape(f"in use by {who}")):
        Training(_config(), run_dir)
    assert sorted(p.name for p in run_dir.iterdir()) == [LOCK_FILE]  # nothing written
    # The train command: a clear error naming the holder, exit status 3, no training.
    train = subprocess.run(
        [sys.executable, "-m", "torchrl_dali.cli.train", "--preset", "test", "--run-dir", str(run_dir)],
        capture_output=True,
        text=True,
        env=dict(os.environ, OMP_NUM_THREADS="1"),
        timeout=240,
    )
    assert train.returncode == 3, train.stderr
    assert f"error: {run_dir} is in use by {who}" in train.stderr
    assert "trained:" not in train.stdout and not (run_dir / "config.json").exists()

    proc.kill()  # kill -9: the kernel drops its lock, its record stays
    proc.wait()
    with pytest.warns(RuntimeWarning, match=f"taking over the lock of PID {proc.pid} on"):
        training = Training(_config(), run_dir)
    assert lock_holder(run_dir)["pid"] == os.getpid()
    training.close()
    assert lock_holder(run_dir) is None
    assert (run_dir / LOCK_FILE).read_text() == ""  # a clean release leaves no record to take over


def test_training_releases_the_lock_when_its_construction_fails(tmp_path):
    run_dir = tmp_path / "short"
    with pytest.raises(ValueError, match="shorter than a replay slice") as failure:
        Training(_config("dali-s", sequence_length=41), run_dir)
    assert failure.tb is not None  # (the traceback keeps the half-built Training alive)
    assert lock_holder(run_dir) is None
    with RunLock(run_dir) as lock:  # a process may take its own lock again, and holds it until the last release
        with RunLock(run_dir):
            pass
        assert lock.held and lock_holder(run_dir)["pid"] == os.getpid()
    assert lock_holder(run_dir) is None


@pytest.mark.timeout(300)
def test_two_evaluations_cannot_append_to_one_results_file(tmp_path, holder):
    out = tmp_path / "eval"
    proc = holder(out, "evaluation")
    grid = ContextSet("walker-walk", [{}])
    kwargs = dict(task="walker-walk", contexts=grid, episodes=1, max_episode_steps=5)
    with pytest.raises(RunLockedError, match=f"in use by PID {proc.pid} on .* \\(evaluation since"):
        evaluate_runs([], out, **kwargs)
    assert not (out / "results.jsonl").exists()
    proc.kill()
    proc.wait()
    with pytest.warns(RuntimeWarning, match="taking over the lock"):
        assert evaluate_runs([], out, **kwargs).ran == 1  # the random policy's episode
    assert lock_holder(out) is None  # released on return
