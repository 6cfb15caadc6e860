"""Training faults: the logs after every restart path, the NaN advice followed end to end, a full disk, and the
checkpoint counter of a resumed run."""

import errno
import json
import os
import re
import shutil

import pytest
import torch
from torchrl.record.loggers.csv import CSVExperiment

from torchrl_dali import agent as agent_module
from torchrl_dali.cli import train as train_cli
from torchrl_dali.training import checkpoint as checkpoint_module
from torchrl_dali.training.checkpoint import CheckpointManager
from torchrl_dali.training.config import make_config
from torchrl_dali.training.faults import NoSpaceError, no_space_guard
from torchrl_dali.training.loggers import truncate_csv_logs
from torchrl_dali.training.loop import NonFiniteLossError, Training

TASK = "walker-walk"
SETTINGS = ["logger=csv", "checkpoint_every=80", "zero_shot_per_regime=0"]
#: the scalars that hold wall-clock rates: only their steps can be compared between two runs
TIMING = ("train/env_steps_per_s.csv", "train/updates_per_s.csv")


def _args(run_dir, *extra, total=120, variant="dali-s"):
    sets = [item for s in [*SETTINGS, f"total_steps={total}"] for item in ("--set", s)]
    return ["--variant", variant, "--task", TASK, "--preset", "test", *sets, "--run-dir", str(run_dir), *extra]


def _logs(run_dir):
    root = run_dir / "logs" / "scalars"
    logs = {}
    for path in sorted(root.rglob("*.csv")):
        name = path.relative_to(root).as_posix()
        rows = path.read_text().splitlines()
        logs[name] = [row.split(",")[0] if name in TIMING else row for row in rows]
    return logs


def _append(path, text):
    with open(path, "a") as handle:
        handle.write(text)


@pytest.mark.slow
def test_every_restart_path_leaves_the_logs_of_an_uninterrupted_run(tmp_path, capsys):
    straight = tmp_path / "straight"
    assert train_cli.main(_args(straight)) == 0
    expected = _logs(straight)
    assert [int(r.split(",")[0]) for r in expected["train/episode_return.csv"]] == [40, 80, 120]

    # Killed before its first checkpoint (its rows are there, no state.pt), restarted by --auto-resume: a fresh
    # start, which must not append to the old rows.
    early = tmp_path / "early"
    shutil.copytree(straight, early)
    shutil.rmtree(early / "checkpoints")
    _append(early / "logs" / "scalars" / "train" / "episode_return.csv", "4")  # and a row torn in its digits
    assert train_cli.main(_args(early, "--auto-resume")) == 0
    assert _logs(early) == expected

    # Killed after the checkpoint at step 80, having logged the rows of step 120 and torn one more.
    config = make_config("dali-s", TASK, preset="test", overrides=[*SETTINGS, "total_steps=120"])
    for flag in ("--resume", "--auto-resume"):
        late = tmp_path / flag.strip("-")
        Training(config, late).run(max_env_steps=80)
        for name in expected:
            rows = (straight / "logs" / "scalars" / name).read_text().splitlines(keepends=True)
            _append(late / "logs" / "scalars" / name, "".join(r for r in rows if int(r.split(",")[0]) > 80))
        _append(late / "logs" / "scalars" / "train" / "episode_return.csv", "16")
        assert train_cli.main(_args(late, flag)) == 0
        assert _logs(late) == expected, flag
    capsys.readouterr()


def test_torn_and_late_rows_are_dropped(tmp_path):
    path = tmp_path / "logs" / "scalars" / "train" / "x.csv"
    path.parent.mkdir(parents=True)
    path.write_text("40,1.0\n80,2.5\n120,3.0\n1")
    assert truncate_csv_logs(tmp_path, 80) == 2
    assert path.read_text() == "40,1.0\n80,2.5\n"
    path.write_text("40,1.0\n8,0.5")  # torn inside the value: no newline
    assert truncate_csv_logs(tmp_path, 80) == 1 and path.read_text() == "40,1.0\n"
    assert truncate_csv_logs(tmp_path, None) == 1 and path.read_text() == ""


def test_the_nan_advice_resumes_with_a_lower_learning_rate(tmp_path, monkeypatch, capsys):
    original = agent_module.Agent.update
    calls = {"n": 0}

    def diverges_at_a_high_learning_rate(self, sample, optimizer):
        losses = original(self, sample, optimizer)
        calls["n"] += 1
        lr = next(g["lr"] for g in optimizer.param_groups if g["name"] == "world_model")
        if lr > 1e-3 and calls["n"] > 25:  # (late enough to leave the checkpoint of step 80)
            losses.set("loss_model_reco", torch.full_like(losses.get("loss_model_reco"), float("nan")))
        return losses

    monkeypatch.setattr(agent_module.Agent, "update", diverges_at_a_high_learning_rate)
    run_dir = tmp_path / "run"
    assert train_cli.main(_args(run_dir, "--set", "agent.lr_world_model=0.005", total=160)) == 1
    err = capsys.readouterr().err
    assert "loss_model_reco is nan" in err and "env step 80) is kept" in err, err
    advice = re.search(r"e\.g\. torchrl-dali train (.+?) \(now 0\.005\)", err)
    assert advice is not None, err
    assert advice.group(1) == f"--run-dir {run_dir} --resume --set agent.lr_world_model=0.0005"

    assert train_cli.main(advice.group(1).split()) == 0  # the advised command, as printed
    assert "trained: 160 env steps" in capsys.readouterr().out
    state = torch.load(run_dir / "checkpoints" / "state.pt", weights_only=True)
    groups = {g["name"]: g for g in state["optimizer"]["param_groups"]}
    assert groups["world_model"]["lr"] == 0.0005 and groups["context"]["lr"] == 1e-3  # only the changed one
    assert state["config"]["agent"]["lr_world_model"] == 0.0005
    # the moments were restored, not restarted: Adam counted every update of the run
    assert int(state["optimizer"]["state"][0]["step"]) == state["counters"]["updates"]
    history = [json.loads(line) for line in (run_dir / "config_history.jsonl").read_text().splitlines()]
    assert [(h["session"], h["env_steps"], h["changes"]) for h in history] == [
        ("start", 0, {}),
        ("resume", 80, {"agent.lr_world_model": [0.005, 0.0005]}),
    ]


def test_nan_advice_without_a_checkpoint_says_to_start_again(tmp_path):
    config = make_config("dali-s", TASK, preset="test")
    error = NonFiniteLossError("loss_actor", float("inf"), 3, 60, None, tmp_path / "checkpoints" / "state.pt", config)
    assert "no checkpoint had been written yet: start again" in str(error)
    assert "--set agent.lr_actor=0.0001 (now 0.001)" in str(error)


def test_a_resumed_run_writes_no_extra_checkpoint(tmp_path, monkeypatch):
    config = make_config("dreamer-dr", TASK, preset="test", overrides=["total_steps=200", "checkpoint_every=80"])
    Training(config, tmp_path).run(max_env_steps=80)
    resumed = Training(config, tmp_path, resume=True)
    assert resumed.counters.next_checkpoint == 160
    saved = []
    original = CheckpointManager.save

    def save(self, state, new_steps=()):
        saved.append(state["counters"]["env_steps"])
        return original(self, state, new_steps)

    monkeypatch.setattr(CheckpointManager, "save", save)
    resumed.run()
    assert saved == [160, 200]  # as the uninterrupted run: 80, 160, 200


def _full_disk(handle):
    handle.write(b"PK\x03\x04 half a zip")
    try:  # what torch.save raises when its file's write fails with ENOSPC (measured with torch 2.13)
        raise OSError(errno.ENOSPC, "No space left on device")
    except OSError:
        raise RuntimeError("[enforce fail at inline_container.cc:672] . unexpected pos 704 vs 598") from None


def test_a_full_disk_at_a_checkpoint_keeps_the_last_one(tmp_path, monkeypatch, capsys):
    real_save = torch.save
    calls = {"n": 0}

    def full_after_the_first_checkpoint(obj, handle, *args, **kwargs):
        calls["n"] += 1
        if calls["n"] <= 2:  # the replay chunk and the state of the checkpoint at step 80
            return real_save(obj, handle, *args, **kwargs)
        _full_disk(handle)

    monkeypatch.setattr(checkpoint_module.torch, "save", full_after_the_first_checkpoint)
    run_dir = tmp_path / "run"
    assert train_cli.main(_args(run_dir, total=160)) == 1
    chunk = run_dir / "checkpoints" / "replay" / "chunk_000000000080_000000000160.pt"
    err = capsys.readouterr().err
    assert f"error: no space left on {chunk} (free disk space, then resume with --resume)" in err, err
    monkeypatch.undo()
    files = sorted(p.name for p in (run_dir / "checkpoints").rglob("*"))
    assert files == ["chunk_000000000000_000000000080.pt", "replay", "state.pt"]  # no temp file, no torn chunk
    assert torch.load(run_dir / "checkpoints" / "state.pt", weights_only=True)["counters"]["env_steps"] == 80
    assert train_cli.main(_args(run_dir, "--resume", total=160)) == 0
    assert "trained: 160 env steps" in capsys.readouterr().out


@pytest.mark.slow
def test_a_full_disk_in_the_csv_logger_stops_cleanly_and_its_torn_row_goes(tmp_path, monkeypatch, capsys):
    original = CSVExperiment.add_scalar

    def full_at_step_120(self, name, value, global_step=None):
        if name == "train/episode_return" and global_step >= 120:
            _append(os.path.join(self.log_dir, "scalars", name + ".csv"), f"{global_step},{value}"[:2])
            raise OSError(errno.ENOSPC, "No space left on device")
        return original(self, name, value, global_step)

    monkeypatch.setattr(CSVExperiment, "add_scalar", full_at_step_120)
    run_dir = tmp_path / "run"
    assert train_cli.main(_args(run_dir, total=160)) == 1
    returns = run_dir / "logs" / "scalars" / "train" / "episode_return.csv"
    assert f"error: no space left on {returns}" in capsys.readouterr().err
    monkeypatch.undo()
    assert train_cli.main(_args(run_dir, "--resume", total=160)) == 0
    assert [int(row.split(",")[0]) for row in returns.read_text().splitlines()] == [40, 80, 120, 160]
    capsys.readouterr()


def test_the_guard_passes_other_errors_through(tmp_path):
    with pytest.raises(PermissionError):
        with no_space_guard(tmp_path / "x"):
            raise PermissionError(errno.EACCES, "denied")
    with pytest.raises(RuntimeError, match="unexpected pos"):  # a zip-writer failure that is not a full disk
        with no_space_guard(tmp_path / "x"):
            raise RuntimeError("[enforce fail at inline_container.cc:672] . unexpected pos 1 vs 0")
    with pytest.raises(NoSpaceError, match=f"no space left on {tmp_path / 'x'}") as info:
        with no_space_guard(tmp_path / "x"):
            raise OSError(errno.ENOSPC, "No space left on device")
    assert info.value.errno == errno.ENOSPC and isinstance(info.value, OSError)
