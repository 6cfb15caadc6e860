"""The benchmark suite's harness (interleaved rounds, medians, ratios, the JSON record), its table of goals, and
the two-checkout update benchmark's summary."""

from __future__ import annotations

import json
import math
import sys
from pathlib import Path

import pytest
import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "benchmarks"))

import bench_replay_history  # noqa: E402
import bench_update_vs_baseline  # noqa: E402
import goals  # noqa: E402
import harness  # noqa: E402


def test_rounds_interleave_options_after_the_warmup():
    calls = []
    times = harness.interleaved_rounds({n: (lambda n=n: calls.append(n)) for n in "ab"}, rounds=3, warmup=2)
    assert calls == list("ab") * 5
    assert [len(times[n]["wall"]) for n in "ab"] == [3, 3] and [len(times[n]["cpu"]) for n in "ab"] == [3, 3]
    with pytest.raises(ValueError, match="warmup=-1"):
        harness.interleaved_rounds({"a": lambda: None}, rounds=1, warmup=-1)


def test_per_round_ratios_pair_each_round_with_its_own_baseline():
    # the load doubles in the last round: each round's ratio is 2, the ratio of the medians is not
    times = {"a": {"wall": [1.0, 1.0, 4.0]}, "b": {"wall": [2.0, 2.0, 8.0]}, "c": {"wall": [1.0, 3.0, 4.0]}}
    ratios = harness.per_round_ratios(times, baseline="a")
    assert ratios == {"a": 1.0, "b": 2.0, "c": 1.0}
    assert harness.summarize({k: {**v, "cpu": v["wall"]} for k, v in times.items()}, "a")["c"]["ratio_wall"] == 3.0
    with pytest.raises(KeyError, match="'z' was not timed"):
        harness.per_round_ratios(times, baseline="z")
    with pytest.raises(KeyError, match="clock 'cpu' was not recorded"):
        harness.per_round_ratios(times, baseline="a", clock="cpu")


def test_the_record_holds_arguments_load_and_tables_and_refuses_a_table_twice(tmp_path):
    record = harness.Record("bench_x.py", {"out": tmp_path / "o", "rounds": 2})
    times = {"old": {"wall": [2.0, 4.0], "cpu": [1.0, 1.0]}, "new": {"wall": [1.0, 1.0], "cpu": [2.0, 2.0]}}
    rows = record.add_timing("t", times, baseline="old", steps=10)
    assert rows["new"]["ratio_wall"] == 1.0 / 3.0 and rows["new"]["ratio_cpu"] == 2.0
    with pytest.raises(ValueError, match="table 't' is already in the record"):
        record.add("t", [])
    assert record.write(None) is None and "load_after" not in record.payload
    saved = json.loads(record.write(tmp_path / "r.json").read_text())
    assert saved["args"] == {"out": str(tmp_path / "o"), "rounds": 2}
    assert saved["tables"]["t"]["times"]["old"]["wall"] == [2.0, 4.0] and saved["tables"]["t"]["steps"] == 10
    assert len(saved["load_before"]["loadavg"]) == 3 and len(saved["load_after"]["loadavg"]) == 3


def test_a_converted_benchmark_writes_its_interleaved_rounds_to_json(tmp_path, capsys):
    out = tmp_path / "replay.json"
    assert bench_replay_history.main(["--episodes", "1", "--rounds", "2", "--json", str(out)]) == 0
    saved = json.loads(out.read_text())
    assert saved["benchmark"] == "bench_replay_history.py" and saved["args"]["rounds"] == 2
    kinds, layouts = ("featurized", "pixels"), ("contiguous", "fragmented (2 envs)")
    layouts = [f"{kind} {layout}" for kind in kinds for layout in layouts]
    assert list(saved["tables"]) == layouts
    printed = capsys.readouterr().out
    for layout in layouts:
        table = saved["tables"][layout]
        assert table["baseline"] == "baseline" and [len(table["times"][n]["wall"]) for n in table["rows"]] == [2, 2]
        history, base = table["rows"]["history"], table["rows"]["baseline"]
        assert history["ratio_wall"] == pytest.approx(history["median_wall"] / base["median_wall"])
        assert f"ratio {history['ratio_wall']:.2f}" in printed


def test_the_readme_shows_the_goals_and_every_script_has_one():
    assert goals.readme_table() == goals.markdown_table(goals.checked_goals())
    assert goals.main(["--check"]) == 0
    scripts = {p.name for p in (ROOT / "benchmarks").glob("*.py")} - {"harness.py", "goals.py"}
    assert scripts == {goal["script"] for goal in goals.GOALS}


def test_a_goal_with_a_wrong_kind_field_or_script_is_refused(tmp_path):
    good = dict(goals.GOALS[0])
    with pytest.raises(ValueError, match="kind 'speed'; allowed"):
        goals.checked_goals(({**good, "kind": "speed"},))
    with pytest.raises(ValueError, match="each needs exactly"):
        goals.checked_goals(({k: v for k, v in good.items() if k != "where"},))
    with pytest.raises(ValueError, match="is not in"):
        goals.checked_goals((good,), folder=tmp_path)
    (tmp_path / "README.md").write_text("no markers here")
    with pytest.raises(ValueError, match="lacks the goal markers"):
        goals.readme_table(tmp_path / "README.md")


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


def test_update_vs_baseline_new_set_reaches_only_the_new_side():
    # The test preset's K is 4; K = 8 adds 4 steps of window history to each replay slice.
    payload = bench_update_vs_baseline.main(
        ["--today", ".", "--quick", "--variants", "dali-s", "--new-set", "window=8", "--warmup", "0"]
    )
    today, new = (payload["results"]["dali-s"][side][0]["sample_length"] for side in ("today", "new"))
    assert new == today + 4 and payload["new_set"] == ["window=8"]
