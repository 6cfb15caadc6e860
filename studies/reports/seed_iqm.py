"""IQM per regime of each seed alone, from an evaluation's ``results.csv`` (no CI: one run per variant).

    python studies/reports/seed_iqm.py docs/results/ball_in_cup_cpu/results.csv.gz [--seeds 0 1 2]

``torchrl-dali evaluate`` reports IQMs over all seeds of a variant; this prints them per seed,
each computed by :func:`~torchrl_dali.evaluation.statistics.aggregate.iqm_report` over that seed's rows and
the random policy's (its normalisation), one table per seed. The pages under docs/results/ quote it.
The table may be gzip-compressed (``read_results`` finds ``results.csv.gz`` for ``results.csv``).
"""

from __future__ import annotations

import argparse

import pandas as pd

from torchrl_dali.evaluation.statistics.aggregate import iqm_report
from torchrl_dali.evaluation.statistics.scores import RANDOM_VARIANT, read_results


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("results", help="an evaluation's results.csv (or results.csv.gz)")
    parser.add_argument("--seeds", type=int, nargs="+", default=None, help="default: every seed in the table")
    args = parser.parse_args()
    table = read_results(args.results)
    agents = table[table["variant"] != RANDOM_VARIANT]
    seeds = args.seeds if args.seeds is not None else sorted(agents["seed"].unique())
    rows = []
    for seed in seeds:
        report = iqm_report(table[(table["seed"] == seed) | (table["variant"] == RANDOM_VARIANT)])
        rows.append(report.assign(seed=seed))
    out = pd.concat(rows).pivot_table(index=["variant", "seed"], columns="regime", values="value")
    print(f"{args.results}: IQM of the normalised score per seed")
    print(out.round(3).to_string())


if __name__ == "__main__":
    main()
