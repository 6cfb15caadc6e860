"""How much the in-training probe of ĉ swings with its random split, on a trained run's replay.

    OMP_NUM_THREADS=1 python studies/reports/monitor_spread.py RUN_DIR [--seeds 20] [--episodes 16]

Reads the last ``--episodes`` whole episodes of the run's stored replay (a copy of the run
directory is opened, so the run is not touched), encodes ĉ once with its trained encoder, and
scores the same ĉ under ``--seeds`` random splits two ways:

- ``holdout``: the monitor before the cross-fitting, one probe fit on ~70 % of the distinct
  contexts and scored on the other ~30 % (at least 2);
- ``folds``: the monitor's :func:`~torchrl_dali.training.context_monitor.probe_scores`, every
  context predicted by a probe fit without it (4 folds), R² pooled over all episodes.

The data and ĉ are the same for both: the spread over seeds is the split's alone. It prints,
per factor, the mean, standard deviation and range of the per-episode R² over the seeds, and
the ratio of the two standard deviations.
"""

from __future__ import annotations

import argparse
import os
import statistics
from pathlib import Path

import torch
from _run_replay import replay_features

from torchrl_dali.linear_probe import r2_or_nan, ridge_probe
from torchrl_dali.training.context_monitor import probe_scores


def holdout_scores(features, contexts, names, *, seed, holdout=0.3, keep=4):
    """The former monitor: one probe fit on the contexts not held out, per-episode R² on the held-out ones."""
    distinct, inverse = torch.unique(contexts[:, 0].double().round(decimals=9), dim=0, return_inverse=True)
    n_out = min(max(2, round(holdout * len(distinct))), len(distinct) - keep)
    order = torch.randperm(len(distinct), generator=torch.Generator().manual_seed(seed))
    held = torch.zeros(len(distinct), dtype=torch.bool)
    held[order[:n_out]] = True
    held = held[inverse]
    x, y = features.double(), contexts.double()
    probe = ridge_probe(x[~held].flatten(0, 1), y[~held].flatten(0, 1), l2=1e-3)
    r2 = r2_or_nan(probe(x[held].mean(1)), y[held][:, 0])
    return {f"r2_{name}_episode": value for name, value in zip(names, r2.tolist(), strict=True)}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("run_dir", type=Path)
    parser.add_argument("--seeds", type=int, default=20)
    parser.add_argument("--episodes", type=int, default=16)
    args = parser.parse_args()

    data = replay_features(args.run_dir, args.episodes)
    names, features, contexts = data.names, data.features, data.contexts
    print(f"{data.describe(args.run_dir)}; {args.seeds} seeds; load {os.getloadavg()}")
    methods = {
        "holdout": lambda seed: holdout_scores(features, contexts, names, seed=seed),
        "folds": lambda seed: probe_scores(features, contexts, names, seed=seed),
    }
    spread = {}
    for method, score in methods.items():
        rows = [score(seed) for seed in range(args.seeds)]
        for name in names:
            values = [row[f"r2_{name}_episode"] for row in rows if f"r2_{name}_episode" in row]
            spread[method, name] = statistics.pstdev(values)
            print(
                f"  {method:8s} {name:18s} per-episode R² mean {statistics.fmean(values):7.3f}  "
                f"sd {spread[method, name]:6.3f}  range [{min(values):7.3f}, {max(values):6.3f}]"
            )
    for name in names:
        print(f"  sd holdout / sd folds, {name}: {spread['holdout', name] / spread['folds', name]:.1f}")


if __name__ == "__main__":
    main()
