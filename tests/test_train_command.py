"""``torchrl-dali train``: without ``--preset``, a safe default on a machine without CUDA and a line saying so;
after training, the zero-shot returns beside the random policy's."""

import json

import pytest
import torch

from torchrl_dali.cli import train


class NoTraining:
    """Stands in for ``Training``: the command stops at its first checkpoint, nothing runs."""

    def __init__(self, config, run_dir, resume=False, evaluate=None):
        self.agent = None

    def start_text(self):
        return "starting fresh"

    def run(self, handle_signals=False):
        return dict(env_steps=0, updates=0, episodes=0, last_return=None, stopped=True)

    def close(self):
        pass


@pytest.fixture
def no_training(monkeypatch):
    monkeypatch.setattr("torchrl_dali.training.loop.Training", NoTraining)


@pytest.mark.parametrize("cuda, preset", [(False, "cpu"), (True, "paper")])
def test_no_preset_picks_by_cuda_and_says_why(cuda, preset, monkeypatch, tmp_path, capsys):
    monkeypatch.setattr(torch.cuda, "is_available", lambda: cuda)
    assert train.main(["--show-config", "--run-dir", str(tmp_path / "run")]) == 0
    captured = capsys.readouterr()
    assert json.loads(captured.out)["preset"] == preset
    lines = captured.err.strip().splitlines()
    assert len(lines) == 1 and "no --preset given" in lines[0] and f"using the {preset} preset" in lines[0]
    assert ("CUDA is not available" in lines[0]) is (not cuda)


def test_an_explicit_preset_prints_no_default_line(monkeypatch, tmp_path, capsys):
    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
    assert train.main(["--preset", "test", "--show-config", "--run-dir", str(tmp_path / "run")]) == 0
    captured = capsys.readouterr()
    assert json.loads(captured.out)["preset"] == "test" and captured.err == ""


def test_the_paper_preset_on_a_cpu_runs_and_says_it_is_slow(no_training, monkeypatch, tmp_path, capsys):
    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
    argv = ["--preset", "paper", "--task", "walker-walk", "--run-dir", str(tmp_path / "paper"), "--threads", "1"]
    assert train.main(argv) == 0
    captured = capsys.readouterr()
    assert "preset paper: 500000 env steps" in captured.out  # it runs (here: up to its first checkpoint)
    assert "warning: the paper preset trains DreamerV3 small for 500,000 env steps on device 'cpu'" in captured.err
    assert "very slow on a CPU" in captured.err and "--set device=cuda" in captured.err
    assert train.main(["--preset", "cpu", "--run-dir", str(tmp_path / "cpu")]) == 0
    assert "warning" not in capsys.readouterr().err


def test_the_zero_shot_summary_prints_the_random_return_beside_each(tmp_path, capsys):
    from torchrl_dali.evaluation.rollouts.zero_shot import evaluate, select_contexts, summarize
    from torchrl_dali.training.config import load_config_file

    run = tmp_path / "run"
    assert train.main(["--preset", "test", "--run-dir", str(run)]) == 0
    out = capsys.readouterr().out
    config = load_config_file(run / "config.json")
    contexts = select_contexts(config.task, config.zero_shot_per_regime, ("interpolate", "extrapolate"))
    expected = summarize(
        evaluate(
            "random",
            config.task,
            contexts,
            episodes=config.zero_shot_episodes,
            action_repeat=config.action_repeat,
            max_episode_steps=config.max_episode_steps,
            seed=config.seed + 20_000,
        )
    )
    report = json.loads((run / "summary.json").read_text())
    assert report["random"] == expected  # the same contexts, episodes and seeds as the agent's
    assert "(random: the uniform random policy on the same contexts and episodes)" in out
    for regime, stats in expected.items():
        line = next(line for line in out.splitlines() if line.strip().startswith(f"{regime} ") and "mean over" in line)
        assert line.split("random:")[1].split() == [f"{stats['mean']:.1f}"]
        mean = report["zero_shot"][regime]["mean"]
        assert float(line.split("contexts:")[1].split()[0]) == pytest.approx(mean, abs=0.05)
    context_lines = [line for line in out.splitlines() if " return " in line and "random " in line]
    assert len(context_lines) == len(contexts)


def test_no_random_baseline_prints_none(tmp_path, capsys):
    run = tmp_path / "run"
    assert train.main(["--preset", "test", "--run-dir", str(run), "--no-random-baseline"]) == 0
    out = capsys.readouterr().out
    assert "mean over" in out and "random:" not in out and "uniform random policy" not in out
    assert json.loads((run / "summary.json").read_text())["random"] == {}
