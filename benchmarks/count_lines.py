"""Lines of the library per folder, split into code, docstring, comment and blank (issue 27's size goal).

The goal: ``torchrl_dali/`` at most 14,000 lines (``wc -l`` of its ``.py`` files). Counts any git revision
(read with ``git show``, no checkout) or the work tree (``--rev WORKTREE``, the default), and with two
revisions prints both and the change, per folder (the top-level modules count as one folder)::

    python benchmarks/count_lines.py                       # the work tree
    python benchmarks/count_lines.py --rev 2dc3297 --rev HEAD

A line is a docstring line when it lies in a module, class or function docstring, a comment line when its
first token is ``#``, blank when empty after stripping, and code otherwise.

>>> split_lines("'''Doc.\\n\\nMore.'''\\n\\n# a comment\\nx = 1  # trailing\\n")
{'code': 1, 'docstring': 3, 'comment': 1, 'blank': 1}
"""

from __future__ import annotations

import argparse
import ast
import subprocess
from collections import Counter
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
PACKAGE = "torchrl_dali"
GOAL = 14_000
WORKTREE = "WORKTREE"
KINDS = ("code", "docstring", "comment", "blank")


def split_lines(source: str) -> dict[str, int]:
    """Counts of ``code``, ``docstring``, ``comment`` and ``blank`` lines of one Python source."""
    lines = source.splitlines()
    docstring = set()
    for node in ast.walk(ast.parse(source)):
        if isinstance(node, (ast.Module, ast.ClassDef, ast.FunctionDef, ast.AsyncFunctionDef)):
            body = node.body
            if body and isinstance(body[0], ast.Expr) and isinstance(body[0].value, ast.Constant):
                if isinstance(body[0].value.value, str):
                    docstring.update(range(body[0].lineno - 1, body[0].end_lineno))
    counts = Counter({kind: 0 for kind in KINDS})
    for number, line in enumerate(lines):
        stripped = line.strip()
        if number in docstring:
            counts["docstring"] += 1
        elif not stripped:
            counts["blank"] += 1
        elif stripped.startswith("#"):
            counts["comment"] += 1
        else:
            counts["code"] += 1
    return dict(counts)


def folder_of(path: str) -> str:
    """``cli`` for ``torchrl_dali/cli/train.py``; ``top-level modules`` for ``torchrl_dali/agent.py``."""
    parts = Path(path).parts
    return parts[1] if len(parts) > 2 else "top-level modules"


def sources(rev: str) -> dict[str, str]:
    """``{path: source}`` of the package's ``.py`` files at ``rev`` (a git revision or :data:`WORKTREE`)."""
    if rev == WORKTREE:
        return {str(p.relative_to(ROOT)): p.read_text() for p in sorted((ROOT / PACKAGE).rglob("*.py"))}

    def git(*args: str) -> str:
        result = subprocess.run(["git", "-C", str(ROOT), *args], capture_output=True, text=True)
        if result.returncode:
            raise SystemExit(f"count_lines: git {' '.join(args)} failed: {result.stderr.strip()}")
        return result.stdout

    names = [n for n in git("ls-tree", "-r", "--name-only", rev, "--", PACKAGE).splitlines() if n.endswith(".py")]
    return {name: git("show", f"{rev}:{name}") for name in names}


def count(rev: str) -> dict[str, Counter]:
    """Per folder, a :class:`~collections.Counter` of line kinds plus ``total``."""
    folders: dict[str, Counter] = {}
    for path, source in sources(rev).items():
        counts = Counter(split_lines(source))
        counts["total"] = len(source.splitlines())
        folders.setdefault(folder_of(path), Counter()).update(counts)
    return folders


def table(revs: list[str]) -> str:
    counted = [count(rev) for rev in revs]
    folders = sorted({f for c in counted for f in c}, key=lambda f: (f != "top-level modules", f))
    header = ["folder", *revs] + (["change"] if len(revs) == 2 else [])
    rows = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]

    def row(name: str, values: list[int]) -> str:
        cells = [f"{v:,}" for v in values] + ([f"{values[1] - values[0]:+,}"] if len(values) == 2 else [])
        return "| " + " | ".join([name, *cells]) + " |"

    for folder in folders:
        rows.append(row(folder, [c.get(folder, Counter())["total"] for c in counted]))
    totals = [sum((c for c in per.values()), Counter()) for per in counted]
    rows.append(row("**total**", [t["total"] for t in totals]))
    for kind in KINDS:
        rows.append(row(f"of which {kind}", [t[kind] for t in totals]))
    last = totals[-1]["total"]
    rows.append("")
    rows.append(f"goal: at most {GOAL:,} lines; {revs[-1]}: {last:,} ({'met' if last <= GOAL else 'not met'})")
    return "\n".join(rows)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--rev", action="append", help=f"a git revision, or {WORKTREE} (default); at most two")
    args = parser.parse_args()
    revs = args.rev or [WORKTREE]
    if len(revs) > 2:
        parser.error(f"--rev: at most two revisions, got {len(revs)}: {revs}")
    print(table(revs))


if __name__ == "__main__":
    main()
