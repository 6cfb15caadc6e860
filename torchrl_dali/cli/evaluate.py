"""Zero-shot evaluation of trained runs on the evaluation grid, with rliable reports and figures.

    torchrl-dali evaluate runs/a runs/b --out evals/ball_in_cup           # 84 contexts x 50 episodes
    torchrl-dali evaluate runs/a --out evals/quick --quick                # 2 contexts per regime, 2 episodes
    torchrl-dali evaluate dali=runs/a dreamer=runs/b --out evals/x --workers 8 --poi-variant dali
    torchrl-dali evaluate --out evals/ball_in_cup --report-only --reps 5000   # reports of a finished table

Each RUN is a run directory of torchrl-dali train, a checkpoint file, or LABEL=PATH (the label replaces the
variant name in the tables); every run is loaded and checked before any episode runs. Episodes are appended to
OUT/results.jsonl as they finish (rerun the same command to continue), with the uniform-random policy on the
same contexts; then OUT/results.csv / .json, iqm.csv, poi.csv and figures/*.png (docs/evaluation.md).
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

from torchrl_dali._constants import DEFAULT_REPS, REGIMES
from torchrl_dali._optional import require_extra
from torchrl_dali.cli._args import at_least, fail, max_episode_steps, threads
from torchrl_dali.threads import set_threads

# torch, torchrl and the evaluation load in main: --help and bad arguments answer at once.


def parse_args(argv=None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(prog="torchrl-dali evaluate", description=__doc__.split("\n\n")[0])
    add = parser.add_argument
    add("runs", nargs="*", metavar="RUN", help="run directory, checkpoint file, or LABEL=PATH")
    add("--out", required=True, help="output folder (an evaluation there is resumed)")
    add("--task", default=None, help="refuse runs of another task (default: the runs')")
    add("--modality", default=None, choices=["featurized", "pixels"], help="refuse other modalities")
    add("--contexts", default=None, help="evaluation (default, 84 contexts), quick, a set name, or a .json / .csv grid")
    add("--episodes", type=at_least(1), default=None, help="episodes per context (default 50; --quick: 2)")
    add("--quick", action="store_true", help="CPU preset: 2 contexts per regime, 2 episodes")
    steps = "'run' (default: as the runs were trained; full episodes for paper runs), 'full', or agent steps"
    add("--max-episode-steps", default="run", type=max_episode_steps, help=steps)
    add("--seed", type=int, default=0, help="evaluation seed (episode seeds derive from it)")
    add("--workers", type=at_least(1), default=1, help="processes (default 1; see docs/evaluation.md)")
    add("--envs", type=at_least(1), default=16, help="envs per process stepped together (default 16)")
    add("--no-random", action="store_true", help="skip the random policy (no normalised scores)")
    reference = "the normalised score's reference return: a number (default 1000) or a .csv / .json of per-context "
    add(
        "--reference",
        default="1000",
        help=reference + "expert returns (columns task, the context features, reference_return)",
    )
    add("--reps", type=at_least(1), default=DEFAULT_REPS, help=f"bootstrap resamples (default {DEFAULT_REPS})")
    add("--variants", nargs="+", default=None, help="variants (labels) to report, in plot order")
    add("--regimes", nargs="+", default=None, choices=list(REGIMES), help="regimes to report")
    add("--poi-variant", default=None, help="PoI of this variant against the others (default: pairs)")
    add("--report-only", action="store_true", help="no episodes: report OUT/results.jsonl")
    add("--no-report", action="store_true", help="evaluate only")
    add("--threads", type=threads, default=None, help="torch threads of this process (default 1)")
    return parser.parse_args(argv)


def _split_run(spec: str) -> tuple[str | None, str]:
    label, sep, path = spec.partition("=")
    return (label, path) if sep and label and not os.path.exists(spec) else (None, spec)


def _reference(value: str):
    """``--reference``: a number, or the per-context expert returns of a ``.csv`` / ``.json`` file."""
    try:
        return float(value)
    except ValueError:
        pass
    path = Path(value)
    if path.suffix not in (".csv", ".json") or not path.is_file():
        raise ValueError(f"--reference must be a number or an existing .csv / .json file, got {value!r}")
    import pandas as pd

    table = pd.read_csv(path) if path.suffix == ".csv" else pd.read_json(path)
    if "reference_return" not in table.columns:
        raise ValueError(f"{path}: needs a reference_return column, has {list(table.columns)}")
    return table


def main(argv=None) -> int:
    args = parse_args(argv)
    try:
        require_extra("eval")  # the tables, reports and classifiers: fail now, not after the episodes
    except ImportError as error:
        return fail(error)
    from torchrl_dali.evaluation.analysis.reports import check_planned_report, report_from_file, write_reports
    from torchrl_dali.evaluation.rollouts.grid_evaluation import LOG_FILE, evaluate_runs, load_contexts
    from torchrl_dali.evaluation.rollouts.runs import RunLoadError, load_run, training_logs
    from torchrl_dali.evaluation.statistics.scores import RANDOM_VARIANT
    from torchrl_dali.training.run_lock import EXIT_LOCKED, RunLockedError

    out = Path(args.out)
    try:
        reference = _reference(args.reference)
    except ValueError as error:
        return fail(error)
    report_kwargs = dict(variants=args.variants, regimes=args.regimes, poi_variant=args.poi_variant, reps=args.reps)
    set_threads(args.threads)
    if args.report_only:
        try:
            files = report_from_file(out / LOG_FILE, out, reference=reference, **report_kwargs)
        except (FileNotFoundError, KeyError, ValueError) as error:
            return fail(error.args[0] if error.args else error)
        print("\n".join(f"wrote {path}" for path in files.values()))
        return 0
    start = time.monotonic()
    try:
        runs = [
            load_run(path, task=args.task, modality=args.modality, label=label)
            for label, path in map(_split_run, args.runs)
        ]
        task = args.task or (runs[0].task if runs else None)
        if task is None:
            raise ValueError("give at least one RUN (or --task to evaluate the random policy only)")
        contexts = load_contexts(task, "quick" if args.quick and args.contexts is None else args.contexts)
        episodes = args.episodes or (2 if args.quick else 50)
        if not args.no_report:
            labels = [r.label for r in runs]
            check_planned_report(labels=labels, regimes=contexts.regimes, variants=args.variants,
                                 asked_regimes=args.regimes, poi_variant=args.poi_variant)  # fmt: skip
            if not runs or args.no_random:
                raise ValueError("the report needs at least one run and the random policy (drop --no-random)")
        print(
            f"evaluating {len(runs)} run(s) on {task}: {len(contexts)} contexts {contexts.regime_counts()} x "
            f"{episodes} episodes{'' if args.no_random else ' (+ the random policy)'} -> {out}",
            flush=True,
        )
        result = evaluate_runs(runs, out, task=task, contexts=contexts, episodes=episodes, seed=args.seed,
                               max_episode_steps=args.max_episode_steps, random_policy=not args.no_random,
                               reference=reference, workers=args.workers, envs=args.envs,
                               progress=lambda line: print(line, flush=True))  # fmt: skip
    except RunLockedError as error:
        return fail(error, EXIT_LOCKED)
    except (RunLoadError, ValueError, KeyError, FileNotFoundError) as error:
        return fail(error.args[0] if error.args else error)
    elapsed = time.monotonic() - start
    print(f"ran {result.ran} episodes in {elapsed:.0f} s; the table has {len(result.table)} rows")
    table = result.table
    summary = table[table["variant"] != RANDOM_VARIANT].groupby(["variant", "seed", "modality", "regime"])
    # the random policy's return on the same contexts beside each run's (its row is the normalised score's zero)
    columns = [c for c in ("normalized_score", "return", "random_return") if c in table.columns]
    print(summary[columns].mean().round({"normalized_score": 3, "return": 1, "random_return": 1}).to_string())
    if args.no_report:
        return 0
    curves: dict[str, list] = {}
    for run in runs:
        if (log := training_logs(run)) is not None:
            curves.setdefault(run.label, []).append(log)
    try:
        files = write_reports(table, out, learning_curves=curves, **report_kwargs)
    except (KeyError, ValueError) as error:
        return fail(f"{result.log.path}: {error.args[0] if error.args else error}")
    print("\n".join(f"wrote {path}" for path in result.files.values()))
    print("\n".join(f"wrote {path}" for path in files.values()))
    return 0


if __name__ == "__main__":
    sys.exit(main())
