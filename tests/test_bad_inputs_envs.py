"""Bad inputs to envs, context sets, grid files, the acting policy and the world-model loss.

Each is rejected with a clear message before any env step (or any update):
a table of input -> expected exception type and message fragment.
"""

import json
import re
import signal

import numpy as np
import pytest
import torch
from tensordict import TensorDict
from torchrl.envs.libs.dm_control import DMControlWrapper

from torchrl_dali.envs import TASKS, ContextSet, make_env, validate_context
from torchrl_dali.envs.physics import ContextualPhysics

BALL = "ball_in_cup-catch"


@pytest.fixture
def no_env_step(monkeypatch):
    """Any step of a dm_control env fails the test (``reset=True``: any reset too)."""

    def forbid(reset: bool = False):
        def fail(*args, **kwargs):
            raise AssertionError("the env was stepped or reset before the bad input was rejected")

        monkeypatch.setattr(DMControlWrapper, "_step", fail)
        if reset:
            monkeypatch.setattr(DMControlWrapper, "_reset", fail)

    return forbid


def _range(low, high):
    return re.escape(f"{low}, {high}]")


MAKE_ENV_CASES = [
    # 1. the hang: dm_control's ball_in_cup reset never returns from L = 0.975
    (BALL, dict(contexts=[{"string_length": 1.0}]), ValueError, r"value 1.0 .*'string_length'.*\[0.025, 0.9\]"),
    (BALL, dict(contexts=[{"string_length": 0.975}]), ValueError, r"value 0.975 .*from 0.975 never"),
    (BALL, dict(contexts=[{"string_length": 0.01}]), ValueError, r"value 0.01 .*ball's radius"),
    # 5. silently accepted before
    ("walker-walk", dict(contexts=[{"gravity": 1e9}]), ValueError, r"value 1000000000.0 .*'gravity'.*\(0.0, 100.0\]"),
    ("walker-walk", dict(contexts=[{"gravity": 1e12}]), ValueError, r"mjWARN_BADQACC at 1e12"),
    ("walker-walk", dict(contexts=[{"actuator_strength": 1e6}]), ValueError, _range(0.0, 5.0)),
    ("quadruped-walk", dict(contexts=[{"actuator_strength": 3.0}]), ValueError, _range(0.0, 2.5)),
    ("walker-walk", dict(contexts=[{"gravity": True}]), ValueError, r"'gravity' must be a number, got True"),
    ("walker-walk", dict(contexts=[{"gravity": np.bool_(True)}]), ValueError, r"'gravity' must be a number"),
    ("walker-walk", dict(contexts=[{"gravity": "9.81"}]), ValueError, r"must be a number, got '9.81'"),
    ("walker-walk", dict(modality="pixels", image_size=0), ValueError, r"image_size must be an integer >= 1, got 0"),
    ("walker-walk", dict(modality="pixels", image_size=True), ValueError, r"image_size must be an integer >= 1"),
    ("walker-walk", dict(modality="pixels", image_size=1000), ValueError, r"image_size must be .*\[1, 480\].*1000"),
    ("walker-walk", dict(action_repeat=True), ValueError, r"action_repeat must be a positive integer, got True"),
    # 6. tracebacks before
    ("walker-walk", dict(contexts={"gravity": 3.0}), TypeError, r"single mapping \{'gravity': 3.0\}: wrap it in"),
    ("walker-walk", dict(contexts=["gravity"]), TypeError, r"'gravity' is not a mapping"),
    ("walker-walk", dict(contexts=42), TypeError, r"a set name .*a ContextSet or a list .*got 42"),
    ("walker-walk", dict(contexts=None), TypeError, r"a set name .*got None"),
    ("walker-walk", dict(seed=-1), ValueError, r"seed must be an integer in \[0, 4294967295\], got -1"),
    ("walker-walk", dict(seed=2**32), ValueError, r"seed must be an integer in \[0, 4294967295\], got 4294967296"),
    ("walker-walk", dict(seed=1.5), ValueError, r"seed must be an integer .*got 1.5"),
    ("walker-walk", dict(contexts="double", context_seed=-1), ValueError, r"context_seed must be an integer >= 0"),
    ("walker-walk", dict(contexts="double", context_seed=0.5), ValueError, r"context_seed must be .*got 0.5"),
]


@pytest.mark.parametrize("task, kwargs, error, match", MAKE_ENV_CASES)
def test_make_env_rejects(task, kwargs, error, match, no_env_step):
    no_env_step(reset=True)
    with pytest.raises(error, match=match):
        make_env(task, **kwargs)


@pytest.mark.parametrize(
    "kwargs, match",
    [
        (dict(num_contexts=2.5), r"num_contexts must be an integer >= 1, got 2.5"),
        (dict(num_contexts=True), r"num_contexts must be an integer >= 1, got True"),
        (dict(seed=-3), r"context seed must be an integer >= 0, got -3"),
    ],
)
def test_context_set_from_name_rejects(kwargs, match):
    with pytest.raises(ValueError, match=match):
        ContextSet.from_name("walker-walk", "double", **kwargs)


def test_every_paper_value_is_allowed_and_numbers_of_any_kind_are_accepted():
    for task, features in TASKS.items():
        for f in features:
            for value in (*f.extrapolate, *f.train, f.default, *f.grid_values):
                assert f.check(value) == value
        grid = ContextSet.evaluation_grid(task)
        assert len(grid) == 84
    assert validate_context("walker-walk", {"gravity": np.float32(3.0), "actuator_strength": torch.tensor(2.0)}) == {
        "gravity": 3.0,
        "actuator_strength": 2.0,
    }


@pytest.mark.parametrize(
    "grid, match",
    [
        ([{"gravity": 1e9}], r"bad context grid: non-physical value 1000000000.0 for context feature 'gravity'"),
        ([{"gravity": True}], r"bad context grid: context feature 'gravity' must be a number, got True"),
        ([{"string_length": 1.0}], r"bad context grid: non-physical value 1.0 .*'string_length'"),
        ({"contexts": {"gravity": 3.0}}, r"bad context grid: expected a list of \{feature: value\} objects"),
    ],
)
def test_a_bad_grid_file_fails_evaluate_before_any_episode(grid, match, tmp_path, monkeypatch, capsys):
    pytest.importorskip("pandas")
    from torchrl_dali.cli import evaluate as cli
    from torchrl_dali.evaluation.rollouts.grid_evaluation import load_contexts

    path = tmp_path / "grid.json"
    path.write_text(json.dumps(grid))
    with pytest.raises(ValueError, match=re.escape(str(path)) + ".*" + match):
        load_contexts(BALL, path)

    def no_episodes(*args, **kwargs):
        raise AssertionError("episodes ran")

    monkeypatch.setattr("torchrl_dali.evaluation.rollouts.grid_evaluation.evaluate_runs", no_episodes)
    out = tmp_path / "eval"
    assert cli.main(["--out", str(out), "--task", BALL, "--no-report", "--contexts", str(path)]) == 2
    assert re.search(match, capsys.readouterr().err)
    assert not (out / "results.jsonl").exists()


class _Hang(Exception):
    pass


@pytest.fixture
def alarm():
    """Turns a reset that would hang into a test failure after 60 s."""

    def ring(signum, frame):
        raise _Hang("reset did not return")

    previous = signal.signal(signal.SIGALRM, ring)
    signal.alarm(60)
    yield
    signal.alarm(0)
    signal.signal(signal.SIGALRM, previous)


def test_a_ball_in_cup_reset_that_cannot_place_the_ball_raises(alarm):
    from dm_control import suite

    env = suite.load("ball_in_cup", "catch", task_kwargs={"random": 0})
    setter = ContextualPhysics(env, BALL)
    env.physics.model.body_pos[setter._ball, 2] = -1.0  # every draw of the task's box is under the floor
    with pytest.raises(RuntimeError, match=r"no collision-free initial ball position in 1000 draws"):
        env.reset()


@pytest.mark.parametrize("length", [0.3, 0.6, 0.9])
def test_the_bounded_ball_draw_gives_dm_controls_starts(length):
    from dm_control import suite

    starts = []
    for own in (True, False):
        env = suite.load("ball_in_cup", "catch", task_kwargs={"random": 3})
        ContextualPhysics(env, BALL).apply({"string_length": length})
        if not own:
            del env.task.initialize_episode  # dm_control's own, unbounded draw
        starts.append([env.reset().observation["position"].copy() for _ in range(5)])
    np.testing.assert_array_equal(starts[0], starts[1])


def _agent(variant, window=4):
    from torchrl_dali.agent import make_agent

    env = make_env(BALL)
    return env, make_agent(variant, env, size="tiny", window=window)


def test_the_policy_on_an_unprimed_env_says_to_prime_it(no_env_step, monkeypatch):
    env, agent = _agent("dali-s")
    no_env_step()
    with pytest.raises(KeyError, match=r"no 'state' entry.*call agent\.prime_env\(env\)"):
        env.rollout(3, agent.policy)
    monkeypatch.undo()
    td = agent.prime_env(env).rollout(2, agent.policy)  # primed, it acts
    assert td["next", "belief"].shape[0] == 2


@pytest.mark.parametrize(
    "variant, shape, match",
    [
        # a flat SliceSampler sample: 4 slices of T steps read as one sequence
        ("dali-s-x", lambda T: [4 * T], r"needs a \[B, T\] sample .*got batch size \[.*output_layout='batch_time'"),
        ("dali-s", lambda T: [T], r"needs a \[B, T\] sample"),
        # too short: one error naming agent.sample_length(L)
        ("dali-s-x", lambda T: [2, T - 1], r"T=\d+ steps, it needs at least \d+ .*L_cross.*agent\.sample_length\(L\)"),
        ("dali-s", lambda T: [2, T - 1], r"it needs at least \d+ \(history=3 .*agent\.sample_length\(L\)"),
        ("dreamer-dr", lambda T: [2, 0], r"T=0 steps, it needs at least 1 .*agent\.sample_length\(L\)"),
    ],
)
def test_the_world_model_loss_rejects_samples_it_cannot_read(variant, shape, match, monkeypatch):
    _, agent = _agent(variant)
    loss = agent.world_model_loss

    def no_update(*args, **kwargs):
        raise AssertionError("the loss ran before the sample was checked")

    for phase in ("_context", "_world_model", "_context_learning", "_context_inputs"):
        monkeypatch.setattr(type(loss), phase, no_update)
    T = agent.sample_length(1)
    with pytest.raises(ValueError, match=match) as error:
        loss(TensorDict({}, shape(T)))
    if "at least" in match:
        assert f"at least {T} " in str(error.value)
