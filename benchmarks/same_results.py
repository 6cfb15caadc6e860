"""Whether two result files hold the same results: a rerun against the committed output.

    python benchmarks/same_results.py COMMITTED RERUN

- two CSV files (``probe.csv``, ``counterfactual.csv``, ...): the same header and rows; prints
  the largest absolute difference of the numeric cells and the number of differing text cells;
- two evaluation logs (``results.jsonl``): the episodes of the first matched in the second by
  (variant, seed, modality, context index, episode); prints how many have the same return.

It exits 1 when they differ (numbers by more than ``--tol``, any text, any return) and 2 when
the files cannot be compared (other shapes or headers, an episode missing from the second).
Either file may be gzip-compressed, as the committed results are (``results.csv.gz``), and
either name finds it.
"""

from __future__ import annotations

import argparse
import csv
import io
import json
import sys
from pathlib import Path

from torchrl_dali.evaluation.statistics.table_files import read_table_text, table_suffix

KEY = ("variant", "seed", "modality", "context_index", "episode")


def compare_csv(a: Path, b: Path, tol: float) -> bool:
    rows_a, rows_b = (list(csv.reader(io.StringIO(read_table_text(p)))) for p in (a, b))
    if len(rows_a) != len(rows_b) or rows_a[:1] != rows_b[:1]:
        sys.exit(f"{a} and {b}: other headers or row counts ({len(rows_a)} and {len(rows_b)} rows)")
    largest, texts = 0.0, 0
    for row_a, row_b in zip(rows_a[1:], rows_b[1:], strict=True):
        for x, y in zip(row_a, row_b, strict=True):
            try:
                largest = max(largest, abs(float(x) - float(y)))
            except ValueError:
                texts += x != y
    print(f"{len(rows_a) - 1} rows: largest numeric difference {largest:.3g}, {texts} differing text cells")
    return largest <= tol and texts == 0


def compare_jsonl(a: Path, b: Path) -> bool:
    def rows(path):
        return [json.loads(line) for line in read_table_text(path).splitlines() if line.strip()]

    rerun = {tuple(row.get(k) for k in KEY): row["return"] for row in rows(b)}
    first = rows(a)
    missing = [tuple(row.get(k) for k in KEY) for row in first if tuple(row.get(k) for k in KEY) not in rerun]
    if missing:
        sys.exit(f"{len(missing)} episodes of {a} are not in {b}, e.g. {missing[0]}")
    same = sum(rerun[tuple(row.get(k) for k in KEY)] == row["return"] for row in first)
    print(f"{same} of {len(first)} episodes of {a.name} have the same return in {b.name}")
    return same == len(first)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("committed", type=Path)
    parser.add_argument("rerun", type=Path)
    parser.add_argument("--tol", type=float, default=1e-9, help="numeric tolerance for CSV cells")
    args = parser.parse_args()
    if table_suffix(args.committed) == ".jsonl":
        same = compare_jsonl(args.committed, args.rerun)
    else:
        same = compare_csv(args.committed, args.rerun, args.tol)
    sys.exit(0 if same else 1)


if __name__ == "__main__":
    main()
