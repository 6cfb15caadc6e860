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
    # Ctrl-C on the resumed run: it stops within an update or a batch, with a checkpoint there (mid-episode).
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


# ------------------------------------------------------------------ two generations
def _manager_with_two_generations(directory):
    from tensordict import TensorDict

    manager = CheckpointManager(directory)
    manager.save({"counters": {"env_steps": 3}}, [TensorDict({"x": torch.zeros(3)}, [3])])
    manager.save({"counters": {"env_steps": 5}}, [TensorDict({"x": torch.ones(2)}, [2])])
    return manager


@pytest.mark.parametrize("damage", ["truncated", "zero-length", "missing"])
def test_an_unreadable_newest_generation_falls_back_to_the_previous_one(tmp_path, damage):
    from tensordict import TensorDict

    manager = _manager_with_two_generations(tmp_path)
    newest, previous = manager.state_path, manager.previous_path
    assert torch.load(previous, weights_only=True)["counters"]["env_steps"] == 3
    if damage == "truncated":
        newest.write_bytes(newest.read_bytes()[: newest.stat().st_size // 2])
    elif damage == "zero-length":
        newest.write_bytes(b"")
    else:  # killed between the two renames of a save: only state.prev.pt and the new state's temp file
        newest.rename(tmp_path / ".state.pt.abc.tmp")
    fresh = CheckpointManager(tmp_path)
    with pytest.warns(RuntimeWarning, match="resuming from the previous checkpoint") as caught:
        state = fresh.load()
    message = str(caught[0].message)
    assert str(newest) in message and str(previous) in message and "env step 3" in message, message
    assert state["counters"]["env_steps"] == 3 and fresh.loaded_path == previous
    assert [c["x"].tolist() for c in fresh.replay_chunks(state)] == [[0.0] * 3]
    # the unreadable generation's chunk and the temp file are gone; the good generation is kept by the next save
    assert sorted(p.name for p in (tmp_path / "replay").iterdir()) == ["chunk_000000000000_000000000003.pt"]
    left = {"replay", "state.prev.pt"} | ({"state.pt"} if damage != "missing" else set())
    assert {p.name for p in tmp_path.iterdir()} == left
    fresh.save({"counters": {"env_steps": 7}}, [TensorDict({"x": torch.full((4,), 2.0)}, [4])])
    assert torch.load(previous, weights_only=True)["counters"]["env_steps"] == 3  # not the bad file
    assert CheckpointManager(tmp_path).load()["counters"]["env_steps"] == 7


def test_two_unreadable_generations_name_both_files(tmp_path):
    manager = _manager_with_two_generations(tmp_path)
    manager.state_path.write_bytes(b"")
    path = manager.previous_path
    path.write_bytes(path.read_bytes()[:100])
    with pytest.raises(checkpoint_module.CheckpointError) as info:
        CheckpointManager(tmp_path).load()
    message = str(info.value)
    assert f"{manager.state_path}: unreadable checkpoint" in message, message
    assert f"{manager.previous_path}: unreadable checkpoint" in message, message


def _newest_loadable_steps(directory):
    """The env step of the generation a load would return (read-only: a load would remove the save's temp file)."""
    for name in checkpoint_module.STATE_FILES:
        try:
            return checkpoint_module.read_file(directory / name)["counters"]["env_steps"]
        except checkpoint_module.CheckpointError:
            continue
    return None


def test_a_save_keeps_one_complete_generation_at_every_instant(tmp_path, monkeypatch):
    manager = _manager_with_two_generations(tmp_path)
    seen = []
    real_replace = os.replace

    def replace(src, dst):  # what a kill just before / after each rename of the save would leave
        seen.append(_newest_loadable_steps(tmp_path))
        real_replace(src, dst)
        seen.append(_newest_loadable_steps(tmp_path))

    monkeypatch.setattr(checkpoint_module.os, "replace", replace)
    manager.save({"counters": {"env_steps": 9}})
    monkeypatch.undo()
    # state.pt -> state.prev.pt (env step 5 still loadable), then the new state into place
    assert seen == [5, 5, 5, 9]
    assert CheckpointManager(tmp_path).load()["counters"]["env_steps"] == 9
    assert torch.load(manager.previous_path, weights_only=True)["counters"]["env_steps"] == 5


def test_resume_from_the_previous_generation_is_the_uninterrupted_run(tmp_path):
    overrides = ["total_steps=160", "checkpoint_every=40", "logger=csv"]
    cfg = make_config("dali-s", "walker-walk", preset="test", overrides=overrides)
    straight = Training(cfg, tmp_path / "straight")
    straight.run()
    run = Training(cfg, tmp_path / "torn")
    run.run(max_env_steps=120)  # checkpoints at 40, 80, 120: state.pt at 120, state.prev.pt at 80
    run.close()
    state = run.checkpoints.state_path
    state.write_bytes(state.read_bytes()[:1000])  # torn
    with pytest.warns(RuntimeWarning, match=r"state\.pt: unreadable checkpoint .*state\.prev\.pt \(env step 80\)"):
        resumed = Training(cfg, tmp_path / "torn", resume=True)
    assert resumed.counters.env_steps == 80 and len(resumed.replay) == 80
    resumed.run()
    assert torch.equal(_storage(straight)["observation"], _storage(resumed)["observation"])
    for (name, p), q in zip(straight.modules.state_dict().items(), resumed.modules.state_dict().values()):
        assert torch.equal(p, q), name
    logs = tmp_path / "straight" / "logs" / "scalars" / "train" / "episode_return.csv"
    assert (tmp_path / "torn" / "logs" / "scalars" / "train" / "episode_return.csv").read_text() == logs.read_text()


def test_the_cli_says_where_it_starts_or_resumes_from(tmp_path, capsys, recwarn):
    from torchrl_dali.cli import train as train_cli

    run_dir = tmp_path / "run"
    args = ["--variant", "dreamer-dr", "--task", "walker-walk", "--preset", "test", "--run-dir", str(run_dir)]
    sets = ["--set", "checkpoint_every=40", "--set", "zero_shot_per_regime=0"]
    assert train_cli.main([*args, *sets, "--set", "total_steps=80", "--auto-resume"]) == 0
    assert f"starting fresh: no checkpoint in {run_dir / 'checkpoints'}\n" in capsys.readouterr().out
    updates = torch.load(run_dir / "checkpoints" / "state.pt", weights_only=True)["counters"]["updates"]
    assert updates > 0

    assert train_cli.main([*args, *sets, "--set", "total_steps=120", "--auto-resume"]) == 0
    expected = f"resuming from {run_dir / 'checkpoints' / 'state.pt'}: env step 80, {updates} updates, 2 episodes\n"
    assert expected in capsys.readouterr().out

    state = run_dir / "checkpoints" / "state.pt"  # now env step 120; state.prev.pt: 80
    state.write_bytes(b"")
    assert train_cli.main([*args, *sets, "--set", "total_steps=160", "--resume"]) == 0
    out = capsys.readouterr().out
    assert f"resuming from {run_dir / 'checkpoints' / 'state.prev.pt'}: env step 80, {updates} updates" in out, out
    assert any(str(state) in str(w.message) and "state.prev.pt" in str(w.message) for w in recwarn), recwarn.list
    assert "trained: 160 env steps" in out
