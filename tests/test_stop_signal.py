"""A stop signal checkpoints where the run stands (mid-episode, mid-way through a batch's updates or evaluation)
and the resumed run is the uninterrupted one; a second signal stops at once; the CLI stops a long episode early."""

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch

from torchrl_dali import agent as agent_module
from torchrl_dali.evaluation.rollouts.zero_shot import evaluate
from torchrl_dali.training.config import make_config
from torchrl_dali.training.loop import Training

ROOT = Path(__file__).resolve().parents[1]
TASK = "walker-walk"
# 40-step episodes, batches of 20 steps: the batch ending at env step 60 is mid-episode. Updates: 1 at step 40
# (after the prefill), 10 per batch after it (calls 2-11 at step 60).
SETTINGS = ["total_steps=120", "checkpoint_every=40", "logger=csv", "log_every=20"]


def _kill_self():
    os.kill(os.getpid(), signal.SIGTERM)


def _interrupted(config, run_dir, monkeypatch, *, at_update=None, in_evaluation=False, signals=1):
    """A run of ``config`` sent ``signals`` SIGTERMs after its ``at_update``-th update (or when its first evaluation
    starts), with the handlers of ``torchrl-dali train``; returns the run and its summary."""
    calls = {"n": 0}
    original_update = agent_module.Agent.update

    def update(self, sample, optimizer):
        losses = original_update(self, sample, optimizer)
        calls["n"] += 1
        if calls["n"] == at_update:
            for _ in range(signals):
                _kill_self()
        return losses

    def stopped_evaluate(*args, **kwargs):
        calls["n"] += 1
        if calls["n"] == 1:
            _kill_self()  # (the handler abandons the evaluation here)
        return evaluate(*args, **kwargs)

    if not in_evaluation:
        monkeypatch.setattr(agent_module.Agent, "update", update)
    run = Training(config, run_dir, record_losses=True, evaluate=stopped_evaluate if in_evaluation else evaluate)
    try:
        summary = run.run(handle_signals=True)
    finally:
        run.close()
        monkeypatch.undo()
    return run, summary


def _assert_same_run(straight, losses_before, resumed):
    a, b = straight.replay.storage[: len(straight.replay)], resumed.replay.storage[: len(resumed.replay)]
    assert len(a) == len(b) == straight.config.total_steps
    for key in a.keys(True, True):
        assert torch.equal(a[key], b[key]), key
    assert torch.equal(torch.cat(straight.loss_history), torch.cat(losses_before + resumed.loss_history))
    for (name, p), q in zip(straight.modules.state_dict().items(), resumed.modules.state_dict().values()):
        assert torch.equal(p, q), name
    assert straight.eval_history == resumed.eval_history
    a_counters, b_counters = dict(straight.counters.__dict__), dict(resumed.counters.__dict__)
    a_counters.pop("elapsed"), b_counters.pop("elapsed")
    assert a_counters == b_counters
    logs = {}
    for run in (straight, resumed):
        root = run.run_dir / "logs" / "scalars"
        logs[run] = {
            p.relative_to(root).as_posix(): [r.split(",")[0] if p.name.endswith("_per_s.csv") else r for r in rows]
            for p in sorted(root.rglob("*.csv"))
            for rows in [p.read_text().splitlines()]
        }
    assert logs[straight] == logs[resumed]


@pytest.mark.parametrize(
    ("num_envs", "stop"),
    [
        (1, "update"),
        pytest.param(1, "evaluation", marks=pytest.mark.slow),
        pytest.param(2, "update", marks=pytest.mark.slow),
    ],
)
def test_a_signal_checkpoints_mid_episode_and_the_resume_is_the_uninterrupted_run(
    tmp_path, monkeypatch, num_envs, stop
):
    total = "total_steps=160" if num_envs == 2 else "total_steps=120"
    overrides = [*SETTINGS, total, f"num_envs={num_envs}", "eval_every=60" if stop == "evaluation" else "eval_every=0"]
    config = make_config("dali-s-x", TASK, preset="test", overrides=overrides)
    straight = Training(config, tmp_path / "straight", record_losses=True, evaluate=evaluate)
    straight.run()
    straight.close()

    # 1 env: update 5 is at env step 60 (mid-episode); 2 envs (batches of 2 x 10 steps): update 1 at step 80,
    # the second batch (step 120, mid-episode in both envs) owes updates 11-20
    at_update = 5 if num_envs == 1 else 15
    run, summary = _interrupted(
        config, tmp_path / "stopped", monkeypatch, at_update=at_update, in_evaluation=stop == "evaluation"
    )
    steps = 60 * num_envs
    assert summary["stopped"] and summary["env_steps"] == steps
    state = torch.load(run.checkpoints.state_path, weights_only=True)
    assert state["counters"]["env_steps"] == steps and state["episode"] is not None  # a mid-episode checkpoint
    assert state["counters"]["next_checkpoint"] == {1: 80, 2: 120}[num_envs]  # the periodic schedule is kept
    assert len(state["episode"]["envs"]) == num_envs
    if stop == "update":
        assert state["counters"]["phase"] == "train" and state["counters"]["owed_updates"] == 6
    else:
        assert state["counters"]["phase"] == "evaluate" and state["eval_history"] == []
    losses_before = list(run.loss_history)

    torch.manual_seed(999)  # (a fresh process: everything comes from the run directory)
    resumed = Training(config, tmp_path / "stopped", resume=True, record_losses=True, evaluate=evaluate)
    text = resumed.start_text()
    assert f"state.pt: env step {steps} (mid-episode, step 20;" in text, text
    assert ("6 of the last batch's 10 updates to do" if stop == "update" else "evaluation to redo") in text, text
    resumed.run()
    resumed.close()
    _assert_same_run(straight, losses_before, resumed)


def test_a_second_signal_stops_at_once_and_keeps_the_last_checkpoint(tmp_path, monkeypatch):
    config = make_config("dreamer-dr", TASK, preset="test", overrides=SETTINGS)
    with pytest.raises(KeyboardInterrupt):
        # update 15: in the batch ending at env step 80, before its checkpoint
        _interrupted(config, tmp_path, monkeypatch, at_update=15, signals=2)
    state = torch.load(tmp_path / "checkpoints" / "state.pt", weights_only=True)
    assert state["counters"]["env_steps"] == 40 and state["episode"] is None  # the periodic checkpoint, untouched
    resumed = Training(config, tmp_path, resume=True)
    assert resumed.run()["env_steps"] == 120
    resumed.close()


def _train_process(run_dir, *extra):
    command = [
        sys.executable,
        str(ROOT / "examples" / "train.py"),
        *("--variant", "dreamer-dr", "--task", TASK, "--preset", "test", "--run-dir", str(run_dir)),
        *("--set", "max_episode_steps=1000", "--set", "total_steps=1000", "--set", "checkpoint_every=500"),
        *("--set", "logger=csv", "--set", "zero_shot_per_regime=0", "--set", "log_every=20", "--set", "train_ratio=4"),
        *extra,
    ]
    env = dict(os.environ, OMP_NUM_THREADS="1", PYTHONPATH=str(ROOT))
    return subprocess.Popen(command, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, env=env, text=True)


def _logged_steps(run_dir):
    path = run_dir / "logs" / "scalars" / "train" / "updates.csv"
    rows = path.read_text().splitlines() if path.is_file() else []
    return [int(r.split(",")[0]) for r in rows if r.count(",") == 1 and r.endswith(tuple("0123456789"))]


@pytest.mark.slow
def test_sigterm_stops_a_long_episode_early_and_the_cli_resumes_it(tmp_path):
    # 500-step episodes (1000 control steps, action repeat 2): the prefill episode, then one trained episode.
    straight = _train_process(tmp_path / "straight")
    out = straight.communicate(timeout=900)[0]
    assert straight.returncode == 0, out

    victim = _train_process(tmp_path / "run")
    deadline = time.time() + 600
    while not [s for s in _logged_steps(tmp_path / "run") if s >= 560] and time.time() < deadline:
        time.sleep(0.05)
    at_signal = max(_logged_steps(tmp_path / "run"))
    victim.send_signal(signal.SIGTERM)
    out = victim.communicate(timeout=600)[0]  # (a hang guard only: the bound below is in env steps)
    assert victim.returncode == 0 and "SIGTERM received: stopping at the next update or batch end" in out, out
    assert "stopped at a checkpoint" in out, out
    state = torch.load(tmp_path / "run" / "checkpoints" / "state.pt", weights_only=True)
    stopped_at = state["counters"]["env_steps"]
    # it stopped within a few batches of 20 steps of the signal, not at the episode's end (env step 1000)
    assert at_signal <= stopped_at <= at_signal + 60 and state["episode"] is not None, (at_signal, stopped_at)

    resumed = _train_process(tmp_path / "run", "--auto-resume")
    out = resumed.communicate(timeout=900)[0]
    assert resumed.returncode == 0, out
    assert f"resuming from {tmp_path / 'run' / 'checkpoints' / 'state.pt'}: env step {stopped_at} (mid-episode" in out
    assert "trained: 1000 env steps" in out, out
    a = torch.load(tmp_path / "straight" / "checkpoints" / "state.pt", weights_only=True)
    b = torch.load(tmp_path / "run" / "checkpoints" / "state.pt", weights_only=True)
    for name, value in a["modules"].items():
        assert torch.equal(value, b["modules"][name]), name
    for key in ("env_steps", "updates", "episodes", "last_return"):
        assert a["counters"][key] == b["counters"][key], key
