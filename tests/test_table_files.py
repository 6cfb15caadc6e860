"""Committed results are gzip-compressed: every reader finds `x.jsonl.gz` for `x.jsonl`, a resumed log appends
to plain text, and the committed tables read the same as before compression."""

import gzip
import json
from pathlib import Path

import pytest

pd = pytest.importorskip("pandas")

from torchrl_dali.evaluation.statistics.scores import (  # noqa: E402
    ResultsLog,
    completed_episodes,
    read_results,
    result_row,
    write_results,
)
from torchrl_dali.evaluation.statistics.table_files import open_table, read_table_text, resolve_table, table_suffix  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
STUDY = ROOT / "docs" / "results" / "ball_in_cup_cpu"
TASK = "ball_in_cup-catch"


def rows(n, variant="dali-s", seed=0):
    return [
        result_row(
            variant=variant,
            seed=seed,
            task=TASK,
            modality="featurized",
            context={},
            context_index=i,
            episode=0,
            episode_return=100.0 * i + 0.1,
        )
        for i in range(n)
    ]


def pack(path: Path) -> Path:
    packed = path.with_name(path.name + ".gz")
    packed.write_bytes(gzip.compress(path.read_bytes(), mtime=0))
    path.unlink()
    return packed


def test_resolve_finds_either_form_and_prefers_the_plain_newer_file(tmp_path):
    plain = tmp_path / "results.jsonl"
    assert resolve_table(plain) == plain  # neither exists: the name asked for, for the error
    plain.write_text("a\n")
    packed = pack(plain)
    assert resolve_table(plain) == packed
    assert resolve_table(packed) == packed
    plain.write_text("b\n")
    assert resolve_table(packed) == plain
    assert table_suffix(packed) == ".jsonl" and table_suffix(plain) == ".jsonl"


def test_open_table_decompresses_and_names_a_missing_table(tmp_path):
    plain = tmp_path / "results.csv"
    plain.write_text("x\n1\n")
    pack(plain)
    with open_table(plain) as f:
        assert f.read() == "x\n1\n"
    with pytest.raises(FileNotFoundError, match="nothing.csv"):
        read_table_text(tmp_path / "nothing.csv")


@pytest.mark.parametrize("name", ["results.csv", "results.jsonl", "results.json"])
def test_read_results_reads_a_compressed_table_exactly(tmp_path, name):
    table = pd.DataFrame(rows(5))
    path = write_results(table, tmp_path / name)
    plain = read_results(path)
    packed = pack(path)
    for asked in (path, packed):
        pd.testing.assert_frame_equal(read_results(asked), plain)
    assert completed_episodes(path) == {("dali-s", 0, i, 0) for i in range(5)}


def test_an_evaluation_resumes_from_a_compressed_log_and_appends_plain_text(tmp_path):
    path = tmp_path / "results.jsonl"
    log = ResultsLog(path)
    log.append(rows(3))
    packed = pack(path)
    resumed = ResultsLog(path)  # as `evaluate` opens it in a committed results folder
    assert resumed.completed() == {("dali-s", 0, i, 0) for i in range(3)}
    resumed.append(rows(1, seed=1))
    lines = path.read_text().splitlines()
    assert [json.loads(line)["seed"] for line in lines] == [0, 0, 0, 1]
    assert packed.is_file()  # left for the user to replace: `gzip -n -f results.jsonl`
    assert len(read_results(packed)) == 4  # the plain file is the newer, so it wins
    with pytest.raises(ValueError, match="duplicate|already"):
        resumed.append(rows(1))


def test_the_committed_study_reads_as_its_reports_say():
    # the study's tables are committed compressed; the counts are docs/results/study.md's
    table = read_results(STUDY / "results.csv")
    assert len(table) == 10_920
    assert len(read_results(STUDY / "results.jsonl")) == 10_920
    random = table[table["variant"] == "random"].groupby("regime")["return"].mean().round(1)
    assert random.to_dict() == {"interpolate": 77.5, "extrapolate": 66.9, "mixed": 62.7}
    assert not (STUDY / "results.jsonl").exists(), "compress it again: gzip -n -f results.jsonl"
