"""A screen's decision rule (held_context/PLAN.md, contexts_per_run/PLAN.md): candidate against baseline.

    python studies/encoder_learning/decide.py DIR s-window:s-held x-window:x-held

``DIR`` holds ``torchrl-dali analyse encoder`` outputs named ``NAME_s<seed>/encoder.json``. For each
``BASELINE:CANDIDATE`` pair it prints, over the seeds both have, the medians (Interpolate, per episode) of
Δ gravity R² (trained − initial weights), the swap ratio, Δ string-length R² and the spread ratio, then the
verdict: the candidate *passes* if it is better on Δ gravity or the swap ratio by the tie margin (0.05;
10 %) and not worse on the other beyond it. ``--unpaired``: each side's medians over all its own seeds (a
candidate run on new seeds against a baseline's earlier ones).
"""

from __future__ import annotations

import argparse
import json
import statistics
from pathlib import Path

DELTA_MARGIN, SWAP_MARGIN = 0.05, 0.10
FIGURES = ("delta_gravity", "swap_ratio", "delta_string_length", "spread")


def figures(path: Path) -> dict[str, float]:
    data = json.loads(path.read_text())
    trained, initial = data["trained"]["interpolate"], data["initial"]["interpolate"]
    delta = {f: trained[f"r2_episode/{f}"] - initial[f"r2_episode/{f}"] for f in ("gravity", "string_length")}
    return {
        "delta_gravity": delta["gravity"],
        "swap_ratio": trained["swap_ratio"],
        "delta_string_length": delta["string_length"],
        "spread": trained["spread_between_within"],
    }


def medians(folder: Path, name: str, seeds: list[int]) -> dict[str, float]:
    runs = [figures(folder / f"{name}_s{seed}" / "encoder.json") for seed in seeds]
    return {key: statistics.median(run[key] for run in runs) for key in FIGURES}


def seeds_of(folder: Path, name: str) -> set[int]:
    return {int(p.parent.name.rsplit("_s", 1)[1]) for p in folder.glob(f"{name}_s*/encoder.json")}


def verdict(baseline: dict[str, float], candidate: dict[str, float]) -> str:
    """``"passes"`` or ``"does not pass"`` by the rule in the module docstring."""
    gravity = candidate["delta_gravity"] - baseline["delta_gravity"]
    swap = candidate["swap_ratio"] / baseline["swap_ratio"] - 1
    better = gravity >= DELTA_MARGIN or swap >= SWAP_MARGIN
    not_worse = gravity >= -DELTA_MARGIN and swap >= -SWAP_MARGIN
    return "passes" if better and not_worse else "does not pass"


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("folder", type=Path)
    parser.add_argument("pairs", nargs="+", help="BASELINE:CANDIDATE run names (without _s<seed>)")
    parser.add_argument("--unpaired", action="store_true", help="each side over all its own seeds")
    args = parser.parse_args(argv)
    for pair in args.pairs:
        baseline, candidate = pair.split(":")
        if args.unpaired:
            seeds = {name: sorted(seeds_of(args.folder, name)) for name in (baseline, candidate)}
            if not all(seeds.values()):
                raise SystemExit(f"error: {baseline} or {candidate} has no seed under {args.folder}")
        else:
            both = sorted(seeds_of(args.folder, baseline) & seeds_of(args.folder, candidate))
            if not both:
                raise SystemExit(f"error: no seed has both {baseline} and {candidate} under {args.folder}")
            seeds = dict.fromkeys((baseline, candidate), both)
        rows = {name: medians(args.folder, name, seeds[name]) for name in (baseline, candidate)}
        if args.unpaired:
            print(
                f"medians (Interpolate): {baseline} over seeds {seeds[baseline]}, {candidate} over {seeds[candidate]}"
            )
        else:
            print(f"medians over seeds {seeds[baseline]} (Interpolate)")
        print(f"  {'run':<12} {'Δ gravity':>10} {'swap ratio':>11} {'Δ string':>10} {'spread':>8}")
        for name, row in rows.items():
            d, w, ds, sp = (row[key] for key in FIGURES)
            print(f"  {name:<12} {d:>+10.3f} {w:>11.3f} {ds:>+10.3f} {sp:>8.3f}")
        print(f"  {candidate} against {baseline}: {verdict(rows[baseline], rows[candidate])}")


if __name__ == "__main__":
    main()
