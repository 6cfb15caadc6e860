"""The screens' decision rule (studies/encoder_learning/decide.py) on made-up instrument outputs."""

import importlib.util
import json
from pathlib import Path

import pytest

ROOT = Path(__file__).parents[1]
spec = importlib.util.spec_from_file_location("decide", ROOT / "studies/encoder_learning/decide.py")
decide = importlib.util.module_from_spec(spec)
spec.loader.exec_module(decide)


def write(folder: Path, name: str, seed: int, gravity: float, swap: float) -> None:
    split = {"r2_episode/gravity": gravity, "r2_episode/string_length": 0.2, "swap_ratio": swap}
    split["spread_between_within"] = 0.5
    initial = {**split, "r2_episode/gravity": 0.5, "swap_ratio": 1.0}
    (folder / f"{name}_s{seed}").mkdir(parents=True)
    data = {"trained": {"interpolate": split}, "initial": {"interpolate": initial}}
    (folder / f"{name}_s{seed}" / "encoder.json").write_text(json.dumps(data))


@pytest.mark.parametrize(
    ("gravity", "swap", "verdict"),
    [
        (0.56, 1.50, "passes"),  # Δ gravity +0.06 better, swap the same
        (0.50, 1.66, "passes"),  # swap 10.7 % better
        (0.54, 1.60, "does not pass"),  # better on neither by the margin
        (0.70, 1.30, "does not pass"),  # much better Δ gravity, swap 13 % worse
        (0.40, 1.80, "does not pass"),  # swap better, Δ gravity 0.1 worse
    ],
)
def test_the_rule_needs_one_metric_better_and_neither_worse_beyond_the_margin(tmp_path, gravity, swap, verdict):
    for seed, noise in enumerate((0.0, -0.3, 0.2)):  # medians: the middle seed decides, not the mean
        write(tmp_path, "base", seed, 0.5 + noise, 1.5 + noise)
        write(tmp_path, "cand", seed, gravity + noise, swap + noise)
    base, cand = (decide.medians(tmp_path, name, [0, 1, 2]) for name in ("base", "cand"))
    assert base["delta_gravity"] == pytest.approx(0.0) and base["swap_ratio"] == pytest.approx(1.5)
    assert decide.verdict(base, cand) == verdict


def test_only_the_seeds_both_have_count_and_none_is_an_error(tmp_path, capsys):
    write(tmp_path, "base", 0, 0.5, 1.5)
    write(tmp_path, "cand", 0, 0.6, 1.5)
    write(tmp_path, "cand", 1, 0.0, 1.0)  # no baseline seed 1: left out
    decide.main([str(tmp_path), "base:cand"])
    assert "over seeds [0]" in capsys.readouterr().out
    with pytest.raises(SystemExit, match="no seed has both base and other"):
        decide.main([str(tmp_path), "base:other"])


def test_unpaired_takes_each_sides_own_seeds(tmp_path, capsys):
    for seed, gravity in enumerate((0.5, 0.4, 0.6)):
        write(tmp_path, "base", seed, gravity, 1.5)
    for seed, gravity in zip((3, 4, 5), (0.7, 0.6, 0.9), strict=True):
        write(tmp_path, "cand", seed, gravity, 1.5)
    with pytest.raises(SystemExit, match="no seed has both base and cand"):
        decide.main([str(tmp_path), "base:cand"])
    decide.main([str(tmp_path), "base:cand", "--unpaired"])
    out = capsys.readouterr().out
    assert "base over seeds [0, 1, 2], cand over [3, 4, 5]" in out
    assert "+0.200" in out and "cand against base: passes" in out  # median Δ gravity 0.2 against 0.0
