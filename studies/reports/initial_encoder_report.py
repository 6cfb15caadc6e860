"""Trained ĉ against the same run's initial encoder, from probes written with ``--initial-encoder``.

    python studies/reports/initial_encoder_report.py docs/results/ball_in_cup_cpu/*/initial_encoder_probe/*/probe.csv

For each ``probe.csv`` (``torchrl-dali analyse probe RUN --initial-encoder``), prints the per-episode R²
of ``c_hat`` and ``c_hat_initial`` at the trained K per regime and factor, then, per regime, in how many
(run, factor) pairs the trained encoder is ahead of its initial weights. docs/results/frozen_context.md quotes it.
"""

from __future__ import annotations

import argparse
import csv
from collections import Counter
from pathlib import Path

REGIMES = ("interpolate", "extrapolate", "mixed")


def episode_r2(path: Path) -> dict[tuple[str, str, str], float]:
    """``(feature, regime, factor) -> R²`` per episode, ĉ features at the trained (largest) window."""
    rows = list(csv.DictReader(path.open()))
    encoded = [r for r in rows if r["feature"] in ("c_hat", "c_hat_initial")]
    if not any(r["feature"] == "c_hat_initial" for r in encoded):
        raise SystemExit(f"{path}: no c_hat_initial rows (run the probe with --initial-encoder)")
    window = max(int(r["window"]) for r in encoded)
    return {
        (r["feature"], r["split"], r["factor"]): float(r["r2"])
        for r in encoded
        if r["level"] == "episode" and int(r["window"]) == window and r["split"] in REGIMES and r["factor"] != "mean"
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("probes", nargs="+", type=Path, help="probe.csv files written with --initial-encoder")
    args = parser.parse_args()
    ahead, pairs = Counter(), Counter()
    for path in args.probes:
        r2 = episode_r2(path)
        factors = sorted({factor for _, _, factor in r2})
        print(f"{path.parent.parent.parent.name}/{path.parent.name} ({' / '.join(factors)}):")
        for regime in REGIMES:
            trained = [r2["c_hat", regime, f] for f in factors]
            initial = [r2["c_hat_initial", regime, f] for f in factors]
            print(
                f"  {regime:12s} trained {' / '.join(f'{v:.2f}' for v in trained)}"
                f"   initial {' / '.join(f'{v:.2f}' for v in initial)}"
            )
            ahead[regime] += sum(t > i for t, i in zip(trained, initial, strict=True))
            pairs[regime] += len(factors)
    for regime in REGIMES:
        lead = f"{ahead[regime]} of {pairs[regime]}"
        print(f"{regime}: trained ahead of its initial weights in {lead} (run, factor) pairs")


if __name__ == "__main__":
    main()
