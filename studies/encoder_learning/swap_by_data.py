"""Post hoc: the context-swap ratio of trained runs on four kinds of data, to see where the forward model uses ĉ.

The goal's swap ratio (the instrument, ``analyse encoder``) is measured on random-action episodes of held-out
Interpolate contexts; the in-training monitor's (``context/swap_ratio``) on the agent's own recent replay, in
training contexts. This prints, per run, the swap ratio (trained weights) on the instrument's random-action
episodes of its *training-range* contexts (the split the probe fits on, ``fit``: 40 contexts of the ``double``
set, the first 40 of the 100 the study's runs trained on), on 40 random-action episodes of *unseen* contexts
drawn the same way (context seed 1 instead of the runs' 0), on its Interpolate and Extrapolate episodes (as the
instrument), and the monitor's last three values:

    python studies/encoder_learning/swap_by_data.py RUN_DIR [RUN_DIR ...] [--scalars RECORD_DIR ...]

``--scalars``: the runs' committed records (``final_code/runs/<name>``), read for the monitor's values when the
run folder's logs are elsewhere (default: each run directory's own ``logs/scalars``).
"""

from __future__ import annotations

import argparse
import csv
import functools
from pathlib import Path

import torch

from torchrl_dali.envs.contexts import ContextSet
from torchrl_dali.evaluation.analysis.encoder_instrument import EncoderDataSpec, encoder_dataset
from torchrl_dali.evaluation.analysis.probe import collect_random_episodes
from torchrl_dali.evaluation.rollouts.runs import load_run
from torchrl_dali.objectives.context_diagnostics import context_swap_test, forward_dynamics_rows

SPLITS = ("fit", "unseen", "interpolate", "extrapolate")


def monitor_tail(scalars: Path, count: int = 3) -> list[float]:
    path = scalars / "context" / "swap_ratio.csv"
    if not path.is_file():
        return []
    with open(path) as f:
        rows = list(csv.reader(f))[1:]
    return [float(row[1]) for row in rows[-count:]]


@functools.cache
def unseen_episodes(spec: EncoderDataSpec):
    """Random-action episodes of ``spec.fit_contexts`` contexts drawn as the runs' own (``double``), context seed 1."""
    contexts = ContextSet.from_name(spec.task, "double", num_contexts=spec.fit_contexts, seed=1)
    return collect_random_episodes(
        spec.task,
        contexts,
        episodes_per_context=1,
        max_steps=spec.max_steps,
        seed=spec.seed + 3,
        action_repeat=spec.action_repeat,
    )


def split_episodes(run, cache_dir=None, **spec_overrides) -> dict:
    """The instrument's episodes of a run (``spec_overrides``: :class:`EncoderDataSpec` fields) and the unseen ones."""
    spec = EncoderDataSpec.of_run(run.config, **spec_overrides)
    return {**encoder_dataset(spec, cache_dir=cache_dir), "unseen": unseen_episodes(spec)}


def swap_ratios(run, data: dict) -> dict[str, float]:
    """The swap ratio of a loaded run's trained context encoder and forward model on each of :data:`SPLITS`."""
    context, forward_model = run.agent.context, run.agent.forward_model
    context.eval()
    out = {}
    with torch.no_grad():
        for split in SPLITS:
            e = data[split]
            rows = forward_dynamics_rows(
                context, e["observation"].float(), e["action"].float(), e["is_init"], e["next", "observation"].float()
            )
            # the swap test compares episodes by which share a context: the raw values do
            out[split] = context_swap_test(forward_model, rows, e["context_value"][:, 0])["swap_ratio"]
    return out


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("runs", nargs="+", type=Path)
    parser.add_argument("--scalars", nargs="*", type=Path, default=None, help="the runs' records, in order")
    args = parser.parse_args(argv)
    if args.scalars is not None and len(args.scalars) != len(args.runs):
        parser.error(f"--scalars: one record per run, got {len(args.scalars)} for {len(args.runs)} runs")
    columns = ["training contexts", "unseen contexts", "Interpolate", "Extrapolate", "monitor, last three (own replay)"]
    print("| run | " + " | ".join(columns) + " |")
    print("|---|---|---|---|---|---|")
    for index, run_dir in enumerate(args.runs):
        scalars = args.scalars[index] / "scalars" if args.scalars else run_dir / "logs" / "scalars"
        run = load_run(run_dir)
        ratios = swap_ratios(run, split_episodes(run))
        tail = " / ".join(f"{v:.2f}" for v in monitor_tail(scalars)) or "-"
        cells = " | ".join(f"{ratios[s]:.2f}" for s in SPLITS)
        print(f"| {run_dir.name} | {cells} | {tail} |", flush=True)


if __name__ == "__main__":
    main()
