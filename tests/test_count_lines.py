"""benchmarks/count_lines.py: the size goal's line counter (issue 27)."""

from __future__ import annotations

import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "benchmarks"))

import count_lines  # noqa: E402

SOURCE = '''"""Module doc,
two lines."""

import os  # a trailing comment is code


class A:
    """Class doc."""

    def f(self):
        """Function doc.

        More.
        """
        # a comment
        return "not a docstring"
'''


def test_every_line_gets_one_kind():
    counts = count_lines.split_lines(SOURCE)
    assert counts == {"code": 4, "docstring": 7, "comment": 1, "blank": 4}
    assert sum(counts.values()) == len(SOURCE.splitlines())


def test_a_string_that_is_not_the_first_statement_is_code():
    counts = count_lines.split_lines('x = 1\n"""not a docstring"""\n')
    assert counts["docstring"] == 0 and counts["code"] == 2


def test_folders():
    assert count_lines.folder_of("torchrl_dali/cli/train.py") == "cli"
    assert count_lines.folder_of("torchrl_dali/evaluation/analysis/probe.py") == "evaluation"
    assert count_lines.folder_of("torchrl_dali/agent.py") == "top-level modules"


def test_the_work_tree_total_is_wc_l():
    folders = count_lines.count(count_lines.WORKTREE)
    total = sum(c["total"] for c in folders.values())
    expected = sum(len(p.read_text().splitlines()) for p in (ROOT / "torchrl_dali").rglob("*.py"))
    assert total == expected
    assert sum(sum(c[k] for k in count_lines.KINDS) for c in folders.values()) == expected
