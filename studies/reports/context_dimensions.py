"""Which ĉ dimension tracks which context factor, on a trained run's replay.

    OMP_NUM_THREADS=1 python studies/reports/context_dimensions.py RUN_DIR [--episodes 60]

Reads the last ``--episodes`` whole episodes of the run's stored replay (a copy of the run
directory is opened, so the run is not touched), encodes ĉ with its trained encoder (the
in-training monitor's :meth:`~torchrl_dali.training.context_monitor.ContextMonitor.features`),
and prints, per ĉ dimension j, its spread σ(ĉ_j) over all steps (the Δ of the counterfactual
shift, as ``analyse counterfactual`` measures it on its own start states) and the Pearson
correlation, across episodes, of the episode-mean ĉ_j with each normalised context factor.
The counterfactual AUC says how much a shift of ĉ_j changes the imagination; this says which
factor ĉ_j varies with in the data.
"""

from __future__ import annotations

import argparse
import os
from pathlib import Path

import torch
from _run_replay import replay_features


def correlations(features: torch.Tensor, contexts: torch.Tensor) -> torch.Tensor:
    """``[D, F]`` Pearson correlations across episodes of the episode means of ``features`` and ``contexts``."""
    x, y = features.double().mean(1), contexts.double()[:, 0]
    x, y = x - x.mean(0), y - y.mean(0)
    return (x.T @ y) / (x.norm(dim=0)[:, None] * y.norm(dim=0)[None, :])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("run_dir", type=Path)
    parser.add_argument("--episodes", type=int, default=60)
    args = parser.parse_args()

    data = replay_features(args.run_dir, args.episodes)
    names, features, contexts = data.names, data.features, data.contexts
    print(f"{data.describe(args.run_dir)}; load {os.getloadavg()}")
    sigma = features.double().flatten(0, 1).std(0)
    corr = correlations(features, contexts)
    print("  dim  sigma  " + "  ".join(f"corr {name:>13s}" for name in names))
    for j in range(features.shape[-1]):
        print(f"  ĉ{j}  {sigma[j]:6.3f}  " + "  ".join(f"{corr[j, f]:18.2f}" for f in range(len(names))))


if __name__ == "__main__":
    main()
