"""Whether counterfactual AUCs follow the size of the shift: per analysis, Spearman of Δ_j and AUC_j.

    python studies/reports/counterfactual_spread.py OUT [OUT ...]     # folders of `analyse counterfactual`

The shift of ĉ_j is a multiple of its spread σ(ĉ_j) (``delta`` in ``counterfactual.csv``). Where
ĉ reaches every imagined transition every dimension can separate, and the AUCs may then just
order the dimensions by their spread. For each folder and shift multiple this prints the
Spearman rank correlation of ``delta`` with ``auc`` (``nan`` when the AUCs are all equal to 3 decimals), the
range of Δ and of the AUC, and the dimensions from the highest AUC to the lowest.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import pandas as pd


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("outs", type=Path, nargs="+")
    args = parser.parse_args()
    for out in args.outs:
        table = pd.read_csv(out / "counterfactual.csv")
        for multiple, rows in table.groupby("multiple"):
            tied = rows["auc"].round(3).nunique() == 1
            rho = float("nan") if tied else rows["delta"].corr(rows["auc"], method="spearman")
            order = " ".join(f"ĉ{d}" for d in rows.sort_values("auc", ascending=False)["dim"])
            print(
                f"{out}: multiple {multiple:g}: Spearman(Δ, AUC) {rho:.2f}; Δ {rows['delta'].min():.3f}-"
                f"{rows['delta'].max():.3f}, AUC {rows['auc'].min():.3f}-{rows['auc'].max():.3f}; by AUC {order}"
            )


if __name__ == "__main__":
    main()
