"""The summary of a study (``torchrl-dali study``): its tables gathered from the files of the phases.

:func:`write_summary` writes ``summary.md``: the machine and commit of every phase, the budget curve, the IQM
and PoI of ``evaluate``, the probe R² per variant and regime (:func:`collect_probe_scores`), the encoder
instrument's figures per run (:func:`collect_encoder_figures`) and the counterfactual AUCs. Files that do not
exist yet are reported as not run; no number is made up.

>>> import pandas as pd
>>> markdown_table(pd.DataFrame({"variant": ["a", "b"], "iqm": [0.5, 0.25]}))
'| variant | iqm |\\n|---|---|\\n| a | 0.500 |\\n| b | 0.250 |'
"""

from __future__ import annotations

import json
from collections.abc import Mapping
from pathlib import Path

from torchrl_dali._optional import require
from torchrl_dali.envs.contexts import REGIMES
from torchrl_dali.evaluation.statistics.table_files import read_table_text, resolve_table

__all__ = [
    "collect_encoder_figures",
    "collect_probe_scores",
    "encoder_table",
    "markdown_table",
    "probe_table",
    "write_summary",
]


def markdown_table(frame, digits: int = 3) -> str:
    """A GitHub markdown table of a DataFrame (floats rounded to ``digits``)."""
    header = "| " + " | ".join(str(c) for c in frame.columns) + " |"
    rule = "|" + "---|" * len(frame.columns)
    rows = []
    for values in frame.itertuples(index=False):
        cells = [f"{v:.{digits}f}" if isinstance(v, float) else str(v) for v in values]
        rows.append("| " + " | ".join(cells) + " |")
    return "\n".join([header, rule, *rows])


def collect_probe_scores(runs: Mapping[str, tuple[str, int]], probe_dir: str | Path):
    """The per-episode and per-step R² of every run's probe (trained K for ĉ), one DataFrame ``variant, seed,
    run, feature, split, level, factor, r2, num_samples`` (``runs``: run directory name -> ``(variant, seed)``;
    ``probe_dir/<run name>/probe.csv``; runs without one are left out)."""
    pd = require("pandas")
    frames = []
    for name, (variant, seed) in runs.items():
        path = Path(probe_dir) / name / "probe.csv"
        if not path.is_file():
            continue
        scores = pd.read_csv(path)
        trained = scores[scores["feature"] == "c_hat"]["window"].max()
        keep = (scores["feature"] != "c_hat") | (scores["window"] == trained)
        part = scores[keep & (scores["split"] != "fit")].drop(columns=["window"])
        frames.append(part.assign(variant=variant, seed=seed, run=name))
    columns = ["variant", "seed", "run", "feature", "split", "level", "factor", "r2", "num_samples"]
    if not frames:
        return pd.DataFrame(columns=columns)
    return pd.concat(frames, ignore_index=True)[columns]


def collect_encoder_figures(runs: Mapping[str, tuple[str, int]], encoder_dir: str | Path):
    """The encoder instrument's headline figures of every run, trained next to initial weights, one DataFrame
    ``variant, seed, run, split, figure, trained, initial, delta`` (from ``encoder_dir/<run name>/encoder.json``;
    runs without one are left out)."""
    pd = require("pandas")
    rows = []
    for name, (variant, seed) in runs.items():
        path = Path(encoder_dir) / name / "encoder.json"
        if not path.is_file():
            continue
        figures = json.loads(path.read_text())
        for split, values in figures["trained"].items():
            for figure, trained in values.items():
                initial = figures["initial"][split][figure]
                rows.append(dict(variant=variant, seed=seed, run=name, split=split, figure=figure, trained=trained,
                                 initial=initial, delta=trained - initial))  # fmt: skip
    return pd.DataFrame(rows, columns=["variant", "seed", "run", "split", "figure", "trained", "initial", "delta"])


#: The encoder instrument's figures in the summary (per run and split).
ENCODER_FIGURES = ("r2_episode/gravity", "r2_episode/string_length", "swap_ratio", "spread_between_within")


def encoder_table(encoder):
    """One row per run and split: each of :data:`ENCODER_FIGURES` trained / initial weights."""
    pd = require("pandas")
    rows = []
    for (variant, seed, split), part in encoder.groupby(["variant", "seed", "split"], sort=False):
        by = part.set_index("figure")
        row = {"variant": variant, "seed": seed, "split": split}
        for figure in ENCODER_FIGURES:
            if figure in by.index:
                row[figure] = f"{by.at[figure, 'trained']:.2f} / {by.at[figure, 'initial']:.2f}"
        rows.append(row)
    return pd.DataFrame(rows)


def probe_table(probes, level: str = "episode"):
    """Mean (over seeds) R² per variant, feature and factor (rows) and regime (columns)."""
    part = probes[probes["level"] == level]
    table = part.pivot_table(index=["variant", "feature", "factor"], columns="split", values="r2", aggfunc="mean")
    table = table[[r for r in REGIMES if r in table.columns]]
    return table.reset_index()


def _read_jsonl(path: Path) -> list[dict]:
    if not resolve_table(path).is_file():
        return []
    return [json.loads(line) for line in read_table_text(path).splitlines() if line.strip()]


def write_summary(
    out_dir: str | Path,
    *,
    probes=None,
    encoder=None,
    best_run: str | Path | None = None,
    headline: str = "dali-s-x",
    baseline: str = "dreamer-dr",
    cf_variants=None,
) -> Path:
    """Writes ``out_dir/summary.md`` from the files the phases wrote there; returns its path."""
    pd = require("pandas")
    out = Path(out_dir)
    sections = []  # (title, lines, or None: not run yet)
    log = _read_jsonl(out / "study_log.jsonl")
    rows = [
        {
            "phase": r["phase"],
            "started (UTC)": r["started"],
            "seconds": float(r["seconds"]),
            "commit": (r.get("commit") or "?")[:10] + (" (dirty)" if r.get("dirty") else ""),
            "cores": r.get("cores"),
            "load (1/5/15 min)": " / ".join(f"{x:.2f}" for x in r.get("load") or []),
        }
        for r in log
    ]
    sections.append(("Phases", [markdown_table(pd.DataFrame(rows), digits=0), ""] if log else None))
    body = None
    if (out / "budget.json").is_file():
        budget = json.loads((out / "budget.json").read_text())
        reached = budget.get("reached_at")
        body = [
            f"Target {budget['target']:g} on {budget['eval_contexts']} training contexts x {budget['eval_episodes']} "
            f"episodes; random policy {budget['random_return']:.1f}; "
            + (f"reached at {reached} env steps." if reached else "not reached.")
            + f" Study runs: {budget.get('steps')} env steps.",
            "",
        ]
        if budget["curve"]:
            body += [markdown_table(pd.DataFrame(budget["curve"]), digits=1), ""]
    sections.append(("Budget (Dreamer-DR learning curve)", body))
    body = None
    if (out / "iqm.csv").is_file():
        iqm = pd.read_csv(out / "iqm.csv")
        cols = [c for c in ("regime", "variant", "metric", "value", "ci_low", "ci_high", "num_runs", "num_contexts")
                if c in iqm.columns]  # fmt: skip
        body = [markdown_table(iqm[cols]), "", "Figure 2's layout: `figures/iqm_*.png`.", ""]
    sections.append(("Zero-shot IQM per regime (normalised score, 95 % stratified-bootstrap CIs)", body))
    body = None
    if (out / "poi.csv").is_file():
        poi = pd.read_csv(out / "poi.csv")
        mine = poi[poi["variant_x"] == headline] if "variant_x" in poi.columns else poi
        cols = [c for c in ("regime", "variant_x", "variant_y", "poi", "ci_low", "ci_high") if c in mine.columns]
        against = mine[mine["variant_y"] == baseline] if "variant_y" in mine.columns else mine
        body = [markdown_table(mine[cols]), ""]
        if len(against):
            body += [f"Against {baseline}: see the rows with variant_y = {baseline}.", ""]
    sections.append((f"Probability of improvement of {headline} over the others", body))
    note = "`c_hat`: ĉ at the trained K (DALI; cRSSM: its ground-truth input); `belief`: h (every variant)."
    body = [note, "", markdown_table(probe_table(probes)), ""] if probes is not None and len(probes) else None
    sections.append(("In-agent probe R² (per episode, fit on training contexts, mean over seeds)", body))
    if encoder is not None:
        note = (
            "Per-episode ridge R² of ĉ per factor; swap ratio: L_FD with another context's mean ĉ over L_FD "
            "with the episode's own (1.0: the forward model ignores ĉ); ĉ's std between over within episodes."
        )
        body = [note, "", markdown_table(encoder_table(encoder)), ""] if len(encoder) else None
        sections.append(("Encoder instrument (trained / initial weights, fixed random-action episodes)", body))
    cf, failed = out / "counterfactual" / "counterfactual.csv", out / "counterfactual" / "error.txt"
    body = None
    if cf.is_file():
        body = [f"Run: `{best_run}`.", "", markdown_table(pd.read_csv(cf)), ""]
    elif failed.is_file():
        body = [f"Failed on `{best_run}`: {failed.read_text().strip()}", ""]
    sections.append((f"Counterfactual AUC (best seed of {' / '.join(cf_variants or [headline])})", body))
    lines = ["# Study summary (generated by `torchrl-dali study`; do not edit)", ""]
    for title, body in sections:
        lines += [f"## {title}", "", *(body or ["Not run yet.", ""])]
    path = out / "summary.md"
    path.write_text("\n".join(lines))
    return path
