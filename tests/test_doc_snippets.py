"""Every ```python block of README.md and docs/*.md (docs/results* excluded) runs as printed.

Each page's blocks run in order in one namespace (a later block may use an earlier one's names), in a
temporary working directory, with one torch thread. A block that is deliberately not runnable (a
signature, a fragment, a GPU-only recipe) carries ``<!-- no-test: <reason> -->`` on the line right above
its fence; the reason is required.
"""

from __future__ import annotations

import re
from pathlib import Path

import pytest
import torch

ROOT = Path(__file__).resolve().parents[1]
FENCE = re.compile(r"^```python\n(.*?)^```", re.M | re.S)
NO_TEST = re.compile(r"<!--\s*no-test:(.*?)-->\s*$")
# Pages whose blocks take more than ~20 s together (measured on one thread of a 2-core machine).
SLOW = {"docs/training.md", "docs/compose.md", "docs/envs.md", "docs/evaluation.md"}


def pages() -> list[str]:
    found = ["README.md"] + sorted(str(p.relative_to(ROOT)) for p in (ROOT / "docs").glob("*.md"))
    return [p for p in found if not p.startswith("docs/results")]


def blocks(text: str) -> list[tuple[int, str, str | None]]:
    """``(line, code, no-test reason or None)`` of every ```python block, in order."""
    out = []
    for match in FENCE.finditer(text):
        line = text.count("\n", 0, match.start()) + 1
        above = text[: match.start()].rstrip("\n").rsplit("\n", 1)[-1]
        marker = NO_TEST.search(above)
        reason = marker.group(1).strip() if marker else None
        if marker and not reason:
            raise AssertionError(f"line {line}: a no-test marker needs a reason: <!-- no-test: why -->")
        out.append((line, match.group(1), reason))
    return out


def params():
    for page in pages():
        marks = [pytest.mark.slow] if page in SLOW else []
        yield pytest.param(page, marks=marks, id=page)


@pytest.mark.parametrize("page", list(params()))
def test_page_snippets_run_as_printed(page, tmp_path, monkeypatch):
    found = blocks((ROOT / page).read_text())
    runnable = [(line, code) for line, code, reason in found if reason is None]
    if not runnable:
        pytest.skip(f"{page} has no runnable python block")
    monkeypatch.chdir(tmp_path)
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    namespace: dict = {"__name__": "__doc_snippet__"}
    try:
        for line, code in runnable:
            try:
                exec(compile(code, f"{page}:{line}", "exec"), namespace)
            except Exception as error:
                raise AssertionError(f"the python block at {page} line {line} failed: {error!r}") from error
    finally:
        torch.set_num_threads(threads)
        collector = namespace.get("collector")
        if collector is not None and hasattr(collector, "shutdown"):
            collector.shutdown()


def test_markers_need_a_reason_and_apply_to_the_next_block():
    text = "a\n<!-- no-test: needs CUDA -->\n```python\nx = 1\n```\n\n```python\ny = 2\n```\n"
    assert [(code, reason) for _, code, reason in blocks(text)] == [("x = 1\n", "needs CUDA"), ("y = 2\n", None)]
    with pytest.raises(AssertionError, match="needs a reason"):
        blocks("<!-- no-test: -->\n```python\nx = 1\n```\n")


def test_every_page_is_covered():
    assert "README.md" in pages() and "docs/training.md" in pages() and "docs/compose.md" in pages()
    assert not [p for p in pages() if p.startswith("docs/results")]
