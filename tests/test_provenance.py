"""Provenance: the commit and machine recorded beside training runs, evaluations and analyses."""

import json
import shutil
import subprocess
from pathlib import Path

import pytest

import torchrl_dali
from torchrl_dali.provenance import PROVENANCE_KEYS, code_provenance, git_state

ROOT = Path(__file__).resolve().parents[1]
needs_git = pytest.mark.skipif(shutil.which("git") is None, reason="git is not installed")


def _git(root, *args):
    return subprocess.run(["git", "-C", str(root), *args], capture_output=True, text=True, check=True).stdout.strip()


@needs_git
def test_git_state_names_the_commit_and_whether_tracked_files_changed(tmp_path):
    repo = tmp_path / "repo"
    repo.mkdir()
    _git(repo, "init", "-q")
    (repo / "a.py").write_text("x = 1\n")
    _git(repo, "add", "a.py")
    _git(repo, "-c", "user.name=t", "-c", "user.email=t@t", "commit", "-q", "-m", "a")
    assert git_state(repo) == (_git(repo, "rev-parse", "HEAD"), False)
    (repo / "notes.txt").write_text("untracked\n")
    assert git_state(repo)[1] is False  # untracked files do not count
    (repo / "a.py").write_text("x = 2\n")
    assert git_state(repo)[1] is True
    inner = repo / "venv" / "lib"
    inner.mkdir(parents=True)
    assert git_state(inner) == (None, None)  # inside a checkout is not a checkout
    assert git_state(tmp_path / "missing") == (None, None)


def test_code_provenance_reports_this_checkout():
    record = code_provenance()
    assert sorted(record) == sorted(PROVENANCE_KEYS)
    assert record["torchrl_dali"] == torchrl_dali.__version__
    imported_from_here = Path(torchrl_dali.__file__).resolve().parents[1] == ROOT
    if imported_from_here and (ROOT / ".git").exists() and shutil.which("git"):
        assert record["commit"] == _git(ROOT, "rev-parse", "HEAD")
        assert isinstance(record["dirty"], bool)
    else:  # an installed copy has no commit to report
        assert record["commit"] is None and record["dirty"] is None


def test_training_evaluation_and_analysis_record_their_code(tmp_path):
    pytest.importorskip("pandas")
    pytest.importorskip("sklearn")
    from torchrl_dali.cli import analyse
    from torchrl_dali.envs import ContextSet
    from torchrl_dali.evaluation import evaluate_runs, load_run
    from torchrl_dali.evaluation.rollouts.runs import weights_digest
    from torchrl_dali.training import Training, make_config

    task = "ball_in_cup-catch"
    run_dir = tmp_path / "run"
    Training(make_config("dali-s", task, preset="test", overrides=["logger=csv"]), run_dir).run()
    expected = code_provenance()["commit"]
    sessions = [json.loads(line) for line in (run_dir / "config_history.jsonl").read_text().splitlines()]
    assert [s["session"] for s in sessions] == ["start"] and sessions[0]["code"]["commit"] == expected

    out = tmp_path / "eval"
    for episodes in (1, 2):  # a first call and a resume: one line each
        evaluate_runs([run_dir], out, contexts=ContextSet(task, [{}]), episodes=episodes, max_episode_steps=5)
    lines = [json.loads(line) for line in (out / "provenance.jsonl").read_text().splitlines()]
    digest = weights_digest(load_run(run_dir).agent)
    assert [(x["command"], x["episodes"], x["runs"]) for x in lines] == [
        ("evaluate", 1, {"dali-s seed 0 (featurized)": digest}),
        ("evaluate", 2, {"dali-s seed 0 (featurized)": digest}),
    ]
    assert all(x["code"]["commit"] == expected for x in lines)

    argv = ["probe", str(run_dir), "--out", str(tmp_path / "probe"), "--quick", "--episodes", "1"]
    assert analyse.main([*argv, "--max-episode-steps", "20", "--threads", "1"]) == 0
    (line,) = [json.loads(x) for x in (tmp_path / "probe" / "provenance.jsonl").read_text().splitlines()]
    assert line["command"] == "analyse" and line["argv"][:2] == ["probe", str(run_dir)]
    assert line["weights"] == digest and line["code"]["commit"] == expected
