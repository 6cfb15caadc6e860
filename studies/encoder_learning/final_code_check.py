"""Do the encoder study's tables hold on the final code? The check docs/results/encoder_study.md planned.

    python studies/encoder_learning/final_code_check.py \
        docs/results/encoder_learning/study docs/results/encoder_learning/final_code

The study trained on one commit; issue 27's refactor changed the training code after it. The plan's
rule: Dreamer-DR and DALI-S-χ seed 0 rerun on the final code (``FINAL``, an evaluation folder of the
same protocol), and the tables hold if each rerun's per-regime IQM of the normalised score, and
DALI-S-χ's instrument figures (Interpolate gravity Δ over the initial weights, swap ratio), fall
within the range of the three study seeds (``STUDY``). Prints one row per figure with the study's
range, the rerun's value and whether it is inside; exits 1 if any is outside. ``--variants dali-s-x``: only
those reruns (a change that leaves Dreamer-DR's training bit for bit as it was).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from torchrl_dali.evaluation.statistics.aggregate import iqm_report
from torchrl_dali.evaluation.statistics.scores import RANDOM_VARIANT, read_results

VARIANTS = ("dreamer-dr", "dali-s-x")
INSTRUMENTED = "dali-s-x"


def seed_iqms(folder: Path, variant: str) -> dict[int, dict[str, float]]:
    """``{seed: {regime: IQM}}`` of ``variant`` in an evaluation folder, each seed alone with the random rows."""
    table = read_results(folder / "results.csv")
    random = table["variant"] == RANDOM_VARIANT
    out = {}
    for seed in sorted(table.loc[table["variant"] == variant, "seed"].unique()):
        report = iqm_report(table[((table["variant"] == variant) & (table["seed"] == seed)) | random])
        report = report[report["variant"] == variant]
        out[int(seed)] = dict(zip(report["regime"], report["value"], strict=True))
    return out


def instrument(folder: Path, variant: str) -> dict[int, dict[str, float]]:
    """``{seed: {"gravity Δ": ..., "swap ratio": ...}}`` (Interpolate) from ``folder/encoder/*/encoder.json``."""
    out = {}
    for path in sorted((folder / "encoder").glob(f"*_{variant}_*_s*/encoder.json")):
        figures = json.loads(path.read_text())
        trained, initial = figures["trained"]["interpolate"], figures["initial"]["interpolate"]
        seed = int(path.parent.name.rsplit("_s", 1)[1])
        gravity = trained["r2_episode/gravity"] - initial["r2_episode/gravity"]
        out[seed] = {"gravity Δ": gravity, "swap ratio": trained["swap_ratio"]}
    return out


def rows(study: dict, final: dict, label: str) -> list[tuple[str, float, float, float, bool]]:
    """``(figure, study min, study max, rerun, inside)`` for every figure of the rerun's seed."""
    out = []
    for seed, figures in final.items():
        for name, value in figures.items():
            seen = [study[s][name] for s in study]
            low, high = min(seen), max(seen)
            out.append((f"{label} seed {seed}: {name}", low, high, value, low <= value <= high))
    return out


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("study", type=Path, help="the study's evaluation folder (its three seeds)")
    parser.add_argument("final", type=Path, help="the rerun's evaluation folder on the final code")
    parser.add_argument("--variants", nargs="+", default=list(VARIANTS), help="the rerun variants (default both)")
    args = parser.parse_args(argv)
    table = []
    for variant in args.variants:
        study, final = seed_iqms(args.study, variant), seed_iqms(args.final, variant)
        if len(study) < 3 or not final:
            print(f"error: {variant}: {len(study)} study seeds and {len(final)} reruns found", file=sys.stderr)
            return 2
        table += rows(study, final, f"{variant} IQM")
    study, final = instrument(args.study, INSTRUMENTED), instrument(args.final, INSTRUMENTED)
    if len(study) < 3 or not final:
        print(f"error: {INSTRUMENTED}: {len(study)} study instruments and {len(final)} reruns found", file=sys.stderr)
        return 2
    table += rows(study, final, INSTRUMENTED)
    print(f"{'figure':<44} {'study min':>9} {'study max':>9} {'rerun':>7}  inside")
    for name, low, high, value, inside in table:
        print(f"{name:<44} {low:>9.3f} {high:>9.3f} {value:>7.3f}  {'yes' if inside else 'NO'}")
    held = all(inside for *_, inside in table)
    print(f"the tables {'hold' if held else 'do not hold'}: {sum(r[-1] for r in table)} of {len(table)} inside")
    return 0 if held else 1


if __name__ == "__main__":
    sys.exit(main())
