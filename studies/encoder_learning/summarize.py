"""The encoder study's table: per run, the instrument's headline figures (trained, initial, Δ).

    python studies/encoder_learning/summarize.py docs/results/encoder_learning/screen/*/encoder.json

Prints one row per run: Interpolate gravity / string-length R² (trained, initial weights, Δ),
the swap ratio (trained, initial), ĉ's between/within spread, and whether the issue's goals
(Δ gravity >= +0.15, swap ratio >= 2) hold; then the same for Extrapolate.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

GOAL_DELTA, GOAL_SWAP = 0.15, 2.0


def row(path: Path, split: str) -> str:
    figures = json.loads(path.read_text())
    trained, initial = figures["trained"][split], figures["initial"][split]
    g, gi = trained["r2_episode/gravity"], initial["r2_episode/gravity"]
    s, si = trained["r2_episode/string_length"], initial["r2_episode/string_length"]
    swap, swap_i = trained["swap_ratio"], initial["swap_ratio"]
    goals = "yes" if g - gi >= GOAL_DELTA and swap >= GOAL_SWAP else "no"
    return (
        f"{path.parent.name:<24} {g:>6.2f} {gi:>6.2f} {g - gi:>+6.2f}   {s:>6.2f} {si:>6.2f} {s - si:>+6.2f}   "
        f"{swap:>6.2f} {swap_i:>6.2f}   {trained['spread_between_within']:>6.2f} "
        f"{initial['spread_between_within']:>6.2f}   {goals:>5}  {figures['env_steps']:>6}"
    )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("files", nargs="+", type=Path, help="encoder.json files of `torchrl-dali analyse encoder`")
    args = parser.parse_args()
    for split in ("interpolate", "extrapolate"):
        print(f"{split}: per-episode R² (trained / initial / Δ), swap ratio (trained / initial), spread between/within")
        print(
            f"{'run':<24} {'grav':>6} {'init':>6} {'Δ':>6}   {'string':>6} {'init':>6} {'Δ':>6}   "
            f"{'swap':>6} {'init':>6}   {'spread':>6} {'init':>6}   {'goals':>5}  {'steps':>6}"
        )
        for path in sorted(args.files):
            print(row(path, split))
        print()


if __name__ == "__main__":
    main()
