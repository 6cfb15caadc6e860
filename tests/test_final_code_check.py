"""studies/encoder_learning/final_code_check.py: the rerun inside the study seeds' range holds, outside does not."""

import importlib.util
import json
from pathlib import Path

import pandas as pd
import pytest

from torchrl_dali.envs.contexts import ContextSet, regime

pytest.importorskip("scipy")  # the IQM report's bootstrap (the eval extra)

ROOT = Path(__file__).resolve().parents[1]
spec = importlib.util.spec_from_file_location("final_code_check", ROOT / "studies/encoder_learning/final_code_check.py")
check = importlib.util.module_from_spec(spec)
spec.loader.exec_module(check)

REGIMES = ("interpolate", "extrapolate", "mixed")
TASK = "ball_in_cup-catch"
GRID = ContextSet.evaluation_grid(TASK)
#: Four grid contexts of each regime, by their grid index.
CONTEXTS = {r: [i for i, c in enumerate(GRID) if regime(TASK, c) == r][:4] for r in REGIMES}


def write_folder(folder: Path, scores: dict, instruments: dict) -> Path:
    """An evaluation folder: ``scores[(variant, seed)]`` the normalised score of every episode, 4 contexts per regime x
    2 episodes; ``instruments[seed]`` DALI-S-χ's (gravity trained, swap ratio) against initial gravity 0.5."""
    rows = []
    for (variant, seed), score in scores.items():
        for name in REGIMES:
            for c, index in enumerate(CONTEXTS[name]):
                for episode in range(2):
                    rows.append(dict(variant=variant, seed=seed, task=TASK, modality="featurized",
                                     **GRID[index], regime=name, context_index=index,
                                     episode=episode, **{"return": 1000 * (score + 0.01 * c)}, random_return=0.0,
                                     reference_return=1000.0, normalized_score=score + 0.01 * c))  # fmt: skip
    folder.mkdir(parents=True)
    pd.DataFrame(rows).to_csv(folder / "results.csv", index=False)
    for seed, (gravity, swap) in instruments.items():
        run = folder / "encoder" / f"ball_in_cup-catch_dali-s-x_featurized_double_s{seed}"
        run.mkdir(parents=True)
        trained = {"r2_episode/gravity": gravity, "swap_ratio": swap}
        initial = {"r2_episode/gravity": 0.5, "swap_ratio": 1.0}
        (run / "encoder.json").write_text(json.dumps({"trained": {"interpolate": trained},
                                                       "initial": {"interpolate": initial}}))  # fmt: skip
    return folder


def study(tmp_path):
    scores = {("random", 0): 0.0}
    scores |= {("dreamer-dr", s): 0.4 + 0.1 * s for s in range(3)}
    scores |= {("dali-s-x", s): 0.2 + 0.1 * s for s in range(3)}
    return write_folder(tmp_path / "study", scores, {0: (0.6, 1.4), 1: (0.5, 1.6), 2: (0.7, 1.8)})


def test_a_rerun_inside_every_range_holds(tmp_path, capsys):
    final = write_folder(tmp_path / "final", {("random", 0): 0.0, ("dreamer-dr", 0): 0.45, ("dali-s-x", 0): 0.3},
                         {0: (0.62, 1.5)})  # fmt: skip
    assert check.main([str(study(tmp_path)), str(final)]) == 0
    out = capsys.readouterr().out
    assert "the tables hold: 8 of 8 inside" in out


def test_a_rerun_outside_one_range_does_not_hold_and_names_it(tmp_path, capsys):
    final = write_folder(tmp_path / "final", {("random", 0): 0.0, ("dreamer-dr", 0): 0.45, ("dali-s-x", 0): 0.3},
                         {0: (0.62, 2.5)})  # fmt: skip  # swap ratio above the study's 1.8
    assert check.main([str(study(tmp_path)), str(final)]) == 1
    out = capsys.readouterr().out
    assert "dali-s-x seed 0: swap ratio" in out and "NO" in out.split("swap ratio")[1].splitlines()[0]
    assert "the tables do not hold: 7 of 8 inside" in out


def test_missing_study_seeds_are_an_error_not_a_verdict(tmp_path, capsys):
    final = write_folder(tmp_path / "final", {("random", 0): 0.0, ("dreamer-dr", 0): 0.45}, {})
    assert check.main([str(study(tmp_path)), str(final)]) == 2
    assert "dali-s-x: 3 study seeds and 0 reruns found" in capsys.readouterr().err


def test_variants_checks_only_those_reruns(tmp_path, capsys):
    final = write_folder(tmp_path / "final", {("random", 0): 0.0, ("dali-s-x", 0): 0.3}, {0: (0.62, 1.5)})
    folder = str(study(tmp_path))
    assert check.main([folder, str(final)]) == 2  # both by default: Dreamer-DR has no rerun
    assert check.main([folder, str(final), "--variants", "dali-s-x"]) == 0
    out = capsys.readouterr().out
    assert "the tables hold: 5 of 5 inside" in out and "dreamer-dr" not in out
