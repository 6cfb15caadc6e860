"""The lean-stack benchmark's harness: interleaved rounds, medians and ratios, the correctness column, the rule."""

from __future__ import annotations

import json
import math
import sys
from pathlib import Path

import pytest
import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "benchmarks"))

import bench_lean_stack  # noqa: E402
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


def test_rule_retires_lean_only_for_a_close_option_with_lean_values():
    ok = {"status": "ok", "same": True}
    rows = {
        "lean": {**ok, "ratio_cpu": 1.0},
        "torchrl": {**ok, "ratio_cpu": 1.6, "pays_cpu": 1.0},
        "torchrl+compile": {"status": "ok", "same": False, "ratio_cpu": 0.5},  # faster, computes something else
        "torchrl+scan": {**ok, "ratio_cpu": 1.2},
        "torchrl+fused-rollout": {**ok, "ratio_cpu": 1.1, "pays_cpu": 1.45},
        "torchrl+lean-heads": {**ok, "ratio_cpu": 1.5, "pays_cpu": 1.07},
    }
    decision = bench_lean_stack.decide(rows)
    assert decision["best"] == "torchrl+scan" and decision["retire_lean"] is True
    assert decision["pieces_paying_1.25x"] == ["fused-rollout"]
    rows["torchrl+scan"]["ratio_cpu"] = 1.3
    assert bench_lean_stack.decide(rows)["retire_lean"] is False


@pytest.fixture
def restore_torch_settings():
    threads, fallback = torch.get_num_threads(), torch._inductor.config.fallback_random
    yield
    torch.set_num_threads(threads)
    torch._inductor.config.fallback_random = fallback


@pytest.mark.slow  # a real update per option: ~81 s at load 15
def test_the_benchmark_runs_on_the_test_preset_with_a_ratio_and_a_difference_per_option(
    tmp_path, restore_torch_settings, capsys
):
    out = tmp_path / "lean_stack.json"
    options = "lean,torchrl,torchrl+fused-rollout"
    bench_lean_stack.main(["--presets", "test", "--rounds", "1", "--options", options, "--json", str(out)])
    result = json.loads(out.read_text())
    rows = result["presets"]["test"]["options"]
    assert sorted(rows) == sorted(options.split(","))
    assert all(row["status"] == "ok" and row["ratio_cpu"] > 0 and len(row["cpu"]) == 1 for row in rows.values())
    assert rows["lean"]["ratio_cpu"] == 1.0 and rows["lean"]["loss_diff"] == rows["lean"]["grad_diff"] == 0.0
    # TorchRL's evaluation computes lean's values up to float rounding, not bit for bit.
    assert rows["torchrl"]["same"] and 0 < rows["torchrl"]["grad_rel"] <= bench_lean_stack.SAME_RTOL
    assert result["meta"]["load_before"]["loadavg"] and result["meta"]["load_after"]["uptime"]
    assert result["presets"]["test"]["decision"]["clock"] == "cpu"
    assert "torchrl+fused-rollout" in capsys.readouterr().out  # the printed table


def test_correctness_column_sees_different_weights():
    config = bench_lean_stack.build_config("test", "dali-s-x")
    from bench_update import synthetic_sample

    a = bench_lean_stack.build_option("lean", config, None)
    b = bench_lean_stack.build_option("lean", config, None)
    length = a.agent.sample_length(config.sequence_length)
    sample = synthetic_sample(config.batch_size, length)
    values = []
    for option in (a, b):
        torch.manual_seed(1)
        option.agent.optimizer().zero_grad(set_to_none=True)
        losses = option.agent.forward_backward(sample)
        values.append((bench_lean_stack.loss_values(losses), bench_lean_stack.gradients(option.agent)))
    assert harness.max_abs_difference(values[0][1], values[1][1])["abs"] == 0.0  # same seed: same weights
    with torch.no_grad():
        next(iter(b.agent.world_model.parameters())).add_(0.1)
    b.agent.optimizer().zero_grad(set_to_none=True)
    torch.manual_seed(1)
    b.agent.forward_backward(sample)
    assert harness.max_abs_difference(values[0][1], bench_lean_stack.gradients(b.agent))["abs"] > 0


def test_harness_examples_hold():
    import doctest

    result = doctest.testmod(harness)
    assert result.attempted >= 4 and result.failed == 0
