"""IQM and PoI over several evaluations pooled: a side study's runs against the study's.

Each evaluation writes its own ``results.csv`` with the same random-policy rows (same grid, same
seeds); this script pools the tables (the random rows of the first, the agents of all), checks that
no variant and seed appears twice, and prints ``iqm_report`` for the variants named and
``poi_report`` of ``--variant`` against each ``--baselines`` entry (stratified bootstrap, seed 0).
A table may be gzip-compressed, as the committed ones are; ``results.csv`` finds ``results.csv.gz``.

Run:

    python studies/reports/pooled_report.py docs/results/ball_in_cup_cpu/results.csv.gz \\
        docs/results/ball_in_cup_cpu/posterior_gradient/evaluation/results.csv.gz \\
        --variant dali-s-x-posterior-gradient --baselines dali-s-x dreamer-dr
"""

from __future__ import annotations

import argparse


def pooled_table(paths):
    import pandas as pd

    from torchrl_dali.evaluation.statistics.table_files import resolve_table

    tables = [pd.read_csv(resolve_table(path)) for path in paths]
    table = pd.concat([tables[0]] + [t[t.variant != "random"] for t in tables[1:]], ignore_index=True)
    runs = table[table.variant != "random"].groupby(["variant", "seed"]).size()
    owners = {}
    for path, t in zip(paths, tables, strict=True):
        for run in t[t.variant != "random"][["variant", "seed"]].drop_duplicates().itertuples(index=False):
            if tuple(run) in owners:
                raise ValueError(f"run {tuple(run)} is in both {owners[tuple(run)]} and {path}")
            owners[tuple(run)] = path
    return table, runs


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("results", nargs="+", help="results.csv(.gz) files (the first one's random rows are used)")
    parser.add_argument("--variant", required=True)
    parser.add_argument("--baselines", nargs="+", required=True)
    args = parser.parse_args()
    import pandas as pd

    from torchrl_dali.evaluation.statistics.aggregate import iqm_report, poi_report

    table, runs = pooled_table(args.results)
    pd.set_option("display.width", 200)
    print("episodes per run:", ", ".join(f"{variant} s{seed}: {int(n)}" for (variant, seed), n in runs.items()))
    columns = ["regime", "variant", "value", "ci_low", "ci_high", "num_runs"]
    print(iqm_report(table, variants=[args.variant, *args.baselines])[columns].round(3).to_string(index=False))
    poi = poi_report(table, variant=args.variant, baselines=args.baselines)
    print(poi[["regime", "variant_x", "variant_y", "poi", "ci_low", "ci_high"]].round(3).to_string(index=False))


if __name__ == "__main__":
    main()
