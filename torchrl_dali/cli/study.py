"""The CPU-scale study: DALI against Dreamer-DR on one task, resumable phase by phase.

    torchrl-dali study --dry-run                                  # the plan, nothing run
    torchrl-dali study --phases budget                            # Dreamer-DR learning curve, up to 60 min
    torchrl-dali study --phases train evaluate report --jobs 2    # the rest (skips what is done)
    torchrl-dali study --task walker-walk --steps 40000           # another task, a fixed budget

Phases (each skips what is done: rerunning the same command after an interruption continues):

- ``budget``: the ``cpu``-preset Dreamer-DR on ``--task`` / ``--contexts``, evaluated every ``--budget-interval``
  env steps on ``--budget-contexts`` training contexts x ``--budget-episodes``, until its mean return reaches
  ``--target`` or ``--budget-minutes`` of training pass (the random policy on the same contexts alongside);
  writes OUT/budget.json (the curve, the random return, where the target was reached).
- ``train``: ``--variants`` x ``--seeds`` through ``torchrl-dali sweep`` with equal env steps (``--steps``,
  default budget.json's, in whole episodes), checkpoints under ``--runs-dir``.
- ``evaluate``: every run on ``--eval-contexts`` (default the 84-context grid) x ``--episodes`` with the random
  policy, through ``torchrl-dali evaluate`` (resumable OUT/results.jsonl; results.csv, iqm.csv, poi.csv of
  DALI-S-χ against each other variant, figures). With ``train`` in the same command each run is evaluated (and,
  with ``report``, probed) as soon as it is trained, in one of the ``--jobs`` slots (logs: RUNS_DIR/study_jobs/).
- ``report``: per run the in-agent ridge probe (``torchrl-dali analyse probe``) under OUT/probe/<run>/, the
  counterfactual AUC of the best DALI-S-χ seed under OUT/counterfactual/, then OUT/probe.csv and OUT/summary.md.

Every phase appends a record to OUT/study_log.jsonl: the command, the git commit, the machine (cores, load),
start and end times.
"""

from __future__ import annotations

import argparse
import datetime
import json
import math
import os
import platform
import sys
import time
from pathlib import Path

from torchrl_dali._constants import CHECKPOINT_DIR
from torchrl_dali.cli import sweep
from torchrl_dali.cli._args import add_overrides, fail
from torchrl_dali.cli.local_runs import Job, LocalRuns
from torchrl_dali.provenance import git_state

# the training code (torch, torchrl) loads in the functions that use it: --help answers at once.

PHASES = ("budget", "train", "evaluate", "report")
STUDY_VARIANTS = ("dreamer-dr", "crssm-s", "dali-s", "dali-s-x")
#: Controls: a label that --variants accepts -> (the variant it trains, the settings it adds). Their runs
#: are named and reported under the label.
CONTROLS = {"dali-s-frozen": ("dali-s", ("agent.freeze_context=true",))}
#: The variant whose PoI against the others is reported, and whose best seed gets the counterfactuals.
HEADLINE = "dali-s-x"
BASELINE = "dreamer-dr"
LOG = "study_log.jsonl"
#: analyse's default stride 10 gives ~4,000 start states, whose classifiers (SVMs, quadratic in
#: the samples) had not finished after 20 minutes on 2 cores; 50 gives 840 in about 4 minutes.
CF_STRIDE = 50
JOB_LOGS = "study_jobs"  # under RUNS_DIR: the logs of the evaluations and probes the train phase starts


def parse_args(argv=None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    add = parser.add_argument
    add("--task", default="ball_in_cup-catch")
    add("--contexts", default="double", help="training context set")
    add("--variants", nargs="+", default=list(STUDY_VARIANTS))
    add("--seeds", nargs="+", type=int, default=[0, 1, 2])
    add("--preset", default="cpu")
    add_overrides(parser)
    add("--phases", nargs="+", default=list(PHASES), choices=PHASES)
    add("--runs-dir", default=None, help="checkpoints (default runs/study_<task>)")
    add("--out", default=None, help="results (default docs/results/<domain>_cpu)")
    add("--budget-minutes", type=float, default=60.0, help="training time of the budget run")
    add("--budget-interval", type=int, default=5000, help="env steps between budget evaluations")
    add("--budget-max-steps", type=int, default=200_000, help="env steps the budget run may reach")
    add("--budget-contexts", type=int, default=5, help="training contexts of the budget evaluations")
    add("--budget-episodes", type=int, default=2, help="episodes per context there")
    add("--target", type=float, default=600.0, help="the return the budget run must reach")
    add("--steps", type=int, default=None, help="env steps per run (default: budget.json's)")
    add("--eval-contexts", default=None, help="as evaluate --contexts (default: the 84 grid)")
    add("--episodes", type=int, default=10, help="evaluation episodes per context")
    add("--reps", type=int, default=None, help="bootstrap resamples (default evaluate's)")
    add("--probe-episodes", type=int, default=1, help="probe episodes per context")
    add("--probe-fit-contexts", type=int, default=20, help="training contexts the probe fits on")
    add("--cf-horizon", type=int, default=50, help="counterfactual horizon H (paper 5.3: 50)")
    add("--cf-actions", default="policy", choices=["zero", "policy"])
    cf = "as analyse counterfactual --contexts (default: the task's default context, as the authors' code)"
    add("--cf-contexts", default="default", help=cf)
    cf = f"the counterfactual runs on the best seed of these variants (default {HEADLINE})"
    add("--cf-variants", nargs="+", default=[HEADLINE], help=cf)
    add("--cf-episodes", type=int, default=84, help="counterfactual episodes per context")
    cf = f"steps between start states (default {CF_STRIDE}: with 84 episodes 840 on ball_in_cup's cpu preset, "
    add("--cf-stride", type=int, default=CF_STRIDE, help=cf + "the paper 2,500)")
    encoder = "the report adds the encoder instrument (analyse encoder) of every run with a context encoder"
    add("--encoder", action="store_true", help=encoder)
    add("--quick-analyses", action="store_true", help="analyse --quick (tests, smoke runs)")
    add("--jobs", type=int, default=2, help="runs / evaluation workers at a time")
    add("--threads", type=int, default=1, help="torch threads per process")
    add("--dry-run", action="store_true", help="print the plan and what is done; run nothing")
    args = parser.parse_args(argv)
    args.runs_dir = Path(args.runs_dir or f"runs/study_{args.task}")
    args.out = Path(args.out or f"docs/results/{args.task.split('-')[0]}_cpu")  # e.g. docs/results/ball_in_cup_cpu
    return args


# ---------------------------------------------------------------- records
def machine() -> dict:
    """Cores, load averages (as ``uptime`` prints them), platform."""
    load = os.getloadavg() if hasattr(os, "getloadavg") else None
    return {"cores": os.cpu_count(), "load": load, "platform": platform.platform(), "python": platform.python_version()}


def commit() -> dict:
    """The git commit of this checkout (``None`` outside one) and whether it has uncommitted changes."""
    head, dirty = git_state(Path(__file__).resolve().parents[2])
    return {"commit": head, "dirty": dirty}


def log_phase(out: Path, phase: str, started: float, **extra) -> None:
    out.mkdir(parents=True, exist_ok=True)
    start = datetime.datetime.fromtimestamp(started, datetime.timezone.utc).isoformat(timespec="seconds")
    seconds = round(time.time() - started, 1)
    record = {"phase": phase, "argv": sys.argv, "started": start, "seconds": seconds, **commit(), **machine(), **extra}
    with open(out / LOG, "a") as f:
        f.write(json.dumps(record, default=str) + "\n")


# ---------------------------------------------------------------- budget
def budget_config(args):
    from torchrl_dali.training.config import make_config

    budget = dict(total_steps=args.budget_max_steps, eval_every=args.budget_interval,
                  eval_contexts=args.budget_contexts, eval_episodes=args.budget_episodes,
                  checkpoint_every=args.budget_interval)  # fmt: skip
    overrides = [f"{key}={value}" for key, value in budget.items()] + args.overrides
    return make_config(BASELINE, args.task, contexts=args.contexts, preset=args.preset, seed=0, overrides=overrides)


def read_budget(out: Path) -> dict | None:
    path = out / "budget.json"
    return json.loads(path.read_text()) if path.is_file() else None


def _write_json(path: Path, data) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(".tmp")
    tmp.write_text(json.dumps(data, indent=2, default=str))
    os.replace(tmp, path)


def run_budget(args) -> dict:
    """Trains the budget run chunk by chunk (resumable) and writes OUT/budget.json after each evaluation."""
    from torchrl_dali.envs import ContextSet
    from torchrl_dali.evaluation.rollouts.zero_shot import evaluate
    from torchrl_dali.training.checkpoint import CheckpointManager
    from torchrl_dali.training.loop import Training

    cfg = budget_config(args)
    run_dir = args.runs_dir / f"budget_{args.task}_{BASELINE}_{args.contexts}_s0"
    budget = read_budget(args.out) or {}
    if budget.get("done"):
        return budget
    contexts = ContextSet.from_name(cfg.task, cfg.contexts, seed=cfg.context_seed)[: cfg.eval_contexts]
    if "random_return" not in budget:
        random = evaluate("random", cfg.task, contexts, episodes=cfg.eval_episodes, action_repeat=cfg.action_repeat,
                          max_episode_steps=cfg.max_episode_steps, seed=cfg.seed + 10_000)  # fmt: skip
        random_return = float(sum(r.mean for r in random) / len(random))
        budget = {"task": cfg.task, "contexts": cfg.contexts, "preset": cfg.preset, "variant": BASELINE,
                  "target": args.target, "budget_minutes": args.budget_minutes, "eval_contexts": cfg.eval_contexts,
                  "eval_episodes": cfg.eval_episodes, "action_repeat": cfg.action_repeat,
                  "random_return": random_return, "curve": [], "run_dir": str(run_dir)}  # fmt: skip
    resume = CheckpointManager(run_dir / CHECKPOINT_DIR).exists()
    run = Training(cfg, run_dir, resume=resume, evaluate=evaluate)
    try:
        while True:
            seen = {row["env_steps"] for row in budget["curve"]}
            for step, value in run.eval_history:
                if step not in seen:
                    budget["curve"].append({"env_steps": step, "return": value, "train_seconds": run.counters.elapsed})
            budget["curve"].sort(key=lambda row: row["env_steps"])
            reached = [row for row in budget["curve"] if row["return"] >= args.target]
            budget["reached_at"] = reached[0]["env_steps"] if reached else None
            out_of_time = run.counters.elapsed >= 60 * args.budget_minutes
            finished = run.counters.env_steps >= cfg.total_steps
            budget["done"] = bool(reached) or out_of_time or finished
            budget["steps"] = _budget_steps(budget, cfg)
            _write_json(args.out / "budget.json", budget)
            if budget["done"]:
                return budget
            run.run(max_env_steps=run.counters.env_steps + cfg.eval_every, handle_signals=True)
            if run._stop_requested:
                raise KeyboardInterrupt
    finally:
        run.close()


def _budget_steps(budget: dict, cfg) -> int:
    """The study's env steps per run: where the target was reached, else the last evaluation's (whole episodes)."""
    step = budget.get("reached_at") or (budget["curve"][-1]["env_steps"] if budget["curve"] else 0)
    episode = cfg.episode_length
    return max(episode * math.ceil(step / episode), cfg.prefill_steps + episode)


# ---------------------------------------------------------------- train / evaluate / report
def train_steps(args) -> int:
    if args.steps is not None:
        return args.steps
    budget = read_budget(args.out)
    if not budget or not budget.get("done"):
        raise ValueError("no finished budget phase in OUT/budget.json: run --phases budget first or pass --steps")
    return int(budget["steps"])


def sweep_argv(args, steps: int, control: str | None = None) -> list[str]:
    """The sweep of the study's variants, or with ``control`` the sweep of that control's runs."""
    if control is None:
        variants, extra = [v for v in args.variants if v not in CONTROLS], ()
    else:
        variant, extra = CONTROLS[control]
        variants = [variant]
    argv = ["--task", args.task, "--variants", *variants, "--seeds", *map(str, args.seeds)]
    argv += ["--contexts", args.contexts, "--preset", args.preset, "--sweep-dir", str(args.runs_dir)]
    argv += ["--jobs", str(args.jobs), "--threads", str(args.threads), "--set", f"total_steps={steps}"]
    argv += [word for item in (*args.overrides, *extra) for word in ("--set", item)]
    return argv + (["--label", control] if control else [])


def sweeps(args, steps: int) -> list[list[str]]:
    """The argv of every sweep the train phase runs: the variants', then one per control."""
    plain = [] if all(v in CONTROLS for v in args.variants) else [sweep_argv(args, steps)]
    return plain + [sweep_argv(args, steps, control=v) for v in args.variants if v in CONTROLS]


def sweep_runs(args, steps: int) -> list[tuple[Path, list[str]]]:
    """``(run_dir, command)`` of every run of the train phase, in the order of :func:`sweeps`."""
    return [run for argv in sweeps(args, steps) for run in sweep.runs(sweep.parse_args(argv))]


def planned_runs(args, steps: int) -> list[tuple[str, int, Path]]:
    """``(variant, seed, run_dir)`` of the train phase in ``--variants`` order (configs validated); a
    control's runs under its label."""
    plain = [v for v in args.variants if v not in CONTROLS]
    order = plain + [v for v in args.variants if v in CONTROLS]  # the order of sweeps(): sweep's within each
    combos = [(v, s) for v in order for s in args.seeds]  # (one context set, one modality)
    runs = [(v, s, d) for (v, s), (d, _) in zip(combos, sweep_runs(args, steps), strict=True)]
    return sorted(runs, key=lambda run: args.variants.index(run[0]))  # stable: seeds stay in order


def evaluate_argv(args, runs, workers: int | None = None, report: bool = True) -> list[str]:
    argv = [f"{v}={d}" if v in CONTROLS else str(d) for v, _, d in runs]  # a control's rows under its label
    argv += ["--out", str(args.out), "--episodes", str(args.episodes)]
    argv += ["--workers", str(workers or args.jobs), "--threads", str(args.threads), "--variants", *args.variants]
    argv += ([] if report else ["--no-report"]) + (["--poi-variant", HEADLINE] if HEADLINE in args.variants else [])
    argv += ["--contexts", args.eval_contexts] if args.eval_contexts else []
    return argv + (["--reps", str(args.reps)] if args.reps else [])


def probe_argv(args, run_dir: Path) -> list[str]:
    argv = ["probe", str(run_dir), "--out", str(args.out / "probe" / run_dir.name)]
    argv += ["--episodes", str(args.probe_episodes), "--fit-contexts", str(args.probe_fit_contexts)]
    argv += ["--threads", str(args.threads)] + (["--contexts", args.eval_contexts] if args.eval_contexts else [])
    return argv + (["--quick"] if args.quick_analyses else [])


def counterfactual_argv(args, run_dir: Path) -> list[str]:
    argv = ["counterfactual", str(run_dir), "--out", str(args.out / "counterfactual")]
    argv += ["--horizon", str(args.cf_horizon), "--actions", args.cf_actions, "--threads", str(args.threads)]
    argv += ["--episodes", str(args.cf_episodes)] + (["--stride", str(args.cf_stride)] if args.cf_stride else [])
    return argv + ["--contexts", args.cf_contexts] + (["--quick"] if args.quick_analyses else [])


def probed(args, run_dir: Path) -> bool:
    return (args.out / "probe" / run_dir.name / "probe.csv").is_file()


def has_encoder(variant: str) -> bool:
    """Whether the runs of ``variant`` (or of the control of that name) have a context encoder."""
    from torchrl_dali.modules.variants import get_variant

    return get_variant(CONTROLS.get(variant, (variant,))[0]).learns_context


def encoder_argv(args, run_dir: Path) -> list[str]:
    argv = ["encoder", str(run_dir), "--out", str(args.out / "encoder" / run_dir.name), "--threads", str(args.threads)]
    return argv + (["--fit-contexts", "4", "--episodes", "1"] if args.quick_analyses else [])


def encoded(args, run_dir: Path) -> bool:
    return (args.out / "encoder" / run_dir.name / "encoder.json").is_file()


def _module(name: str, argv: list[str]) -> list[str]:
    return [sys.executable, "-m", f"torchrl_dali.cli.{name}", *argv]


def analysis_jobs(args, runs, probes: bool) -> list:
    """The evaluation of trained ``runs`` (group ``evaluate``: one writer of OUT) and their probes if ``probes``."""
    logs = args.runs_dir / JOB_LOGS
    name = runs[0][2].name if len(runs) == 1 else "trained_before"
    evaluation = _module("evaluate", evaluate_argv(args, runs, workers=1, report=False))
    jobs = [Job(logs / f"evaluate_{name}", evaluation, group="evaluate")]
    if probes:
        jobs += [Job(logs / f"probe_{d.name}", _module("analyse", probe_argv(args, d))) for _, _, d in runs
                 if not probed(args, d)]  # fmt: skip
    if probes and args.encoder:
        jobs += [Job(logs / f"encoder_{d.name}", _module("analyse", encoder_argv(args, d))) for v, _, d in runs
                 if has_encoder(v) and not encoded(args, d)]  # fmt: skip
    return jobs


def train_and_analyse(args, steps: int, runs) -> int:
    """The train phase, each run evaluated (and probed, with ``report``) as soon as it is trained.

    The evaluations share the ``--jobs`` slots with the training runs and go ahead of the runs not
    started yet; the runs trained before this command are evaluated first (if any run is left to
    train). Returns the sweep's exit status; a failed evaluation or probe is only reported, since
    the evaluate / report phases redo it.
    """
    probes = "report" in args.phases
    todo, _ = sweep.to_launch(sweep_runs(args, steps))
    by_dir = {run[2]: run for run in runs}

    def then(run_dir: Path, code: int) -> list:
        if run_dir not in by_dir or code != 0 or not sweep.finished(run_dir):
            return []
        print(f"trained {run_dir.name}: its evaluation{' and probe' if probes else ''} start next", flush=True)
        return analysis_jobs(args, [by_dir[run_dir]], probes)

    trained = [run for run in runs if sweep.finished(run[2])]
    # With nothing left to train there is nothing to overlap: the evaluate and report phases that follow do the
    # same in this process, without a subprocess that imports torch to find its episodes done.
    first = analysis_jobs(args, trained, probes) if trained and todo else []
    print(f"{len(todo)} runs to train, each evaluated as soon as it is trained ({args.runs_dir})", flush=True)
    result = LocalRuns(first + todo, args.jobs, say=lambda line: print(line, flush=True), then=then).run()
    for log_dir, code in result.codes.items():
        if log_dir not in by_dir and code:  # an evaluation or a probe
            print(f"warning: {log_dir.name} exited with {code} (log: {log_dir / 'stdout.log'}); the next phases "
                  f"redo it", file=sys.stderr)  # fmt: skip
    return sweep.report_local(result, todo)


def best_seed_run(table, variants, runs) -> Path | None:
    """The run directory of the (variant, seed) among ``variants`` (a name or several) with the highest mean
    normalised score (or return)."""
    variants = [variants] if isinstance(variants, str) else list(variants)
    rows = table[table["variant"].isin(variants)]
    if rows.empty:
        return None
    column = "normalized_score" if "normalized_score" in rows.columns else "return"
    variant, seed = rows.groupby(["variant", "seed"])[column].mean().idxmax()
    return next(d for v, s, d in runs if v == variant and s == int(seed))


def _call(main, argv: list[str], what: str) -> None:
    code = main(argv)
    if code:
        raise RuntimeError(f"{what} failed with exit code {code} (arguments: {' '.join(argv)})")


def run_report(args, runs) -> list[Path]:
    from torchrl_dali.cli import analyse
    from torchrl_dali.evaluation.analysis.study_report import (
        collect_encoder_figures,
        collect_probe_scores,
        write_summary,
    )
    from torchrl_dali.evaluation.statistics.scores import read_results

    for variant, _, run_dir in runs:
        if not probed(args, run_dir):
            _call(analyse.main, probe_argv(args, run_dir), f"the probe of {run_dir}")
        if args.encoder and has_encoder(variant) and not encoded(args, run_dir):
            _call(analyse.main, encoder_argv(args, run_dir), f"the encoder instrument of {run_dir}")
    table = read_results(args.out / "results.csv")
    best = best_seed_run(table, args.cf_variants, runs)
    failed = args.out / "counterfactual" / "error.txt"
    if best is not None and not (args.out / "counterfactual" / "counterfactual.csv").is_file():
        try:
            _call(analyse.main, counterfactual_argv(args, best), f"the counterfactuals of {best}")
            failed.unlink(missing_ok=True)
        except RuntimeError as error:  # keep the other reports; summary.md says it failed, a rerun retries
            failed.parent.mkdir(parents=True, exist_ok=True)
            failed.write_text(f"{error}\n")
            print(f"warning: {error}", file=sys.stderr)
    names = {run_dir.name: (v, s) for v, s, run_dir in runs}
    probes = collect_probe_scores(names, args.out / "probe")
    probes.to_csv(args.out / "probe.csv", index=False)
    files = [args.out / "probe.csv"]
    encoder = collect_encoder_figures(names, args.out / "encoder") if args.encoder else None
    if encoder is not None:
        encoder.to_csv(args.out / "encoder.csv", index=False)
        files.append(args.out / "encoder.csv")
    summary = write_summary(args.out, probes=probes, encoder=encoder, best_run=best, headline=HEADLINE,
                            baseline=BASELINE, cf_variants=args.cf_variants)  # fmt: skip
    return [*files, summary]


def plan(args) -> list[str]:
    """What each phase would do, and what is already done."""
    lines = [f"study of {args.variants} x seeds {args.seeds} on {args.task} ({args.contexts}), preset {args.preset}"]
    lines.append(f"  results -> {args.out}, checkpoints -> {args.runs_dir}")
    budget = read_budget(args.out)
    if "budget" in args.phases:
        cfg = budget_config(args)
        state = "done" if budget and budget.get("done") else ("started" if budget else "to do")
        lines.append(
            f"budget [{state}]: {BASELINE} up to {args.budget_minutes:g} min / {cfg.total_steps} env steps, "
            f"eval every {cfg.eval_every} on {cfg.eval_contexts} training contexts x {cfg.eval_episodes} episodes "
            f"(+ random), target {args.target:g}"
        )
    try:
        steps = train_steps(args)
    except ValueError:
        lines.append("train / evaluate / report: wait for the budget (or pass --steps)")
        return lines
    runs = planned_runs(args, steps)
    done = [d for _, _, d in runs if sweep.finished(d)]
    if "train" in args.phases:
        lines.append(f"train: {len(runs)} runs of {steps} env steps, {len(done)} finished")
        for variant, seed, run_dir in runs:
            lines.append(f"  {'done ' if run_dir in done else 'to do'} {variant} seed {seed}: {run_dir}")
    if "evaluate" in args.phases:
        rows = _count_lines(args.out / "results.jsonl")
        lines.append(
            f"evaluate: {args.eval_contexts or 'the 84-context grid'} x {args.episodes} episodes per run + random "
            f"({rows} episodes logged in {args.out / 'results.jsonl'})"
            + ("; each run as soon as it is trained" if "train" in args.phases else "")
        )
    if "report" in args.phases:
        done_probes = sum(probed(args, d) for _, _, d in runs)
        cf = (args.out / "counterfactual" / "counterfactual.csv").is_file()
        with_encoder = [d for v, _, d in runs if has_encoder(v)] if args.encoder else []
        encoders = f"encoder instrument {sum(encoded(args, d) for d in with_encoder)}/{len(with_encoder)} done; "
        lines.append(
            f"report: probes {done_probes}/{len(runs)} done; {encoders if args.encoder else ''}counterfactual on the "
            f"best seed of {' / '.join(args.cf_variants)} {'done' if cf else 'to do'}; summary.md"
        )
    return lines


def _count_lines(path: Path) -> int:
    from torchrl_dali.evaluation.statistics.table_files import open_table, resolve_table

    if not resolve_table(path).is_file():
        return 0
    with open_table(path) as f:
        return sum(1 for line in f if line.strip())


def main(argv=None) -> int:
    args = parse_args(argv)
    try:
        for name in ("episodes", "jobs", "budget_interval"):
            if getattr(args, name) < 1:
                raise ValueError(f"--{name.replace('_', '-')} must be a positive integer, got {getattr(args, name)}")
        if args.budget_minutes <= 0:
            raise ValueError(f"--budget-minutes must be positive, got {args.budget_minutes}")
        known = (*STUDY_VARIANTS, "crssm-d", "dali-d", "dali-d-x", *CONTROLS)
        unknown = [v for v in args.variants if v not in known]
        if unknown:
            raise ValueError(f"unknown variants {unknown}: the study knows {', '.join(known)}")
        stray = [v for v in args.cf_variants if v not in args.variants]
        if stray and args.cf_variants != [HEADLINE]:  # the default only does nothing without its variant
            raise ValueError(f"--cf-variants {stray} are not among --variants {args.variants}")
        lines = plan(args)
    except ValueError as error:
        return fail(error)
    print("\n".join(lines), flush=True)
    if args.dry_run:
        return 0
    try:
        if "budget" in args.phases:
            started = time.time()
            budget = run_budget(args)
            log_phase(args.out, "budget", started, reached_at=budget.get("reached_at"), steps=budget.get("steps"))
            reached, last = budget.get("reached_at"), budget["curve"][-1] if budget["curve"] else None
            outcome = f"did not reach {args.target:g} (last: {last}): consider --task walker-walk"
            print(f"budget: random {budget['random_return']:.1f}; " + (
                f"reached {args.target:g} at {reached} env steps" if reached else outcome))  # fmt: skip
        if not {"train", "evaluate", "report"} & set(args.phases):
            return 0
        steps = train_steps(args)
        runs = planned_runs(args, steps)
        if "train" in args.phases:
            started = time.time()
            if "evaluate" in args.phases:  # each run evaluated as soon as it is trained
                code = train_and_analyse(args, steps, runs)
                if code:
                    raise RuntimeError(f"the sweep failed with exit code {code}")
            else:
                for argv in sweeps(args, steps):
                    _call(sweep.main, argv, "the sweep")
            log_phase(args.out, "train", started, steps=steps, runs=[str(d) for _, _, d in runs])
        missing = [str(d) for _, _, d in runs if not sweep.finished(d)]
        if missing and ("evaluate" in args.phases or "report" in args.phases):
            raise ValueError(f"runs not finished yet (run --phases train): {missing}")
        if "evaluate" in args.phases:
            from torchrl_dali.cli import evaluate

            started = time.time()
            _call(evaluate.main, evaluate_argv(args, runs), "the evaluation")
            contexts = args.eval_contexts or "evaluation"
            log_phase(args.out, "evaluate", started, episodes=args.episodes, contexts=contexts)
        if "report" in args.phases:
            started = time.time()
            files = run_report(args, runs)
            log_phase(args.out, "report", started)
            print("\n".join(f"wrote {path}" for path in files))
    except (ValueError, RuntimeError) as error:
        return fail(error)
    except KeyboardInterrupt:
        print("interrupted: rerun the same command to continue", file=sys.stderr)
        return 130
    return 0


if __name__ == "__main__":
    sys.exit(main())
