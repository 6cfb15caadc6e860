"""Analyses of one trained run: the encoder instrument, the identifiability probe and the counterfactual analysis.

    torchrl-dali analyse encoder runs/a --out analyses/a             # trained vs initial encoder, random-action data
    torchrl-dali analyse probe runs/a --out analyses/a               # fit on 20 training contexts, 84 grid
    torchrl-dali analyse probe runs/a --out analyses/a --quick --windows 1 4 16 64
    torchrl-dali analyse counterfactual runs/a --out analyses/a --horizon 64 --multiples 1 2
    torchrl-dali analyse counterfactual runs/walker --out analyses/w --actions policy

``encoder`` measures whether the run's context encoder learnt the context: its trained and initial
weights on the fixed random-action dataset of :mod:`torchrl_dali.evaluation.analysis.encoder_instrument` (probe R², the
forward model's context-swap ratio, ĉ's spread); writes OUT/encoder.csv and OUT/encoder.json (the headline figures).

``probe`` runs the trained acting policy along evaluation episodes, keeps ``ĉ_t`` (DALI) and the
recurrent state ``h_t`` (every variant), fits ridge probes to the ground-truth context on
the run's training contexts (``--fit-contexts``), scores them on the grid's and writes
OUT/probe.csv (R² per feature, window K, split, level and factor), OUT/probe_by_step.csv and
OUT/figures/probe.png. ``--initial-encoder`` adds the feature ``c_hat_initial``: ĉ re-encoded from
the same windows by the run's encoder with its weights reset to their initial values and the run's
token statistics (what random features of the window carry; the baseline for a claim that the
trained encoder identifies the context).

``counterfactual`` takes real start states from episodes in the task's default context (``--contexts``
to change it; the paper's "fixed observation from a test episode", and the authors' code collects
them in the default context only), by default enough episodes for the paper's N = 2,500 start
states, imagines H steps under ``ĉ``
and ``ĉ + Δ e_j`` with the run's world model, classifies original vs counterfactual per
dimension (5-fold CV AUC, bootstrap CIs, permutation tests) and writes OUT/counterfactual.csv,
OUT/counterfactual_tests.csv and OUT/figures/counterfactual_*.png.

Each finished analysis appends a line to OUT/provenance.jsonl: its command line, the run's
checkpoint and weights digest, and the code and machine it ran on (:mod:`torchrl_dali.provenance`).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import sys
import time
from pathlib import Path
from typing import TYPE_CHECKING

from torchrl_dali._constants import ACTIONS, DECODER_CONTEXTS, REGIMES, SIGNS
from torchrl_dali._optional import require_extra
from torchrl_dali.cli._args import at_least, fail, fraction, max_episode_steps, threads
from torchrl_dali.provenance import append_provenance
from torchrl_dali.threads import set_threads

if TYPE_CHECKING:
    from torchrl_dali.envs.contexts import ContextSet

# torch, torchrl and the analyses load in the functions that use them: --help and bad arguments answer at once.


def _about(analysis: str) -> str:
    """The module docstring's paragraph on ``analysis`` (the description of its ``--help``)."""
    paragraph = next(p for p in __doc__.split("\n\n") if p.startswith(f"``{analysis}``"))
    return " ".join(paragraph.replace("``", "").split())


def parse_args(argv=None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(prog="torchrl-dali analyse", description=__doc__.split("\n\n")[0])
    sub = parser.add_subparsers(dest="analysis", required=True)
    common = argparse.ArgumentParser(add_help=False)
    add = common.add_argument
    add("run", help="run directory or checkpoint file")
    add("--out", required=True, help="output folder")
    add("--task", default=None, help="refuse a run of another task")
    add("--modality", default=None, choices=["featurized", "pixels"], help="refuse another modality")
    contexts = "evaluation, quick, a set name or a .json / .csv grid (default: probe the 84-context grid, "
    add("--contexts", default=None, help=contexts + "counterfactual the task's default context)")
    quick = "CPU preset: probe 4 contexts per regime; counterfactual every 50th step, 120 start states, 100 resamples"
    add("--quick", action="store_true", help=quick)
    episodes = "episodes per context (default: probe 1; counterfactual enough for 2,500 start states, --quick 120)"
    add("--episodes", type=at_least(1), default=None, help=episodes)
    add("--max-episode-steps", default="run", type=max_episode_steps, help="'run' (default), 'full' or agent steps")
    add("--seed", type=int, default=0)
    add("--threads", type=threads, default=None, help="torch threads of this process (default 1)")
    probe = sub.add_parser("probe", parents=[common], help="ridge probes of ĉ_t and h_t", description=_about("probe"))
    add = probe.add_argument
    add("--windows", type=at_least(1), nargs="+", default=None, help="K' to re-encode ĉ with")
    fit = "fit the probes on this many of the run's training contexts and evaluate on every grid context "
    fit += "(default 20, --quick 4; 0: fit on a split of the grid's Interpolate contexts, see --holdout)"
    add("--fit-contexts", type=at_least(0), default=None, help=fit)
    add("--holdout", type=fraction, default=0.3, help="held-out fraction of Interpolate contexts, in (0, 1)")
    initial = "also probe c_hat_initial: ĉ from the run's encoder with its initial weights, same windows (DALI)"
    add("--initial-encoder", action="store_true", help=initial)
    about = "counterfactual imagination, classifier AUCs"
    cf = sub.add_parser("counterfactual", parents=[common], help=about, description=_about("counterfactual"))
    add = cf.add_argument
    add("--horizon", type=at_least(1), default=64, help="imagined steps H (default 64)")
    actions = "imagined actions: zeros, the trained actor's, or the episode's recorded ones (the authors' code)"
    add("--actions", default="zero", choices=list(ACTIONS), help=actions)
    add("--multiples", type=float, nargs="+", default=[1.0], help="Δ in units of σ(ĉ_j)")
    sign = "constant: ĉ_j + Δ (the paper); random: ĉ_j ± Δ with a random sign per imagined step (the authors' code)"
    add("--sign", default="constant", choices=list(SIGNS), help=sign)
    decoder = "what a deep model's decoder reads: the shifted ĉ (the paper) or the start state's own ĉ, so that the "
    decoder += "shift acts through the imagined dynamics only (shallow models: the same)"
    add("--decoder-context", default="shifted", choices=list(DECODER_CONTEXTS), help=decoder)
    add("--stride", type=at_least(1), default=None, help="steps between start states of an episode (10; --quick 50)")
    add("--first-step", type=at_least(0), default=None, help="first start step (default K - 1)")
    add("--folds", type=at_least(2), default=5, help="cross-validation folds (default 5)")
    add("--bootstrap", type=at_least(1), default=None, help="bootstrap resamples of the AUC (500; --quick 100)")
    add("--permutations", type=at_least(1), default=None, help="permutation-test iterations (1000; --quick 100)")
    about = "the encoder instrument: trained vs initial weights on fixed random-action episodes"
    description = "Has the run's context encoder learnt the context? Its trained and initial weights on fixed "
    encoder = sub.add_parser("encoder", help=about, description=description + "random-action episodes.")
    add = encoder.add_argument
    add("run", help="run directory or checkpoint file (a featurized DALI run)")
    add("--out", required=True, help="output folder")
    add("--task", default=None, help="refuse a run of another task")
    add("--fit-contexts", type=at_least(4), default=40, help="training-range contexts the probe is fit on (40)")
    add("--episodes", type=at_least(1), default=2, help="episodes per held-out grid context (2)")
    add("--seed", type=int, default=0, help="seed of the dataset's actions (0)")
    steps = "steps of the dataset's episodes (default: the run's training episode length)"
    add("--episode-steps", type=at_least(1), default=None, help=steps)
    add("--cache", default=None, help="dataset cache folder (default $TORCHRL_DALI_CACHE or ~/.cache/torchrl_dali)")
    add("--threads", type=threads, default=None, help="torch threads of this process (default 1)")
    return parser.parse_args(argv)


def _or(value, default):
    return default if value is None else value


#: Start states the counterfactual takes by default (Appendix C: N = 2,500 trajectory pairs; --quick: 120).
CF_STARTS, CF_STARTS_QUICK = 2500, 120


def check_run(run, args) -> None:
    """The checks that need the loaded run, before any episode: a context to perturb, windows up to the trained K."""
    policy = run.agent.policy
    if args.analysis == "counterfactual" and policy.context is None:
        raise ValueError(
            f"the counterfactual analysis perturbs the context embedding, and variant {run.variant!r} has none: "
            "run it on a DALI or cRSSM variant"
        )
    if args.analysis == "probe" and getattr(args, "initial_encoder", False) and not policy.inferred:
        raise ValueError(
            f"--initial-encoder probes ĉ from the run's context encoder at its initial weights, and variant "
            f"{run.variant!r} has no context encoder: run it on a DALI variant"
        )
    if args.analysis == "probe" and args.windows and policy.inferred:
        bad = [k for k in args.windows if k > policy.context.window]
        if bad:
            raise ValueError(f"--windows {bad} exceed the trained window K = {policy.context.window}; allowed: 1 to K")


def planned_starts(run, args, stride: int) -> tuple[int, int, int]:
    """Start states per episode the counterfactual will take, its first start step and the episode length (the
    rule of ``counterfactual_starts``, known before any episode)."""
    config, policy = run.config, run.agent.policy
    limit = config.max_episode_steps if args.max_episode_steps == "run" else args.max_episode_steps
    steps = dataclasses.replace(config, max_episode_steps=limit).episode_length
    window = policy.context.window if policy.inferred else None
    first = (window - 1 if window else 0) if args.first_step is None else args.first_step
    first = min(first, steps - 1)
    recorded = args.horizon - 1 if args.actions == "recorded" else 0  # each start needs H - 1 actions after it
    return len(range(first, steps - recorded, stride)), first, steps


def plan(run, args) -> tuple[ContextSet, int, int | None]:
    """The contexts, episodes per context and (counterfactual) start-state stride the analysis will run: for the
    probe the grid (``--quick``: 4 per regime), one episode each; for the counterfactual the default context,
    enough episodes for :data:`CF_STARTS` start states, one every 10 steps (``--quick``: 120, every 50).
    ``ValueError``: too few start states for the folds."""
    from torchrl_dali.evaluation.rollouts.grid_evaluation import load_contexts
    from torchrl_dali.evaluation.rollouts.zero_shot import select_contexts

    counterfactual = args.analysis == "counterfactual"
    if args.contexts is not None:
        contexts = load_contexts(run.task, args.contexts)
    elif counterfactual:
        contexts = load_contexts(run.task, "default")
    elif args.quick:
        contexts = select_contexts(run.task, 4, REGIMES)
    else:
        contexts = load_contexts(run.task, None)  # the evaluation grid
    if not counterfactual:
        return contexts, _or(args.episodes, 1), None
    stride = _or(args.stride, 50 if args.quick else 10)
    per_episode, first, steps = planned_starts(run, args, stride)
    if per_episode == 0:  # (only with recorded actions: a start needs H - 1 steps after it)
        raise ValueError(
            f"no start state fits in an episode of {steps} steps from step {first} with the {args.horizon - 1} "
            f"recorded actions after it that --actions recorded --horizon {args.horizon} needs: lower --horizon "
            f"or --first-step"
        )
    wanted = CF_STARTS_QUICK if args.quick else CF_STARTS
    episodes = _or(args.episodes, math.ceil(wanted / (per_episode * len(contexts))))
    starts = per_episode * len(contexts) * episodes
    if starts < 2 * args.folds:
        raise ValueError(
            f"{starts} start states ({len(contexts)} contexts x {episodes} episodes x {per_episode}: "
            f"every {stride} steps from step {first} of {steps}) are too few for {args.folds}-fold "
            f"cross-validation (at least {2 * args.folds}): raise --episodes, or lower --stride or --folds"
        )
    return contexts, episodes, stride


#: Printed under the probe table.
R2_NOTE = """\
R² 1: the probe recovers the context exactly; 0: no better than a constant (the mean of the contexts
scored); below 0: worse than that constant. An untrained or briefly trained agent (test or cpu preset)
carries little context in ĉ and h: its R² on held-out and Extrapolate contexts is often far below 0
(down to about -100), which is what such an agent should show, not a bug."""

#: Seeding index of the training contexts the probe is fit on (apart from the grid's indices).
FIT_SEED_OFFSET = 100_000


def training_contexts(run, args) -> list[dict[str, float]]:
    """The first ``--fit-contexts`` contexts of the run's training set (none for ``0`` or a one-context set)."""
    from torchrl_dali.envs.contexts import ContextSet

    count = args.fit_contexts if args.fit_contexts is not None else (4 if args.quick else 20)  # (>= 0: argparse)
    config = run.config
    train = ContextSet.from_name(run.task, config.contexts, seed=config.context_seed)
    if count == 0 or len(train) < 2:
        if count:
            print(f"the run's training set {config.contexts!r} has one context: fitting on the grid instead")
        return []
    return list(train[:count])


def main(argv=None) -> int:
    args = parse_args(argv)
    if args.analysis == "encoder":
        return encoder_main(args)
    try:
        require_extra("eval")  # the tables, reports and classifiers: fail now, not after the episodes
    except ImportError as error:
        return fail(error)
    from torchrl_dali.envs.contexts import ContextSet
    from torchrl_dali.evaluation.analysis.agent_counterfactual import analyse_counterfactuals
    from torchrl_dali.evaluation.analysis.identifiability import plot_agent_probe, probe_agent
    from torchrl_dali.evaluation.rollouts.agent_rollouts import collect_agent_rollouts
    from torchrl_dali.evaluation.rollouts.grid_evaluation import context_indices_of
    from torchrl_dali.evaluation.rollouts.runs import RunLoadError, initial_context_encoder, load_run, weights_digest

    set_threads(args.threads)
    out = Path(args.out)
    start = time.monotonic()
    try:
        run = load_run(args.run, task=args.task, modality=args.modality)
        check_run(run, args)
        initial = initial_context_encoder(run) if args.analysis == "probe" and args.initial_encoder else None
        contexts, episodes, stride = plan(run, args)
        indices = list(context_indices_of(run.task, contexts))
        fit_contexts = training_contexts(run, args) if args.analysis == "probe" else []
        if fit_contexts:
            contexts = ContextSet(run.task, [*fit_contexts, *contexts])
            indices = [FIT_SEED_OFFSET + i for i in range(len(fit_contexts))] + indices
        rollouts = collect_agent_rollouts(run, contexts, episodes=episodes, max_episode_steps=args.max_episode_steps,
                                          seed=args.seed, keep_observations=args.analysis == "counterfactual",
                                          context_indices=indices)  # fmt: skip
        print(
            f"{run.label} ({run.task}, {run.modality}): {rollouts.num_episodes} episodes of {rollouts.num_steps} "
            f"steps in {time.monotonic() - start:.0f} s",
            flush=True,
        )
        out.mkdir(parents=True, exist_ok=True)
        if args.analysis == "probe":
            fit = [i >= FIT_SEED_OFFSET for i in rollouts.context_index] if fit_contexts else None
            report = probe_agent(rollouts, windows=args.windows, holdout=args.holdout, seed=args.seed,
                                 fit_episodes=fit, initial_encoder=initial)  # fmt: skip
            where = f"{len(fit_contexts)} training contexts" if fit_contexts else "a split of the Interpolate contexts"
            print(f"probes fit on {where}")
            report.scores.to_csv(out / "probe.csv", index=False)
            report.by_step.to_csv(out / "probe_by_step.csv", index=False)
            figure = plot_agent_probe(report, out / "figures" / "probe.png", title=f"{run.label}, {run.task}")
            s = report.scores
            table = s[(s["level"] == "episode") & (s["split"] != "fit")]
            table = table.pivot_table(index=["feature", "window", "split"], columns="factor", values="r2")
            print("R² of the ridge probe (per episode, held-out contexts):")
            print(table.round(3).to_string())
            print(R2_NOTE)
            print(f"wrote {out / 'probe.csv'}, {out / 'probe_by_step.csv'}, {figure}")
        else:
            resamples = dict(bootstrap=_or(args.bootstrap, 100 if args.quick else 500),
                             permutations=_or(args.permutations, 100 if args.quick else 1000))  # fmt: skip
            analysis = analyse_counterfactuals(run, rollouts, out, horizon=args.horizon, actions=args.actions,
                                               multiples=tuple(args.multiples), sign=args.sign,
                                               decoder_context=args.decoder_context, first_step=args.first_step,
                                               stride=stride, folds=args.folds, seed=args.seed,
                                               **resamples)  # fmt: skip
            print(
                f"{len(analysis.starts.context)} start states, horizon {args.horizon}, actions {args.actions}, "
                f"sign {args.sign}, decoder context {args.decoder_context}"
            )
            print(analysis.report.table.round(3).to_string(index=False))
            print("\n".join(f"wrote {path}" for path in analysis.files.values()))
        argv = list(sys.argv[1:] if argv is None else argv)
        append_provenance(out, "analyse", argv=argv, run=str(run.state_path), weights=weights_digest(run.agent))
    except (RunLoadError, ValueError, KeyError) as error:
        return fail(error.args[0] if error.args else error)
    print(f"done in {time.monotonic() - start:.0f} s")
    return 0


#: The encoder instrument's figures printed and kept in encoder.json (Interpolate and Extrapolate each).
ENCODER_HEADLINE = ("r2_episode", "swap_ratio", "zero_ratio", "spread_between_within")


def encoder_summary(rows: list[dict]) -> dict:
    """``{weights: {split: {metric[/factor]: value}}}`` of the headline figures."""
    out: dict = {}
    for row in rows:
        if row["metric"] not in ENCODER_HEADLINE:
            continue
        name = row["metric"] + (f"/{row['factor']}" if row["factor"] else "")
        out.setdefault(row["weights"], {}).setdefault(row["split"], {})[name] = row["value"]
    return out


def encoder_table(rows: list[dict]) -> str:
    """The headline figures, trained next to initial, one line per split and figure."""
    figures = encoder_summary(rows)
    lines = [f"{'split':<12} {'figure':<32} {'trained':>9} {'initial':>9}"]
    for split, values in figures.get("trained", {}).items():
        for name, value in values.items():
            initial = figures.get("initial", {}).get(split, {}).get(name, float("nan"))
            lines.append(f"{split:<12} {name:<32} {value:>9.3f} {initial:>9.3f}")
    return "\n".join(lines)


ENCODER_NOTE = """\
r2_episode: per-episode ridge R² of the probe ĉ -> context, fit on training-range contexts (0: a constant guess).
swap_ratio: L_FD with another context's mean ĉ / with the episode's own (1.0: the forward model ignores the context).
spread_between_within: ĉ's std between episodes / within them (above 1: ĉ follows the context more than the state).
initial: the same run's encoder and forward model at their initial weights, same token and delta statistics."""


def encoder_main(args) -> int:
    """``torchrl-dali analyse encoder``: the run's context group, trained and initial, on the fixed dataset."""
    from torchrl_dali.evaluation.analysis.encoder_instrument import EncoderDataSpec, analyse_encoder, encoder_dataset
    from torchrl_dali.evaluation.rollouts.runs import RunLoadError, load_run, weights_digest

    set_threads(args.threads)
    start = time.monotonic()
    out = Path(args.out)
    try:
        run = load_run(args.run, task=args.task)
        fields = {"fit_contexts": args.fit_contexts, "heldout_episodes": args.episodes, "seed": args.seed}
        if args.episode_steps is not None:
            fields["max_steps"] = args.episode_steps
        spec = EncoderDataSpec.of_run(run.config, **fields)
        data = None
        if run.agent.forward_model is not None and run.modality == "featurized":  # else analyse_encoder says why
            data = encoder_dataset(spec, cache_dir=args.cache)
        rows = analyse_encoder(run, data, spec=spec)
    except (RunLoadError, ValueError, KeyError) as error:
        return fail(error.args[0] if error.args else error)
    out.mkdir(parents=True, exist_ok=True)
    with open(out / "encoder.csv", "w") as f:
        f.write("weights,split,metric,factor,value\n")
        for row in rows:
            f.write(f"{row['weights']},{row['split']},{row['metric']},{row['factor']},{row['value']!r}\n")
    figures = {"run": str(run.path), "env_steps": run.env_steps, "dataset": spec.key(), **encoder_summary(rows)}
    (out / "encoder.json").write_text(json.dumps(figures, indent=2) + "\n")
    print(f"{run.label} ({run.task}) at {run.env_steps} env steps; dataset {spec.key()}")
    print(encoder_table(rows))
    print(ENCODER_NOTE)
    argv = list(sys.argv[1:])
    append_provenance(out, "analyse", argv=argv, run=str(run.state_path), weights=weights_digest(run.agent))
    print(f"wrote {out / 'encoder.csv'}, {out / 'encoder.json'} in {time.monotonic() - start:.0f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
