"""Analyses of one trained run: the encoder instrument, the identifiability probe and the counterfactual analysis.

    torchrl-dali analyse encoder runs/a --out analyses/a             # trained vs initial encoder, random-action data
    torchrl-dali analyse probe runs/a --out analyses/a               # fit on 20 training contexts, 84 grid
    torchrl-dali analyse probe runs/a --out analyses/a --quick --windows 1 4 16 64
    torchrl-dali analyse counterfactual runs/a --out analyses/a --horizon 64 --multiples 1 2
    torchrl-dali analyse counterfactual runs/walker --out analyses/w --actions policy

``encoder`` measures whether the run's context encoder learnt the context: its trained and initial
weights on a fixed dataset of random-action episodes (probe R², the forward model's context-swap
ratio, ĉ's spread; :mod:`torchrl_dali.cli.analyse_encoder`).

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
import math
import sys
import time
from pathlib import Path
from typing import TYPE_CHECKING

from torchrl_dali._constants import ACTIONS, DECODER_CONTEXTS, REGIMES, SIGNS
from torchrl_dali._optional import require_extra
from torchrl_dali.cli import analyse_encoder
from torchrl_dali.cli._args import at_least, fraction, max_episode_steps, threads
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
    common.add_argument("run", help="run directory or checkpoint file")
    common.add_argument("--out", required=True, help="output folder")
    common.add_argument("--task", default=None, help="refuse a run of another task")
    common.add_argument("--modality", default=None, choices=["featurized", "pixels"], help="refuse another modality")
    common.add_argument(
        "--contexts",
        default=None,
        help="evaluation, quick, a set name or a .json / .csv grid (default: probe the 84-context grid, "
        "counterfactual the task's default context)",
    )
    common.add_argument(
        "--quick",
        action="store_true",
        help="CPU preset: probe 4 contexts per regime; counterfactual every 50th step, 120 start states, 100 resamples",
    )
    common.add_argument(
        "--episodes",
        type=at_least(1),
        default=None,
        help="episodes per context (default: probe 1; counterfactual enough for 2,500 start states, --quick 120)",
    )
    common.add_argument(
        "--max-episode-steps", default="run", type=max_episode_steps, help="'run' (default), 'full' or agent steps"
    )
    common.add_argument("--seed", type=int, default=0)
    common.add_argument("--threads", type=threads, default=None, help="torch threads of this process (default 1)")
    probe = sub.add_parser("probe", parents=[common], help="ridge probes of ĉ_t and h_t", description=_about("probe"))
    probe.add_argument("--windows", type=at_least(1), nargs="+", default=None, help="K' to re-encode ĉ with")
    probe.add_argument(
        "--fit-contexts",
        type=at_least(0),
        default=None,
        help="fit the probes on this many of the run's training contexts and evaluate on every grid context "
        "(default 20, --quick 4; 0: fit on a split of the grid's Interpolate contexts, see --holdout)",
    )
    probe.add_argument(
        "--holdout", type=fraction, default=0.3, help="held-out fraction of Interpolate contexts, in (0, 1)"
    )
    probe.add_argument(
        "--initial-encoder",
        action="store_true",
        help="also probe c_hat_initial: ĉ from the run's encoder with its initial weights, same windows (DALI)",
    )
    cf = sub.add_parser(
        "counterfactual",
        parents=[common],
        help="counterfactual imagination, classifier AUCs",
        description=_about("counterfactual"),
    )
    cf.add_argument("--horizon", type=at_least(1), default=64, help="imagined steps H (default 64)")
    cf.add_argument(
        "--actions",
        default="zero",
        choices=list(ACTIONS),
        help="imagined actions: zeros, the trained actor's, or the episode's recorded ones (the authors' code)",
    )
    cf.add_argument("--multiples", type=float, nargs="+", default=[1.0], help="Δ in units of σ(ĉ_j)")
    cf.add_argument(
        "--sign",
        default="constant",
        choices=list(SIGNS),
        help="constant: ĉ_j + Δ (the paper); random: ĉ_j ± Δ with a random sign per imagined step (the authors' code)",
    )
    cf.add_argument(
        "--decoder-context",
        default="shifted",
        choices=list(DECODER_CONTEXTS),
        help="what a deep model's decoder reads: the shifted ĉ (the paper) or the start state's own ĉ, so that the "
        "shift acts through the imagined dynamics only (shallow models: the same)",
    )
    cf.add_argument(
        "--stride", type=at_least(1), default=None, help="steps between start states of an episode (10; --quick 50)"
    )
    cf.add_argument("--first-step", type=at_least(0), default=None, help="first start step (default K - 1)")
    cf.add_argument("--folds", type=at_least(2), default=5, help="cross-validation folds (default 5)")
    cf.add_argument(
        "--bootstrap", type=at_least(1), default=None, help="bootstrap resamples of the AUC (500; --quick 100)"
    )
    cf.add_argument(
        "--permutations", type=at_least(1), default=None, help="permutation-test iterations (1000; --quick 100)"
    )
    analyse_encoder.add_parser(sub, at_least, threads)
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
    """Start states per episode the counterfactual will take, its first start step and the episode length.

    The rule of :func:`~torchrl_dali.evaluation.analysis.agent_counterfactual.counterfactual_starts`, known before
    any episode.
    """
    from torchrl_dali.envs.factory import DMC_CONTROL_STEPS

    config, policy = run.config, run.agent.policy
    limit = config.max_episode_steps if args.max_episode_steps == "run" else args.max_episode_steps
    steps = math.ceil(DMC_CONTROL_STEPS / config.action_repeat)
    steps = steps if limit is None else min(steps, limit)
    window = policy.context.window if policy.inferred else None
    first = (window - 1 if window else 0) if args.first_step is None else args.first_step
    first = min(first, steps - 1)
    recorded = args.horizon - 1 if args.actions == "recorded" else 0  # each start needs H - 1 actions after it
    return len(range(first, steps - recorded, stride)), first, steps


def plan(run, args) -> tuple[ContextSet, int, int | None]:
    """The contexts, episodes per context and (counterfactual) start-state stride the analysis will run.

    Probe: the 84-context grid (``--quick``: 4 per regime), one episode each. Counterfactual: the
    task's default context, enough episodes for :data:`CF_STARTS` start states (``--quick``:
    :data:`CF_STARTS_QUICK`), one every 10 steps (``--quick``: 50).

    Raises:
        ValueError: counterfactual start states too few for the cross-validation folds.
    """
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

    count = args.fit_contexts if args.fit_contexts is not None else (4 if args.quick else 20)
    if count < 0:
        raise ValueError(f"--fit-contexts must be >= 0, got {count}")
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
        return analyse_encoder.main(args)
    try:
        require_extra("eval")  # the tables, reports and classifiers: fail now, not after the episodes
    except ImportError as error:
        print(f"error: {error}", file=sys.stderr)
        return 2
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
        rollouts = collect_agent_rollouts(
            run,
            contexts,
            episodes=episodes,
            max_episode_steps=args.max_episode_steps,
            seed=args.seed,
            keep_observations=args.analysis == "counterfactual",
            context_indices=indices,
        )
        print(
            f"{run.label} ({run.task}, {run.modality}): {rollouts.num_episodes} episodes of {rollouts.num_steps} "
            f"steps in {time.monotonic() - start:.0f} s",
            flush=True,
        )
        out.mkdir(parents=True, exist_ok=True)
        if args.analysis == "probe":
            fit = [i >= FIT_SEED_OFFSET for i in rollouts.context_index] if fit_contexts else None
            report = probe_agent(
                rollouts,
                windows=args.windows,
                holdout=args.holdout,
                seed=args.seed,
                fit_episodes=fit,
                initial_encoder=initial,
            )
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
            analysis = analyse_counterfactuals(
                run,
                rollouts,
                out,
                horizon=args.horizon,
                actions=args.actions,
                multiples=tuple(args.multiples),
                sign=args.sign,
                decoder_context=args.decoder_context,
                first_step=args.first_step,
                stride=stride,
                folds=args.folds,
                bootstrap=_or(args.bootstrap, 100 if args.quick else 500),
                permutations=_or(args.permutations, 100 if args.quick else 1000),
                seed=args.seed,
            )
            print(
                f"{len(analysis.starts.context)} start states, horizon {args.horizon}, actions {args.actions}, "
                f"sign {args.sign}, decoder context {args.decoder_context}"
            )
            print(analysis.report.table.round(3).to_string(index=False))
            print("\n".join(f"wrote {path}" for path in analysis.files.values()))
        argv = list(sys.argv[1:] if argv is None else argv)
        append_provenance(out, "analyse", argv=argv, run=str(run.state_path), weights=weights_digest(run.agent))
    except (RunLoadError, ValueError, KeyError) as error:
        print(f"error: {error.args[0] if error.args else error}", file=sys.stderr)
        return 2
    print(f"done in {time.monotonic() - start:.0f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
