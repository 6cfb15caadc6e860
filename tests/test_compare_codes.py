"""studies/encoder_learning/compare_codes.py: the study on two codes as one table (post hoc)."""

import importlib.util
import json
from pathlib import Path

import pytest

from torchrl_dali.envs.contexts import ContextSet, regime

pytest.importorskip("scipy")  # the report's bootstrap (the eval extra)

ROOT = Path(__file__).resolve().parents[1]
spec = importlib.util.spec_from_file_location("compare_codes", ROOT / "studies/encoder_learning/compare_codes.py")
compare_codes = importlib.util.module_from_spec(spec)
spec.loader.exec_module(compare_codes)

TASK = "ball_in_cup-catch"
GRID = ContextSet.evaluation_grid(TASK)
CONTEXTS = [i for r in compare_codes.REGIMES for i in [j for j, c in enumerate(GRID) if regime(TASK, c) == r][:3]]


def write_folder(folder: Path, returns: dict) -> Path:
    """An episode log: ``returns[(variant, seed)]`` the return of every episode (3 contexts per regime x 2 episodes,
    a context's index added so that contexts differ), the random policy's 0."""
    folder.mkdir()
    with open(folder / "results.jsonl", "w") as f:
        for (variant, seed), value in {**returns, ("random", 0): 0.0}.items():
            for index in CONTEXTS:
                for episode in range(2):
                    f.write(json.dumps(dict(variant=variant, seed=seed, task=TASK, modality="featurized",
                                            **GRID[index], regime=regime(TASK, GRID[index]), context_index=index,
                                            episode=episode, **{"return": value + index})) + "\n")  # fmt: skip
    return folder


def test_a_better_final_code_scores_above_and_the_random_policy_is_not_a_variant(tmp_path):
    study = write_folder(tmp_path / "study", {("a", s): 100.0 for s in range(3)} | {("b", 0): 500.0})
    final = write_folder(tmp_path / "final", {("a", s): 600.0 for s in range(2)})
    variants, iqm, poi, table = compare_codes.compare(study, final)
    assert variants == ["a"]  # b has no final-code runs; random is neither
    assert set(iqm.variant) == {"a", "a@final"} and set(poi.variant_x) == {"a@final"}
    assert (poi.poi == 1.0).all() and (poi.ci_low == 1.0).all()
    before = iqm[(iqm.variant == "a") & (iqm.regime == "mixed")].value.item()
    after = iqm[(iqm.variant == "a@final") & (iqm.regime == "mixed")].value.item()
    assert after > before
    text = compare_codes.markdown(variants, iqm, poi, table)
    assert "| a (3 / 2) | extrapolate |" in text and text.count("\n") == 2 + 3


def test_no_shared_variant_is_an_error(tmp_path):
    study = write_folder(tmp_path / "study", {("a", 0): 1.0})
    final = write_folder(tmp_path / "final", {("b", 0): 1.0})
    with pytest.raises(SystemExit, match="no variant is in both"):
        compare_codes.compare(study, final)


def test_pooled_runs_are_six_seeds_and_the_headline_is_compared_with_the_rest(tmp_path):
    study = write_folder(tmp_path / "study", {("dali-s", s): 100.0 for s in range(3)} | {("b", 0): 500.0})
    final = write_folder(tmp_path / "final", {("dali-s", s): 100.0 for s in range(3)} | {("b", 0): 50.0})
    iqm, poi, table = compare_codes.pooled(study, final, headlines=("dali-s",))
    assert sorted(set(table[table.variant == "dali-s"].seed)) == [0, 1, 2, 3, 4, 5]
    assert sorted(set(table[table.variant == "b"].seed)) == [0, 3]
    assert set(zip(poi.variant_x, poi.variant_y)) == {("dali-s", "b")} and set(iqm.variant) == {"dali-s", "b"}
    text = compare_codes.pooled_markdown(iqm, poi, table)
    assert "| dali-s (6) |" in text and "| b (2) |" in text and "| dali-s over b |" in text


def test_seeds_keep_only_those_runs_of_either_folder_and_the_random_policy(tmp_path):
    study = write_folder(tmp_path / "study", {("a", 0): 100.0, ("a", 1): 900.0})
    final = write_folder(tmp_path / "final", {("a", 0): 200.0, ("a", 2): 50.0})
    _, iqm, poi, table = compare_codes.compare(study, final, seeds=[0])
    assert set(table[table.variant != "random"].seed) == {0}
    assert (poi.poi == 1.0).all()  # seed 0: 200 above 100; with every seed the final code would not win
    _, _, every, _ = compare_codes.compare(study, final)
    assert (every.poi < 1.0).all()
