"""Post hoc, not part of the plan: the encoder study on two codes as one table.

The study ran at ``d897ff6`` (``docs/results/encoder_learning/study``) and again on the final code ``f631341``
(``final_code``), also on another machine (a restart between them). For every variant present in both, this
prints the IQM per regime on each code with 95 % stratified-bootstrap CIs and the probability that a run on
the final code scores above a run on ``d897ff6`` (PoI, with its CI): a CI that holds 0.5 means the two codes'
runs cannot be told apart. The study's own statistics (``iqm_report`` / ``poi_report``, 2,000 resamples) on the
episodes of both folders; scores are normalised with the ``d897ff6`` study's random-policy episodes for both
(the two random policies ran the same seeded episodes).

``--pooled``: both codes' runs as one study of six seeds per variant (the final code's seeds renumbered 3-5),
with the IQM per regime and the PoI of DALI-S-χ and of DALI-S against every other variant. Whether that is
fair rests on the two codes computing the same update (``final_code/same_gradients.txt``); it is an estimate
with more seeds, not the plan's test.

    python studies/encoder_learning/compare_codes.py [STUDY_OUT FINAL_OUT] [--out FILE.md] [--pooled] [--labels A B]

Any two study folders compare this way (``--labels`` names them): e.g. ``final_code held_study --labels window
held``, the study of record against its rerun with the held-ĉ default. ``--seeds 0``: only those seeds of either
folder, e.g. ``cross_study held_60k --labels 30k 60k --seeds 0``, one run at two lengths (one run a side has no
runs to resample: each CI is its point).
"""

from __future__ import annotations

import argparse
from pathlib import Path

from torchrl_dali.evaluation.statistics.aggregate import iqm_report, poi_report
from torchrl_dali.evaluation.statistics.scores import normalize_scores, random_returns, read_results

FINAL = "@final"
REGIMES = ("interpolate", "extrapolate", "mixed")


def _both(study: Path, final: Path, relabel, seeds=None):
    """Both folders' episodes as one normalised table: the final code's agent rows passed through
    ``relabel(rows, study_table)``, the ``d897ff6`` study's random-policy returns the normaliser of all;
    ``seeds``: only those agent seeds. Returns ``(table, before, after)``."""
    import pandas as pd

    before, after = read_results(study / "results.jsonl"), read_results(final / "results.jsonl")
    if seeds is not None:
        keep = lambda t: t[(t.variant == "random") | t.seed.isin(list(seeds))]  # noqa: E731
        before, after = keep(before), keep(after)
    after = relabel(after[after.variant != "random"], before)
    table = normalize_scores(pd.concat([before, after], ignore_index=True), random=random_returns(before))
    return table, before, after


def compare(study: Path, final: Path, seeds=None):
    """Each variant on both codes (the final code's as ``<variant>@final``; ``seeds``: only those):
    ``(variants, iqm, poi, table)``."""
    table, before, after = _both(study, final, lambda t, _: t.assign(variant=t.variant + FINAL), seeds)
    variants = sorted(v for v in set(before.variant) - {"random"} if v + FINAL in set(after.variant))
    if not variants:
        raise SystemExit(f"no variant is in both {study} and {final}")
    names = variants + [v + FINAL for v in variants]
    iqm = iqm_report(table, variants=names, regimes=REGIMES)
    poi = poi_report(table, pairs=[(v + FINAL, v) for v in variants], regimes=REGIMES)
    return variants, iqm, poi, table


def pooled(study: Path, final: Path, headlines=("dali-s-x", "dali-s")):
    """Both folders' runs as one study, the final code's seeds renumbered after the study's (six per variant):
    ``(iqm, poi, table)`` with ``poi`` of each headline against every other variant."""
    table, _, _ = _both(study, final, lambda t, before: t.assign(seed=t.seed + int(before.seed.max()) + 1))
    variants = sorted(set(table.variant) - {"random"})
    iqm = iqm_report(table, variants=variants, regimes=REGIMES)
    pairs = [(h, v) for h in headlines if h in variants for v in variants if v != h]
    return iqm, poi_report(table, pairs=pairs, regimes=REGIMES), table


def _cell(row, value: str = "value") -> str:
    return f"{row[value]:.3f} ({row.ci_low:.3f}–{row.ci_high:.3f})"


def pooled_markdown(iqm, poi, table) -> str:
    runs = table[table.variant != "random"].groupby("variant").seed.nunique()
    lines = ["| variant (seeds) | " + " | ".join(REGIMES) + " |", "|---|---|---|---|"]
    for v, frame in iqm.groupby("variant", sort=True):
        cells = [_cell(frame[frame.regime == r].iloc[0]) for r in REGIMES]
        lines.append(f"| {v} ({runs[v]}) | " + " | ".join(cells) + " |")
    lines += ["", "| X over Y (PoI) | " + " | ".join(REGIMES) + " |", "|---|---|---|---|"]
    for (x, y), frame in poi.groupby(["variant_x", "variant_y"], sort=False):
        cells = [_cell(frame[frame.regime == r].iloc[0], "poi") for r in REGIMES]
        lines.append(f"| {x} over {y} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def markdown(variants, iqm, poi, table, labels=("d897ff6", "final code")) -> str:
    seeds = lambda v: len(set(table[table.variant == v].seed))  # noqa: E731
    a, b = labels
    lines = [f"| variant (seeds {a} / {b}) | regime | IQM {a} | IQM {b} | PoI {b} over {a} |", "|---|---|---|---|---|"]
    for v in variants:
        for regime in REGIMES:
            before, after = (iqm[(iqm.variant == name) & (iqm.regime == regime)].iloc[0] for name in (v, v + FINAL))
            p = poi[(poi.variant_y == v) & (poi.regime == regime)].iloc[0]
            lines.append(
                f"| {v} ({seeds(v)} / {seeds(v + FINAL)}) | {regime} | {_cell(before)} | {_cell(after)} | "
                f"{_cell(p, 'poi')} |"
            )
    return "\n".join(lines) + "\n"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("study", nargs="?", type=Path, default=Path("docs/results/encoder_learning/study"))
    parser.add_argument("final", nargs="?", type=Path, default=Path("docs/results/encoder_learning/final_code"))
    parser.add_argument("--out", type=Path, help="also write the table here")
    parser.add_argument("--pooled", action="store_true", help="both codes' runs as one six-seed study instead")
    names = "the two folders' names in the table (default: d897ff6, final code)"
    parser.add_argument("--labels", nargs=2, default=("d897ff6", "final code"), metavar=("STUDY", "FINAL"), help=names)
    parser.add_argument("--seeds", type=int, nargs="+", help="only these seeds of either folder (not with --pooled)")
    args = parser.parse_args()
    if args.pooled and args.seeds:
        parser.error("--seeds compares runs seed for seed; --pooled renumbers them")
    if args.pooled:
        text = pooled_markdown(*pooled(args.study, args.final))
    else:
        text = markdown(*compare(args.study, args.final, args.seeds), labels=tuple(args.labels))
    print(text, end="")
    if args.out:
        args.out.write_text(text)


if __name__ == "__main__":
    main()
