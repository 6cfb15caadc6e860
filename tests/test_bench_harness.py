"""The benchmark suite's timing harness, and the two-checkout update benchmark's summary."""

from __future__ import annotations

import json
import math
import sys
from pathlib import Path

import pytest
import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "benchmarks"))

import bench_update_vs_baseline  # noqa: E402
import harness  # noqa: E402


def test_rounds_interleave_options_and_time_each_call():
    calls = []
    fns = {name: (lambda name=name: calls.append(name)) for name in "abc"}
    times = harness.interleaved_rounds(fns, rounds=2, warmup=1)
    assert calls == list("abc") * 3  # one warm-up round, then ABC ABC
    assert all(len(times[name]["wall"]) == len(times[name]["cpu"]) == 2 for name in "abc")
    with pytest.raises(ValueError, match="rounds=0"):
        harness.interleaved_rounds(fns, rounds=0)


def test_summary_gives_medians_and_ratios_to_the_baseline():
    times = {"a": {"wall": [1.0, 3.0, 2.0], "cpu": [1.0, 1.0, 1.0]}, "b": {"wall": [4.0, 5.0, 100.0], "cpu": [2, 3, 4]}}
    rows = harness.summarize(times, baseline="a")
    assert rows["b"]["median_wall"] == 5.0 and rows["b"]["ratio_wall"] == 2.5
    assert rows["b"]["ratio_cpu"] == 3.0 and rows["a"]["ratio_cpu"] == 1.0
    with pytest.raises(KeyError, match="'z' was not timed"):
        harness.summarize(times, baseline="z")


def test_difference_is_zero_for_equal_values_and_sees_a_change():
    ref = {"x": torch.tensor([1.0, -4.0]), "g": torch.zeros(3)}
    assert harness.max_abs_difference(ref, {k: v.clone() for k, v in ref.items()})["abs"] == 0.0
    moved = harness.max_abs_difference(ref, {"x": torch.tensor([1.0, -3.0]), "g": torch.zeros(3)})
    assert moved["abs"] == 1.0 and moved["rel"] == 0.25
    assert harness.max_abs_difference(ref, {"x": torch.zeros(3), "g": torch.zeros(3)})["abs"] == math.inf
    assert harness.max_abs_difference({"g": torch.ones(1)}, {"g": None})["missing"] == ["g"]


def test_json_keeps_non_finite_numbers_valid(tmp_path):
    path = harness.write_json(tmp_path / "out.json", {"r": [math.inf, 1.5]})
    assert json.loads(path.read_text()) == {"r": ["inf", 1.5]}


def test_update_vs_baseline_takes_medians_of_round_medians_and_the_ratio():
    rounds = {
        "today": [
            {"cpu": [1.0, 2.0, 9.0], "wall": [2.0], "finite": True},
            {"cpu": [3.0], "wall": [4.0], "finite": True},
        ],
        "new": [
            {"cpu": [3.0, 3.0, 1.0], "wall": [5.0], "finite": True},
            {"cpu": [5.0], "wall": [5.0], "finite": False},
        ],
    }
    summary = bench_update_vs_baseline.summarize(rounds)
    assert summary["today"]["cpu"] == 2.5 and summary["new"]["cpu"] == 4.0  # medians of 2 and 3, of 3 and 5
    assert summary["ratio_cpu"] == 1.6 and summary["ratio_wall"] == 5.0 / 3.0
    assert summary["today"]["finite"] and not summary["new"]["finite"] and summary["new"]["rounds"] == 2


def test_harness_examples_hold():
    import doctest

    result = doctest.testmod(harness)
    assert result.attempted >= 4 and result.failed == 0
