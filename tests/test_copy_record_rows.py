"""studies/encoder_learning/copy_record_rows.py: a study's rows of some variants, copied into a new study."""

import gzip
import importlib.util
import json
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
spec = importlib.util.spec_from_file_location("copy_record_rows", ROOT / "studies/encoder_learning/copy_record_rows.py")
copy_record_rows = importlib.util.module_from_spec(spec)
spec.loader.exec_module(copy_record_rows)


def write_record(folder: Path) -> Path:
    """Two episodes of each of variants a, b and the random policy; run identities of a and b, seed 0."""
    folder.mkdir()
    with gzip.open(folder / "results.jsonl.gz", "wt") as f:
        for variant in ("a", "b", "random"):
            for episode in range(2):
                f.write(json.dumps({"variant": variant, "seed": 0, "episode": episode, "return": 1.0}) + "\n")
    runs = {f"{v} seed 0 (featurized)": {"path": f"/old/{v}_s0/checkpoints/state.pt", "weights": v} for v in "ab"}
    (folder / "runs.json").write_text(json.dumps(runs))
    (folder / "plan.json").write_text('{"episodes": 2}')
    return folder


def test_copies_the_variants_rows_and_the_random_policys_with_their_identities_moved(tmp_path):
    record, out = write_record(tmp_path / "record"), tmp_path / "out"
    copy_record_rows.main(record, out, Path("/new"), ["a"])
    rows = [json.loads(line) for line in (out / "results.jsonl").read_text().splitlines()]
    assert sorted({r["variant"] for r in rows}) == ["a", "random"] and len(rows) == 4
    identities = json.loads((out / "runs.json").read_text())
    assert identities == {"a seed 0 (featurized)": {"path": "/new/a_s0/checkpoints/state.pt", "weights": "a"}}
    assert (out / "plan.json").read_text() == '{"episodes": 2}'


def test_refuses_a_study_with_results_and_a_variant_without_rows(tmp_path):
    record, out = write_record(tmp_path / "record"), tmp_path / "out"
    copy_record_rows.main(record, out, Path("/new"), ["a"])
    with pytest.raises(SystemExit, match="exists"):
        copy_record_rows.main(record, out, Path("/new"), ["b"])
    with pytest.raises(SystemExit, match=r"no rows of \['c'\]"):
        copy_record_rows.main(record, tmp_path / "other", Path("/new"), ["a", "c"])
    assert not (tmp_path / "other" / "results.jsonl").exists()
