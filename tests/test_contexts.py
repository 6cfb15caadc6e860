"""Context features, sets, the evaluation grid and regime labels (no MuJoCo)."""

import math

import pytest
import torch

from torchrl_dali.envs import (
    TASKS,
    ContextSet,
    default_context,
    normalize_context,
    regime,
    task_features,
    validate_context,
)

TWO_FACTOR_TASKS = sorted(TASKS)


def test_paper_table_4_ranges():
    gravity, string = task_features("ball_in_cup-catch")
    assert (gravity.name, gravity.default, gravity.train, gravity.extrapolate) == (
        "gravity",
        9.81,
        (4.9, 14.7),
        (0.98, 19.6),
    )
    assert (string.name, string.default, string.train, string.extrapolate) == (
        "string_length",
        0.3,
        (0.15, 0.45),
        (0.03, 0.6),
    )
    for task in ("walker-walk", "quadruped-walk"):
        gravity, strength = task_features(task)
        assert gravity.train == (4.9, 14.7)
        assert (strength.name, strength.default, strength.train, strength.extrapolate) == (
            "actuator_strength",
            1.0,
            (0.5, 1.5),
            (0.1, 2.0),
        )


@pytest.mark.parametrize("task", TWO_FACTOR_TASKS)
def test_evaluation_grid_counts_and_labels(task):
    grid = ContextSet.evaluation_grid(task)
    assert len(grid) == 84
    assert grid.regime_counts() == {"interpolate": 13, "extrapolate": 49, "mixed": 22}
    as_tuples = [tuple(c.values()) for c in grid]
    assert len(set(as_tuples)) == 84, "the grid has duplicate contexts"
    assert as_tuples.count(tuple(default_context(task).values())) == 1
    first, second = task_features(task)
    for context, label in zip(grid, grid.regimes):
        inside = [f.in_train_range(context[f.name]) for f in (first, second)]
        # every grid value lies within the extrapolation bounds
        for f in (first, second):
            assert f.extrapolate[0] <= context[f.name] <= f.extrapolate[1]
        if label == "interpolate":
            assert all(inside)
        elif label == "mixed":
            assert sum(inside) == 1
            assert all(not math.isclose(context[f.name], f.default) for f in (first, second))
        else:
            assert not all(inside)


def test_regime_rule():
    task = "ball_in_cup-catch"
    assert regime(task, {"gravity": 12.0}) == "interpolate"
    assert regime(task, {"gravity": 12.0, "string_length": 0.2}) == "interpolate"
    assert regime(task, {"gravity": 2.0}) == "extrapolate"
    assert regime(task, {"string_length": 0.5}) == "extrapolate"
    assert regime(task, {"gravity": 2.0, "string_length": 0.2}) == "mixed"
    assert regime(task, {"gravity": 12.0, "string_length": 0.55}) == "mixed"
    assert regime(task, {"gravity": 2.0, "string_length": 0.55}) == "extrapolate"
    # the train range is closed
    assert regime(task, {"gravity": 4.9, "string_length": 0.45}) == "interpolate"


@pytest.mark.parametrize("task", TWO_FACTOR_TASKS)
def test_regimes_survive_float32_round_trips(task):
    grid = ContextSet.evaluation_grid(task)
    as_float32 = [{k: float(torch.tensor(v, dtype=torch.float32)) for k, v in c.items()} for c in grid]
    assert [regime(task, c) for c in as_float32] == list(grid.regimes)


@pytest.mark.parametrize("task", TWO_FACTOR_TASKS)
def test_training_sets(task):
    first, second = task_features(task)
    single_0 = ContextSet.from_name(task, "single_0", seed=3)
    single_1 = ContextSet.from_name(task, "single_1", seed=3)
    double = ContextSet.from_name(task, "double", seed=3)
    assert len(single_0) == len(single_1) == len(double) == 100
    for varied, fixed, cs in ((first, second, single_0), (second, first, single_1)):
        values = [c[varied.name] for c in cs]
        assert all(varied.in_train_range(v) for v in values)
        assert len(set(values)) == 100
        assert all(c[fixed.name] == fixed.default for c in cs)
        # uniform over the range: both halves are populated
        mid = sum(varied.train) / 2
        assert 30 < sum(v < mid for v in values) < 70
    assert set(double.regimes) == {"interpolate"}
    # the sets are independent draws, not the same stream reused
    assert not {c[first.name] for c in double} & {c[first.name] for c in single_0}
    assert len({c[first.name] for c in double}) == len({c[second.name] for c in double}) == 100


def test_sets_are_seeded():
    task = "walker-walk"
    assert ContextSet.from_name(task, "double", seed=1) == ContextSet.from_name(task, "double", seed=1)
    assert ContextSet.from_name(task, "double", seed=1) != ContextSet.from_name(task, "double", seed=2)
    assert len(ContextSet.from_name(task, "double", num_contexts=7)) == 7


def test_user_list_is_completed_with_defaults():
    cs = ContextSet("walker-walk", [{"gravity": 3.0}, {"actuator_strength": 0.0}])
    assert cs[0] == {"gravity": 3.0, "actuator_strength": 1.0}
    assert cs[1] == {"gravity": 9.81, "actuator_strength": 0.0}
    torch.testing.assert_close(cs.as_tensor(), torch.tensor([[3.0, 1.0], [9.81, 0.0]]))
    assert cs[1:].task == "walker-walk" and len(cs[1:]) == 1


def test_normalize_context():
    task = "ball_in_cup-catch"
    values = torch.tensor([[4.9, 0.15], [14.7, 0.45], [9.8, 0.3], [19.6, 0.6]])
    out = normalize_context(task, values)
    assert out[0].tolist() == pytest.approx([-1.0, -1.0])
    assert out[1].tolist() == pytest.approx([1.0, 1.0])
    assert out[2].tolist() == pytest.approx([0.0, 0.0], abs=1e-6)
    assert (out[3] > 1).all()
    with pytest.raises(ValueError, match="expected 2 context features"):
        normalize_context(task, torch.zeros(3))


@pytest.mark.parametrize(
    "task, context, match",
    [
        ("cartpole-swingup", {}, r"unknown task 'cartpole-swingup'.*ball_in_cup-catch"),
        ("walker-walk", {"string_length": 0.3}, r"\['string_length'\] do not exist.*'actuator_strength'"),
        ("walker-walk", {"gravity": 0.0}, r"non-physical value 0.0 .*'gravity'.*in \(0.0, 100.0\]"),
        ("walker-walk", {"gravity": -9.81}, r"non-physical value -9.81"),
        ("walker-walk", {"gravity": float("nan")}, r"non-physical value nan"),
        ("walker-walk", {"gravity": float("inf")}, r"non-physical value inf"),
        ("walker-walk", {"actuator_strength": -0.1}, r"non-physical value -0.1 .*in \[0.0, 5.0\]"),
        ("ball_in_cup-catch", {"string_length": 0.0}, r"non-physical value 0.0 .*'string_length'"),
        ("ball_in_cup-catch", {"gravity": "heavy"}, r"must be a number, got 'heavy'"),
    ],
)
def test_bad_contexts_are_rejected(task, context, match):
    with pytest.raises(ValueError, match=match):
        validate_context(task, context)
    if task in TASKS:
        with pytest.raises(ValueError, match=match):
            ContextSet(task, [{}, context])


def test_actuator_strength_zero_is_physical():
    assert validate_context("walker-walk", {"actuator_strength": 0.0})["actuator_strength"] == 0.0


def test_bad_set_names():
    with pytest.raises(ValueError, match=r"unknown context set 'triple'.*'double'"):
        ContextSet.from_name("walker-walk", "triple")
    with pytest.raises(ValueError, match="at least one context"):
        ContextSet("walker-walk", [])
    with pytest.raises(ValueError, match="num_contexts must be an integer >= 1, got 0"):
        ContextSet.from_name("walker-walk", "double", num_contexts=0)
