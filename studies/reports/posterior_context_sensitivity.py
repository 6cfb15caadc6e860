"""How much a trained shallow posterior reads ĉ: KL of q(z | h, e(o), ĉ) under a shift of ĉ, on replay samples.

    OMP_NUM_THREADS=1 python studies/reports/posterior_context_sensitivity.py RUN_DIR [RUN_DIR ...] [--batches 8]

For each run (a copy of the run directory, ``_run_replay.opened_run``; DALI-S / DALI-S-χ with ĉ in the posterior),
draws ``--batches`` replay samples with the run's sampler and seed, runs the world-model loss's pass
(``h``, ``e(o)`` and ĉ of every world-model step) and prints the mean KL, summed over the
categoricals, between the trained posterior at the step's own inputs and at

- ``ĉ + σ_j`` for each dimension j (σ_j: the spread of ĉ_j over the sample; the counterfactual's shift),
- ĉ of another sample row (a random permutation over rows: mostly another context),
- ``e(o)`` of another sample row (the observation's own weight, for scale).

A posterior that ignores ĉ scores ~0 in the first two rows whatever the third.
"""

from __future__ import annotations

import argparse
import os
from pathlib import Path

import torch
from _run_replay import opened_run

from torchrl_dali.training.replay import from_storage


def kl(logits_p: torch.Tensor, logits_q: torch.Tensor) -> torch.Tensor:
    """KL(p || q) summed over the categoricals, ``[...]``."""
    log_p, log_q = logits_p.log_softmax(-1), logits_q.log_softmax(-1)
    return (log_p.exp() * (log_p - log_q)).sum(-1).sum(-1)


@torch.no_grad()
def sensitivity(run_dir: Path, batches: int, seed: int = 0) -> dict[str, float]:
    with opened_run(run_dir) as run:
        loss = run.agent.world_model_loss
        if not run.agent.world_model.context_in_posterior:
            raise ValueError(f"{run_dir.name}: its posterior does not read ĉ")
        loss.eval()
        torch.manual_seed(seed)
        sums: dict[str, float] = {}
        for _ in range(batches):
            _, out = loss(from_storage(run.replay.sample()))
            h, e, c = out["next", "belief"], out["next", "obs_embedding"], out["next", "context_embedding"]
            base = loss.frozen_posterior_logits(h, e, c)
            rows = torch.randperm(c.shape[0])
            shifted = {"c from another row": (h, e, c[rows]), "e(o) from another row": (h, e[rows], c)}
            sigma = c.reshape(-1, c.shape[-1]).std(0)
            for j, step in enumerate(torch.diag(sigma)):  # row j: sigma_j in dimension j, 0 elsewhere
                shifted[f"c{j} + 1 sigma"] = (h, e, c + step)
            for name, inputs in shifted.items():
                sums[name] = sums.get(name, 0.0) + float(kl(base, loss.frozen_posterior_logits(*inputs)).mean())
        return {name: value / batches for name, value in sums.items()}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("run_dirs", type=Path, nargs="+")
    parser.add_argument("--batches", type=int, default=8)
    args = parser.parse_args()
    print(f"load {os.getloadavg()}")
    results = {run_dir: sensitivity(run_dir, args.batches) for run_dir in args.run_dirs}
    labels = [f"{run_dir.parent.name}/{run_dir.name.rsplit('_', 1)[-1]}" for run_dir in results]
    width = max(12, *map(len, labels))
    print(f"{'mean KL (nats)':22s}" + "".join(f"{label:>{width + 2}}" for label in labels))
    for name in next(iter(results.values())):
        print(f"{name:22s}" + "".join(f"{results[run_dir][name]:>{width + 2}.4f}" for run_dir in results))


if __name__ == "__main__":
    main()
