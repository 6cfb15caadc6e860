"""The commands' arguments: every bad value stops a command with exit status 2 and a message naming it and what
is allowed, before any episode or update runs; the commands' help and printed output."""

import os
import subprocess
import sys
from types import SimpleNamespace

import pytest
import torch

from torchrl_dali.cli import COMMANDS, analyse, evaluate, sweep, train
from torchrl_dali.threads import default_threads, set_threads

pytest.importorskip("pandas")
pytest.importorskip("sklearn")

TASK = "ball_in_cup-catch"


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    """dali-s and dreamer-dr runs (test preset) of two short episodes."""
    from torchrl_dali.training import Training, make_config

    paths = {}
    for variant in ("dali-s", "dreamer-dr"):
        path = tmp_path_factory.mktemp("runs") / variant
        config = make_config(variant, TASK, preset="test", overrides=["total_steps=80", "prefill_episodes=1"])
        Training(config, path).run()
        paths[variant] = str(path)
    return paths


@pytest.fixture
def no_work(monkeypatch):
    """Any episode, evaluation or training fails the test."""

    def forbidden(*args, **kwargs):
        raise AssertionError("work started before the arguments were checked")

    # (the commands import these when they run: patched where they are defined)
    monkeypatch.setattr("torchrl_dali.evaluation.rollouts.grid_evaluation.evaluate_runs", forbidden)
    monkeypatch.setattr("torchrl_dali.evaluation.rollouts.agent_rollouts.collect_agent_rollouts", forbidden)
    monkeypatch.setattr("torchrl_dali.training.loop.Training", forbidden)


def exit_status(main, argv) -> int:
    try:
        return main(argv)
    except SystemExit as stop:  # argparse's errors
        return stop.code


# (command, argv, fragment of the error message); "{dali}" / "{dr}" / "{out}" are filled in
BAD = [
    (evaluate, ["{dali}", "--out", "{out}", "--episodes", "0"], "--episodes: must be an integer >= 1, got '0'"),
    (evaluate, ["{dali}", "--out", "{out}", "--episodes", "-3"], "--episodes: must be an integer >= 1, got '-3'"),
    (evaluate, ["{dali}", "--out", "{out}", "--reps", "0"], "--reps: must be an integer >= 1, got '0'"),
    (evaluate, ["{dali}", "--out", "{out}", "--workers", "0"], "--workers: must be an integer >= 1, got '0'"),
    (evaluate, ["{dali}", "--out", "{out}", "--threads", "-1"], "--threads: must be a positive number of threads"),
    (
        evaluate,
        ["{dali}", "--out", "{out}", "--max-episode-steps", "abc"],
        "--max-episode-steps: must be 'run', 'full' or a positive integer, got 'abc'",
    ),
    (analyse, ["probe", "{dali}", "--out", "{out}", "--holdout", "1.5"], "--holdout: must be a fraction in (0, 1)"),
    (analyse, ["probe", "{dali}", "--out", "{out}", "--holdout", "0"], "--holdout: must be a fraction in (0, 1)"),
    (analyse, ["probe", "{dali}", "--out", "{out}", "--windows", "0"], "--windows: must be an integer >= 1, got '0'"),
    (analyse, ["probe", "{dali}", "--out", "{out}", "--windows", "2", "64"], "--windows [64] exceed the trained"),
    (analyse, ["probe", "{dali}", "--out", "{out}", "--fit-contexts", "-1"], "--fit-contexts: must be an integer >= 0"),
    (analyse, ["probe", "{dali}", "--out", "{out}", "--threads", "-1"], "--threads: must be a positive number"),
    (analyse, ["probe", "{dali}", "--out", "{out}", "--episodes", "0"], "--episodes: must be an integer >= 1"),
    (
        analyse,
        ["probe", "{dali}", "--out", "{out}", "--max-episode-steps", "abc"],
        "--max-episode-steps: must be 'run', 'full' or a positive integer, got 'abc'",
    ),
    (analyse, ["counterfactual", "{dali}", "--out", "{out}", "--stride", "0"], "--stride: must be an integer >= 1"),
    (analyse, ["counterfactual", "{dali}", "--out", "{out}", "--horizon", "0"], "--horizon: must be an integer >= 1"),
    (analyse, ["counterfactual", "{dali}", "--out", "{out}", "--folds", "1"], "--folds: must be an integer >= 2"),
    (analyse, ["counterfactual", "{dali}", "--out", "{out}", "--bootstrap", "0"], "--bootstrap: must be an integer"),
    (analyse, ["counterfactual", "{dali}", "--out", "{out}", "--permutations", "0"], "--permutations: must be an"),
    (analyse, ["counterfactual", "{dali}", "--out", "{out}", "--first-step", "-1"], "--first-step: must be an integer"),
    (analyse, ["counterfactual", "{dr}", "--out", "{out}", "--quick"], "variant 'dreamer-dr' has none"),
    (
        analyse,
        ["probe", "{dr}", "--out", "{out}", "--initial-encoder"],
        "--initial-encoder probes ĉ from the run's context encoder at its initial weights, and variant 'dreamer-dr' "
        "has no context encoder: run it on a DALI variant",
    ),
    (
        analyse,
        ["counterfactual", "{dali}", "--out", "{out}", "--episodes", "1", "--stride", "50"],
        "1 start states (1 contexts x 1 episodes x 1: every 50 steps from step 3 of 40) are too few for 5-fold",
    ),
    (  # 40-step episodes leave no start with 39 recorded actions after it
        analyse,
        ["counterfactual", "{dali}", "--out", "{out}", "--actions", "recorded", "--horizon", "40"],
        "no start state fits in an episode of 40 steps from step 3 with the 39 recorded actions after it",
    ),
    (analyse, ["counterfactual", "{dali}", "--out", "{out}", "--sign", "up"], "--sign: invalid choice: 'up'"),
    (
        analyse,
        ["counterfactual", "{dali}", "--out", "{out}", "--decoder-context", "own"],
        "--decoder-context: invalid choice: 'own'",
    ),
    (
        train,
        ["--preset", "test", "--threads", "-1"],
        "--threads: must be a positive number of threads (>= 1), got '-1'",
    ),
    (train, ["--preset", "test", "--threads", "two"], "--threads: must be a positive number of threads"),
    (sweep, ["--sweep-dir", "{out}", "--threads", "0"], "--threads: must be a positive number of threads"),
]


def _id(command, argv) -> str:
    shown = [a for a in argv if not a.startswith("{") and a != "--out"]
    return f"{command.__name__.split('.')[-1]}:{' '.join(shown)}"


@pytest.mark.parametrize("command, argv, message", BAD, ids=[_id(c, a) for c, a, _ in BAD])
def test_bad_arguments_stop_before_any_work(command, argv, message, runs, no_work, tmp_path, capsys):
    out = tmp_path / "out"
    fill = dict(dali=runs["dali-s"], dr=runs["dreamer-dr"], out=str(out))
    assert exit_status(command.main, [a.format(**fill) for a in argv]) == 2
    assert message in capsys.readouterr().err
    assert not out.exists()


def test_planned_start_states_are_those_the_counterfactual_takes(runs):
    from torchrl_dali.envs import ContextSet
    from torchrl_dali.evaluation.analysis.agent_counterfactual import counterfactual_starts
    from torchrl_dali.evaluation.rollouts.agent_rollouts import collect_agent_rollouts
    from torchrl_dali.evaluation.rollouts.runs import load_run

    run = load_run(runs["dali-s"])
    rollouts = collect_agent_rollouts(run, ContextSet.from_name(TASK, "default"), max_episode_steps=30)
    for first_step, stride, recorded in ((None, 1, 0), (None, 7, 0), (5, 4, 0), (29, 1, 0), (None, 1, 9), (5, 4, 9)):
        argv = ["counterfactual", runs["dali-s"], "--out", "x", "--max-episode-steps", "30", "--stride", str(stride)]
        if first_step is not None:
            argv += ["--first-step", str(first_step)]
        if recorded:  # each start keeps the H - 1 actions after it
            argv += ["--actions", "recorded", "--horizon", str(recorded + 1)]
        planned = analyse.planned_starts(run, analyse.parse_args(argv), stride)
        taken = counterfactual_starts(
            rollouts, run.agent.world_model.obs_key, first_step=first_step, stride=stride, recorded_actions=recorded
        )
        assert planned == (len(taken.context), int(taken.step[0]), rollouts.num_steps)
        assert int(taken.step.max()) <= rollouts.num_steps - 1 - recorded


def test_the_counterfactual_plans_the_default_context_and_the_papers_start_states(runs):
    """Appendix C's N = 2,500 from the task's default context unless told otherwise; the probe keeps the grid."""
    from torchrl_dali.envs.contexts import default_context
    from torchrl_dali.evaluation.rollouts.runs import load_run

    run = load_run(runs["dali-s"])

    def planned(*argv):
        args = analyse.parse_args([*argv[:1], runs["dali-s"], "--out", "x", *argv[1:]])
        contexts, episodes, stride = analyse.plan(run, args)
        starts = analyse.planned_starts(run, args, stride)[0] * len(contexts) * episodes if stride else None
        return contexts, episodes, starts

    cases = (("counterfactual",), analyse.CF_STARTS), (("counterfactual", "--quick"), analyse.CF_STARTS_QUICK)
    for argv, wanted in cases:
        contexts, episodes, starts = planned(*argv)
        assert list(contexts) == [default_context(TASK)] and wanted <= starts < wanted + 40  # one episode's worth more
    contexts, episodes, starts = planned("counterfactual", "--contexts", "quick", "--episodes", "3", "--stride", "7")
    assert len(contexts) == 6 and episodes == 3 and starts == 6 * 3 * len(range(3, 40, 7))
    contexts, episodes, starts = planned("probe")
    assert len(contexts) == 84 and episodes == 1 and starts is None


def test_the_thread_rule_and_an_explicit_count(monkeypatch):
    before = torch.get_num_threads()
    assert [default_threads(p) for p in ("test", "cpu", "paper", None)] == [1, 1, None, 1]
    monkeypatch.delenv("OMP_NUM_THREADS", raising=False)
    try:
        torch.set_num_threads(2)
        assert set_threads(None, "cpu") == 1  # the rule
        torch.set_num_threads(2)
        assert set_threads(None, "paper") == 2  # torch's own choice stays
        assert set_threads(3, "cpu") == 3  # an explicit --threads wins
        monkeypatch.setenv("OMP_NUM_THREADS", "2")
        torch.set_num_threads(2)
        assert set_threads(None, "cpu") == 2  # so does OMP_NUM_THREADS
    finally:
        torch.set_num_threads(before)


def _run(*args):
    env = dict(os.environ, PYTHONPATH=os.pathsep.join(sys.path), COLUMNS="120")  # (argparse wraps help to it)
    return subprocess.run([sys.executable, "-m", "torchrl_dali", *args], capture_output=True, text=True, env=env)


def test_module_entry_point_help_and_unknown_command():
    done = _run("train", "--help")
    assert done.returncode == 0, done.stderr
    assert done.stdout.startswith("usage: torchrl-dali train")
    assert "runs/TASK_VARIANT_MODALITY_CONTEXTS_sSEED_PRESET" in done.stdout  # the name the run uses
    done = _run("fly")
    assert done.returncode == 2
    assert f"unknown command 'fly'; allowed commands are {', '.join(sorted(COMMANDS))}" in done.stdout


def test_every_command_names_itself_in_its_usage(capsys):
    for name, module in (("train", train), ("evaluate", evaluate), ("analyse", analyse)):
        assert exit_status(module.main, ["--help"]) == 0
        assert capsys.readouterr().out.startswith(f"usage: torchrl-dali {name}")


def test_train_prints_the_last_return_rounded(monkeypatch, tmp_path, capsys):
    class Finished:
        def __init__(self, config, run_dir, resume=False, evaluate=None):
            self.agent = None

        def start_text(self):
            return "starting fresh"

        def run(self, handle_signals=False):
            summary = dict(env_steps=200, updates=80, episodes=4, last_return=32.99028396606445, stopped=True)
            return summary

        def close(self):
            pass

    monkeypatch.setattr("torchrl_dali.training.loop.Training", Finished)
    assert train.main(["--preset", "test", "--run-dir", str(tmp_path / "run")]) == 0
    out = capsys.readouterr().out
    assert "(last training return 33.0)" in out and "32.990" not in out


def test_evaluate_prints_the_random_return_beside_each_run(monkeypatch, runs, tmp_path, capsys):
    import pandas as pd

    table = pd.DataFrame(
        [
            dict(variant=v, seed=0, modality="featurized", regime="interpolate", **{"return": r}, random_return=47.5)
            for v, r in (("dali-s", 300.0), ("random", 47.5))
        ]
    )
    fake = lambda *a, **k: SimpleNamespace(ran=2, table=table, files={})  # noqa: E731
    monkeypatch.setattr("torchrl_dali.evaluation.rollouts.grid_evaluation.evaluate_runs", fake)
    argv = [runs["dali-s"], "--out", str(tmp_path / "out"), "--quick", "--no-report"]
    assert evaluate.main(argv) == 0
    out = capsys.readouterr().out
    header = next(line for line in out.splitlines() if "random_return" in line)
    row = next(line for line in out.splitlines() if line.startswith("dali-s"))
    assert header.split() == ["return", "random_return"] and row.split()[-2:] == ["300.0", "47.5"]


def test_each_analysis_has_its_own_help(capsys):
    helps = {}
    for analysis in ("probe", "counterfactual"):
        assert exit_status(analyse.main, [analysis, "--help"]) == 0
        helps[analysis] = capsys.readouterr().out
    assert "probe runs the trained acting policy" in helps["probe"]
    assert "counterfactual takes real start states" in helps["counterfactual"]
    assert "counterfactual takes" not in helps["probe"] and "probe runs" not in helps["counterfactual"]
