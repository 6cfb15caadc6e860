"""The docs hold together: every relative link and anchor resolves, and the results pages' numbers are the
committed data's (the headline IQMs, the settings the runs used)."""

import csv
import functools
import json
import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
RESULTS = ROOT / "docs" / "results"
PAGES = sorted([ROOT / "README.md", *(ROOT / "docs").glob("*.md"), *RESULTS.rglob("*.md")])
LINK = re.compile(r"!?\[(?:[^\]\[]|\[[^\]]*\])*\]\(\s*<?([^)\s>]+)>?(?:\s+\"[^\"]*\")?\s*\)")
FENCE = re.compile(r"^(```|~~~).*?^\1", flags=re.S | re.M)


def prose(text: str) -> str:
    """The page without fenced code blocks and inline code, where a `[x](y)` is not a link."""
    return re.sub(r"`[^`\n]*`", "", FENCE.sub("", text))


def anchors(page: Path) -> set[str]:
    """GitHub's heading anchors: lower case, punctuation dropped, spaces to hyphens, repeats numbered."""
    seen: dict[str, int] = {}
    for heading in re.findall(r"^#{1,6}\s+(.+?)\s*#*\s*$", FENCE.sub("", page.read_text()), flags=re.M):
        slug = re.sub(r"[^\w\- ]", "", heading.strip().lower()).replace(" ", "-")
        count = seen.get(slug, 0)
        seen[slug] = count + 1
        if count:
            seen[f"{slug}-{count}"] = 1
    return set(seen)


def relative_links(page: Path) -> list[str]:
    targets = LINK.findall(prose(page.read_text()))
    return [t for t in targets if not re.match(r"^[a-z][a-z0-9+.-]*:", t, flags=re.I)]  # http:, mailto:, ...


def test_the_link_pattern_finds_links_and_skips_code(tmp_path):
    page = tmp_path / "p.md"
    page.write_text("[a](x.md) ![b](img/y.png#z) [c](https://e.org) `[d](no.md)`\n```\n[e](no2.md)\n```\n")
    assert relative_links(page) == ["x.md", "img/y.png#z"]
    page.write_text("# A title: with `code`, χ!\n## Again\n## Again\n")
    assert anchors(page) == {"a-title-with-code-χ", "again", "again-1"}


@pytest.mark.parametrize("page", PAGES, ids=lambda p: str(p.relative_to(ROOT)))
def test_every_relative_link_resolves(page):
    broken = []
    for target in relative_links(page):
        path, _, anchor = target.partition("#")
        file = (page.parent / path).resolve() if path else page
        if not file.exists():
            broken.append(f"{target} (no such file)")
        elif anchor and file.suffix == ".md" and anchor not in anchors(file):
            broken.append(f"{target} (no heading #{anchor} in {file.relative_to(ROOT)})")
    assert not broken, f"{page.relative_to(ROOT)}: " + "; ".join(broken)


def test_the_results_page_is_one_screen_and_links_every_experiment_page():
    text = (ROOT / "docs" / "results.md").read_text()
    assert len(text.splitlines()) <= 70
    linked = {(ROOT / "docs" / t.partition("#")[0]).resolve() for t in relative_links(ROOT / "docs" / "results.md")}
    assert set(RESULTS.glob("*.md")) <= linked
    assert not re.search(r"\b[0-9a-f]{7,40}\b", text), "commit hashes belong in a page's Provenance section"


def test_no_page_activates_a_development_machine_venv():
    for page in PAGES:
        assert "bin/activate" not in page.read_text(), page


# the headline table: the study of record's variants (its iqm.csv), by the labels the page gives them
RECORD = RESULTS / "encoder_learning" / "cross_study"
HEADLINE = {
    "Dreamer-DR": "dreamer-dr",
    "cRSSM-S (given the true context)": "crssm-s",
    "DALI-S": "dali-s",
    "DALI-S-χ": "dali-s-x",
    "control: DALI-S, encoder frozen at its initial weights": "dali-s-frozen",
}


def table_rows(text: str, first_header: str) -> list[list[str]]:
    lines = text.splitlines()
    start = next(i for i, line in enumerate(lines) if line.startswith(f"| {first_header} |"))
    rows = []
    for line in lines[start + 2 :]:
        if not line.startswith("|"):
            break
        rows.append([cell.strip().replace("**", "") for cell in line.strip("|").split("|")])
    return rows


def test_the_headline_table_is_the_study_of_records_iqm():
    rows = table_rows((ROOT / "docs" / "results.md").read_text(), "variant")
    assert [r[0] for r in rows[:-1]] == list(HEADLINE)
    table = list(csv.DictReader((RECORD / "iqm.csv").open()))
    for label, seeds, *cells in rows[:-1]:
        iqm = {r["regime"]: r for r in table if r["variant"] == HEADLINE[label]}
        expected = [f"{float(r['value']):.3f} [{float(r['ci_low']):.3f}, {float(r['ci_high']):.3f}]" for r in (
            iqm["interpolate"], iqm["extrapolate"], iqm["mixed"])]  # fmt: skip
        assert cells == expected, label
        assert seeds == iqm["interpolate"]["num_runs"], label
    random_row = rows[-1]
    assert random_row[0].startswith("uniform-random")
    assert random_row[2:5] == ["0 (77.5)", "0 (66.9)", "0 (62.7)"]  # tests/test_table_files.py: from the episodes


def the_one(configs: list[dict], get):
    """The value ``get`` reads from every config, which must be the same in all."""
    values = {get(c) for c in configs}
    assert len(values) == 1, values
    return values.pop()


def run_configs() -> list[dict]:
    """The run configs of the CPU study and its side studies (the encoder study's screen varies them)."""
    paths = sorted(RESULTS.glob("ball_in_cup_cpu*/**/runs/*/config.json"))
    assert len(paths) >= 10
    return [json.loads(p.read_text()) for p in paths]


def test_the_settings_the_pages_state_are_the_committed_runs():
    configs = run_configs()
    one = functools.partial(the_one, configs)
    encoder = one(lambda c: c["agent"]["encoder_hidden"] or c["model"]["context_hidden"])
    forward = one(lambda c: c["agent"]["forward_hidden"] or c["model"]["forward_hidden"])
    window = one(lambda c: c["window"])
    model = one(lambda c: tuple(c["model"][k] for k in ("deter", "hidden", "layers", "stoch", "classes")))
    batch = one(lambda c: (c["batch_size"], c["sequence_length"], c["train_ratio"], c["agent"]["imagination_starts"]))
    repeat = one(lambda c: c["action_repeat"])
    assert one(lambda c: c["preset"]) == "cpu"

    settings = {r[0]: r[2] for r in table_rows((RESULTS / "study.md").read_text(), "setting")}
    assert settings["context encoder width, forward-model width, K"] == f"{encoder}, {forward}, {window}"
    deter, hidden, layers, stoch, classes = model
    assert settings["model"].startswith(f"*tiny* (h {deter}, MLPs {hidden} x {layers}, z {stoch} x {classes})")
    size, length, ratio, starts = batch
    assert settings["batch x sequence, train ratio"].startswith(f"{size} x {length}, {ratio:g} (")
    assert f"{ratio / size / length:g} updates per env step" in settings["batch x sequence, train ratio"]
    assert settings["imagination start states"] == f"{starts} of {size * length}"
    assert settings["action repeat"].startswith(f"{repeat} (")


def test_the_results_pages_caveats_are_the_study_of_records_settings():
    configs = [json.loads(p.read_text()) for p in sorted((RECORD / "runs").glob("*/config.json"))]
    assert len(configs) == 15
    one = functools.partial(the_one, configs)
    encoder = one(lambda c: c["agent"]["encoder_hidden"] or c["model"]["context_hidden"])
    forward = one(lambda c: c["agent"]["forward_hidden"] or c["model"]["forward_hidden"])
    deter, hidden, layers = one(lambda c: tuple(c["model"][k] for k in ("deter", "hidden", "layers")))
    caveats = (ROOT / "docs" / "results.md").read_text()
    assert f"h {deter}, MLPs {hidden} x {layers}," in caveats
    assert f"a context encoder {encoder} wide (paper: 256; its forward model {forward} wide" in caveats
    assert f"K = {one(lambda c: c['window'])} (paper" in caveats
    assert f"action repeat {one(lambda c: c['action_repeat'])} (paper" in caveats


def test_the_study_page_mean_returns_are_the_committed_episodes():
    pd = pytest.importorskip("pandas")
    table = pd.read_csv(RESULTS / "ball_in_cup_cpu" / "results.csv.gz")
    means = table.groupby(["variant", "seed", "regime"])["return"].mean().round(1)
    names = {"Dreamer-DR": "dreamer-dr", "cRSSM-S": "crssm-s", "DALI-S": "dali-s", "DALI-S-χ": "dali-s-x"}
    rows = table_rows((RESULTS / "study.md").read_text(), "run")
    assert [r[0] for r in rows] == [f"{name} s0 / s1 / s2" for name in names]
    for label, *cells in rows:
        variant = names[label.split(" s0")[0]]
        for regime, cell in zip(("interpolate", "extrapolate", "mixed"), cells, strict=True):
            assert cell == " / ".join(f"{means[variant, seed, regime]:.1f}" for seed in (0, 1, 2)), (label, regime)
