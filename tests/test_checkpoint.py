"""Checkpoints: exact resume, atomic writes, NaN stop, config checks, a killed process."""

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch

from torchrl_dali.training import checkpoint as checkpoint_module
from torchrl_dali.training.checkpoint import CheckpointManager, atomic_save
from torchrl_dali.training.config import make_config
from torchrl_dali.training.loop import NonFiniteLossError, Training

ROOT = Path(__file__).resolve().parents[1]


def _storage(run):
    return run.replay.storage[: len(run.replay)]


@pytest.mark.parametrize(("num_envs", "total", "stop"), [(1, 200, 80), (2, 240, 160)])
def test_resume_continues_the_uninterrupted_run(tmp_path, num_envs, total, stop):
    overrides = [f"total_steps={total}", "checkpoint_every=40", f"num_envs={num_envs}"]
    cfg = make_config("dali-s-x", "walker-walk", preset="test", overrides=overrides)
    straight = Training(cfg, tmp_path / "straight", record_losses=True)
    straight.run()

    interrupted = Training(cfg, tmp_path / "resumed", record_losses=True)
    first = interrupted.run(max_env_steps=stop)  # a kill right after the checkpoint at step `stop`
    assert first["stopped"] and first["env_steps"] == stop
    losses_before = list(interrupted.loss_history)
    del interrupted  # a fresh process state from here on: everything is rebuilt from the run directory
    torch.manual_seed(999)
    resumed = Training(cfg, tmp_path / "resumed", resume=True, record_losses=True)
    assert resumed.counters.env_steps == stop and len(resumed.replay) == stop
    assert len(resumed.checkpoints.load()["env"]) == num_envs  # one draw state per env
    resumed.run()
    assert resumed.counters.episodes == total // 40
    assert resumed.counters.next_episode == (total // 40 if num_envs > 1 else 0)  # episode ids (several envs)

    assert resumed.counters == straight.counters.__class__(
        **{**straight.counters.__dict__, "elapsed": resumed.counters.elapsed}
    )
    a, b = _storage(straight), _storage(resumed)
    assert len(a) == len(b) == total
    for key in a.keys(True, True):
        assert torch.equal(a[key], b[key]), key
    assert torch.equal(torch.cat(straight.loss_history), torch.cat(losses_before + resumed.loss_history))
    for (name, p), q in zip(straight.modules.state_dict().items(), resumed.modules.state_dict().values()):
        assert torch.equal(p, q), name
    assert straight.optimizer.state_dict()["state"].keys() == resumed.optimizer.state_dict()["state"].keys()


def test_resume_may_extend_the_run_but_not_change_it(tmp_path):
    cfg = make_config("dreamer-dr", "walker-walk", preset="test", overrides=["total_steps=80"])
    Training(cfg, tmp_path).run()
    with pytest.raises(FileExistsError, match="already holds a checkpoint"):
        Training(cfg, tmp_path)
    changed = make_config("dreamer-dr", "walker-walk", preset="test", overrides=["total_steps=80", "batch_size=8"])
    with pytest.raises(ValueError, match="batch_size"):
        Training(changed, tmp_path, resume=True)
    longer = make_config("dreamer-dr", "walker-walk", preset="test", overrides=["total_steps=120"])
    summary = Training(longer, tmp_path, resume=True).run()
    assert summary["env_steps"] == 120 and summary["episodes"] == 3
    with pytest.raises(FileNotFoundError, match="no checkpoint"):
        Training(cfg, tmp_path / "empty", resume=True)


def test_atomic_save_keeps_the_previous_file_when_interrupted(tmp_path, monkeypatch):
    path = tmp_path / "state.pt"
    atomic_save({"step": 1}, path)

    def torn_save(obj, handle):
        handle.write(b"half a checkpoint")
        raise KeyboardInterrupt  # killed mid-write

    monkeypatch.setattr(checkpoint_module.torch, "save", torn_save)
    with pytest.raises(KeyboardInterrupt):
        atomic_save({"step": 2}, path)
    monkeypatch.undo()
    assert torch.load(path, weights_only=True) == {"step": 1}
    assert sorted(p.name for p in tmp_path.iterdir()) == ["state.pt"]  # no temp file left behind


def test_uncommitted_chunks_and_temp_files_are_ignored(tmp_path):
    from tensordict import TensorDict

    manager = CheckpointManager(tmp_path)
    manager.save({"counters": {}}, [TensorDict({"x": torch.zeros(3)}, [3])])
    # A process died after writing the next chunk but before committing the state, and mid-way through a temp file.
    orphan = tmp_path / "replay" / "chunk_000000000003_000000000005.pt"
    atomic_save({"batch_size": [2], "data": {"x": torch.ones(2)}}, orphan)
    (tmp_path / ".state.pt.abc.tmp").write_bytes(b"torn")
    fresh = CheckpointManager(tmp_path)
    state = fresh.load()
    assert [len(c) for c in fresh.replay_chunks(state)] == [3]
    assert sorted(p.name for p in (tmp_path / "replay").iterdir()) == ["chunk_000000000000_000000000003.pt"]
    assert not (tmp_path / ".state.pt.abc.tmp").exists()
    fresh.save({"counters": {}}, [TensorDict({"x": torch.full((4,), 2.0)}, [4])])
    assert [c["x"].tolist() for c in fresh.replay_chunks(fresh.load())] == [[0.0] * 3, [2.0] * 4]


def test_nan_loss_stops_with_its_name_and_keeps_the_last_checkpoint(tmp_path):
    cfg = make_config("dali-s", "walker-walk", preset="test", overrides=["total_steps=200"])
    run = Training(cfg, tmp_path)
    run.run(max_env_steps=80)
    updates = run.counters.updates
    with torch.no_grad():
        # Poison the decoder (the policy does not use it, so collection goes on and the loss is first to see it).
        next(run.agent.world_model.nets.decoder.parameters()).fill_(float("nan"))
    with pytest.raises(NonFiniteLossError, match=r"loss_model_reco is nan at update \d+ \(env step 100\)") as info:
        run.run()
    assert info.value.update == updates + 1 and info.value.checkpoint_steps == 80
    assert "env step 80" in str(info.value) and "is kept" in str(info.value)
    state = run.checkpoints.load()
    assert state["counters"]["env_steps"] == 80
    assert all(torch.isfinite(v).all() for v in state["modules"].values() if v.is_floating_point())


def _train(run_dir, *extra, num_envs):
    command = [
        sys.executable,
        str(ROOT / "examples" / "train.py"),
        "--variant",
        "dali-d-x",
        "--task",
        "walker-walk",
        "--preset",
        "test",
        "--run-dir",
        str(run_dir),
        "--set",
        "total_steps=400",
        "--set",
        "logger=csv",
        "--set",
        "checkpoint_every=40",
        "--set",
        "zero_shot_per_regime=0",
        "--set",
        f"num_envs={num_envs}",
        *extra,
    ]
    env = dict(os.environ, OMP_NUM_THREADS="1")
    return subprocess.Popen(command, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, env=env, text=True)


@pytest.mark.slow
def test_a_killed_process_resumes_to_the_same_run(tmp_path):
    # Two envs, the harder case (two draw states, two episodes ending together); the kill and signal handling
    # do not depend on the number, and test_resume_continues_the_uninterrupted_run resumes one env exactly.
    num_envs = 2
    straight = _train(tmp_path / "straight", num_envs=num_envs)
    assert straight.wait(timeout=300) == 0, straight.stdout.read()

    victim = _train(tmp_path / "killed", num_envs=num_envs)
    state = tmp_path / "killed" / "checkpoints" / "state.pt"
    deadline = time.time() + 300
    while not state.exists() and time.time() < deadline:
        time.sleep(0.05)
    time.sleep(1.0)  # let it run past the checkpoint
    victim.send_signal(signal.SIGKILL)
    victim.wait(timeout=60)
    # Ctrl-C on the resumed run: it stops at the next episode boundary, with a checkpoint.
    interrupted = _train(tmp_path / "killed", "--resume", num_envs=num_envs)
    committed = state.stat().st_mtime_ns
    while state.stat().st_mtime_ns == committed and time.time() < deadline:  # training again
        time.sleep(0.05)
    interrupted.send_signal(signal.SIGINT)
    out = interrupted.communicate(timeout=300)[0]
    assert interrupted.returncode == 0 and "stopped at a checkpoint" in out, out
    finished = _train(tmp_path / "killed", "--resume", num_envs=num_envs)
    out = finished.communicate(timeout=300)[0]
    assert finished.returncode == 0 and "400 env steps" in out, out

    a = torch.load(tmp_path / "straight" / "checkpoints" / "state.pt", weights_only=True)
    b = torch.load(state, weights_only=True)
    for key in ("env_steps", "updates", "episodes", "last_return"):
        assert a["counters"][key] == b["counters"][key], key
    for name, value in a["modules"].items():
        assert torch.equal(value, b["modules"][name]), name
    assert a["replay"]["count"] == b["replay"]["count"] == 400
    rows = (tmp_path / "killed" / "logs" / "scalars" / "train" / "episode_return.csv").read_text().splitlines()
    steps = [int(r.split(",")[0]) for r in rows]
    # every episode logged once (with 2 envs, two episodes end together every 80 env steps)
    assert steps == [s for s in range(40 * num_envs, 401, 40 * num_envs) for _ in range(num_envs)]
