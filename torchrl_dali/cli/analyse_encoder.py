"""``torchrl-dali analyse encoder``: has the run's context encoder learnt the context?

Scores the run's context group, trained and at its initial weights, on the instrument's fixed
random-action dataset (:mod:`torchrl_dali.evaluation.analysis.encoder_instrument`) and writes
OUT/encoder.csv (``weights, split, metric, factor, value``) and OUT/encoder.json (the headline
figures), then prints them.
"""

from __future__ import annotations

import json
import sys
import time
from pathlib import Path

#: The figures printed and kept in encoder.json (Interpolate and Extrapolate each).
HEADLINE = ("r2_episode", "swap_ratio", "zero_ratio", "spread_between_within")


def add_parser(sub, at_least, threads) -> None:
    """The ``encoder`` subcommand's options (``sub``: the ``analyse`` subparsers)."""
    parser = sub.add_parser(
        "encoder",
        help="the encoder instrument: trained vs initial weights on fixed random-action episodes",
        description="Has the run's context encoder learnt the context? "
        "Its trained and initial weights on fixed random-action episodes.",
    )
    parser.add_argument("run", help="run directory or checkpoint file (a featurized DALI run)")
    parser.add_argument("--out", required=True, help="output folder")
    parser.add_argument("--task", default=None, help="refuse a run of another task")
    parser.add_argument(
        "--fit-contexts", type=at_least(4), default=40, help="training-range contexts the probe is fit on (40)"
    )
    parser.add_argument("--episodes", type=at_least(1), default=2, help="episodes per held-out grid context (2)")
    parser.add_argument("--seed", type=int, default=0, help="seed of the dataset's actions (0)")
    parser.add_argument(
        "--cache", default=None, help="dataset cache folder (default $TORCHRL_DALI_CACHE or ~/.cache/torchrl_dali)"
    )
    parser.add_argument("--threads", type=threads, default=None, help="torch threads of this process (default 1)")


def summary(rows: list[dict]) -> dict:
    """``{weights: {split: {metric[/factor]: value}}}`` of the headline figures."""
    out: dict = {}
    for row in rows:
        if row["metric"] not in HEADLINE:
            continue
        name = row["metric"] + (f"/{row['factor']}" if row["factor"] else "")
        out.setdefault(row["weights"], {}).setdefault(row["split"], {})[name] = row["value"]
    return out


def table(rows: list[dict]) -> str:
    """The headline figures, trained next to initial, one line per split and figure."""
    figures = summary(rows)
    lines = [f"{'split':<12} {'figure':<32} {'trained':>9} {'initial':>9}"]
    for split, values in figures.get("trained", {}).items():
        for name, value in values.items():
            initial = figures.get("initial", {}).get(split, {}).get(name, float("nan"))
            lines.append(f"{split:<12} {name:<32} {value:>9.3f} {initial:>9.3f}")
    return "\n".join(lines)


NOTE = """\
r2_episode: per-episode ridge R² of the probe ĉ -> context, fit on training-range contexts (0: a constant guess).
swap_ratio: L_FD with another context's mean ĉ / with the episode's own (1.0: the forward model ignores the context).
spread_between_within: ĉ's std between episodes / within them (above 1: ĉ follows the context more than the state).
initial: the same run's encoder and forward model at their initial weights, same token and delta statistics."""


def main(args) -> int:
    from torchrl_dali.evaluation.analysis.encoder_instrument import EncoderDataSpec, analyse_encoder, encoder_dataset
    from torchrl_dali.evaluation.rollouts.runs import RunLoadError, load_run, weights_digest
    from torchrl_dali.provenance import append_provenance
    from torchrl_dali.threads import set_threads

    set_threads(args.threads)
    start = time.monotonic()
    out = Path(args.out)
    try:
        run = load_run(args.run, task=args.task)
        spec = EncoderDataSpec.of_run(
            run.config, fit_contexts=args.fit_contexts, heldout_episodes=args.episodes, seed=args.seed
        )
        data = None
        if run.agent.forward_model is not None and run.modality == "featurized":  # else analyse_encoder says why
            data = encoder_dataset(spec, cache_dir=args.cache)
        rows = analyse_encoder(run, data, spec=spec)
    except (RunLoadError, ValueError, KeyError) as error:
        print(f"error: {error.args[0] if error.args else error}", file=sys.stderr)
        return 2
    out.mkdir(parents=True, exist_ok=True)
    with open(out / "encoder.csv", "w") as f:
        f.write("weights,split,metric,factor,value\n")
        for row in rows:
            f.write(f"{row['weights']},{row['split']},{row['metric']},{row['factor']},{row['value']!r}\n")
    figures = {"run": str(run.path), "env_steps": run.env_steps, "dataset": spec.key(), **summary(rows)}
    (out / "encoder.json").write_text(json.dumps(figures, indent=2) + "\n")
    print(f"{run.label} ({run.task}) at {run.env_steps} env steps; dataset {spec.key()}")
    print(table(rows))
    print(NOTE)
    argv = list(sys.argv[1:])
    append_provenance(out, "analyse", argv=argv, run=str(run.state_path), weights=weights_digest(run.agent))
    print(f"wrote {out / 'encoder.csv'}, {out / 'encoder.json'} in {time.monotonic() - start:.0f} s")
    return 0
