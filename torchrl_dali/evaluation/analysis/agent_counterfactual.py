"""The counterfactual analysis (paper §5.3, Appendix E) of a trained checkpoint: start states from its
evaluation episodes, imagination by its world model, the classifier protocol and the figures."""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from pathlib import Path

import torch
from torch import Tensor

from torchrl_dali._constants import ACTIONS
from torchrl_dali.evaluation.analysis.counterfactual import (
    CounterfactualProtocol,
    CounterfactualReport,
    counterfactual_signs,
    imagine_pair,
    perturbation_scales,
    plot_auc,
    plot_frame_strip,
    plot_trajectories,
    rank_dimensions,
    world_model_imagination,
)

__all__ = [
    "STATE_VARIABLES",
    "CounterfactualAnalysis",
    "CounterfactualStarts",
    "counterfactual_starts",
    "analyse_counterfactuals",
]

#: Featurized observation indices worth plotting, per task (dm_control's observation order).
STATE_VARIABLES: dict[str, dict[str, int]] = {
    "ball_in_cup-catch": {"ball z": 3, "ball z velocity": 7},  # position (cup x, z, ball x, z), velocity
    "walker-walk": {"torso height": 14, "torso x velocity": 15},  # orientations (14), height, velocity (9)
    "quadruped-walk": {"observation 0": 0, "observation 1": 1},
}


@dataclass
class CounterfactualStarts:
    """Start states: ``start`` (``{"belief": [N, deter], obs_key: [N, *obs]}``), ``context`` ``[N, d]``."""

    start: dict[str, Tensor]
    context: Tensor
    episode: Tensor
    step: Tensor


def counterfactual_starts(
    rollouts, obs_key: str, *, first_step: int | None = None, stride: int = 10, recorded_actions: int = 0
):
    """Start states every ``stride`` steps from ``first_step`` (default: the window's ``K - 1``) of every episode.

    Each start state carries its ``ĉ_t`` as ``start["context"]`` and, with ``recorded_actions = n > 0``, the
    episode's next ``n`` actions as ``start["action"]`` ``[N, n, a]`` (only steps with ``n`` actions after them).
    """
    if rollouts.context_embedding is None:
        raise ValueError(f"variant {rollouts.variant!r} has no context embedding to perturb")
    if rollouts.observation is None:
        raise ValueError("the rollouts kept no observations: collect them with keep_observations=True")
    if stride < 1:
        raise ValueError(f"stride must be >= 1, got {stride}")
    if recorded_actions < 0:
        raise ValueError(f"recorded_actions must be >= 0, got {recorded_actions}")
    if recorded_actions and rollouts.action is None:
        raise ValueError("the rollouts kept no actions: collect them with keep_observations=True")
    first = (rollouts.window - 1 if rollouts.window else 0) if first_step is None else first_step
    first = min(first, rollouts.num_steps - 1)
    steps = torch.arange(first, max(first, rollouts.num_steps - recorded_actions), stride)
    if len(steps) == 0:
        raise ValueError(
            f"no start step: first_step={first} with episodes of {rollouts.num_steps} steps"
            + (f" and {recorded_actions} recorded actions after each start" if recorded_actions else "")
        )
    e = rollouts.num_episodes
    pick = (slice(None), steps)
    start = {
        "belief": rollouts.belief[pick].reshape(-1, rollouts.belief.shape[-1]),
        obs_key: rollouts.observation[pick].reshape(-1, *rollouts.observation.shape[2:]),
    }
    if recorded_actions:
        following = steps[:, None] + torch.arange(recorded_actions)  # [S, n]
        start["action"] = rollouts.action[:, following].reshape(-1, recorded_actions, rollouts.action.shape[-1])
    context = rollouts.context_embedding[pick].reshape(-1, rollouts.context_embedding.shape[-1])
    start["context"] = context
    return CounterfactualStarts(start, context, torch.arange(e).repeat_interleave(len(steps)), steps.repeat(e))


@dataclass
class CounterfactualAnalysis:
    """The classifier report, the start states and the written figures."""

    report: CounterfactualReport
    starts: CounterfactualStarts
    files: dict[str, Path] = field(default_factory=dict)


def _downsample(frames: Tensor) -> Tensor:
    """Pixel trajectories ``[N, H, C, h, w]`` -> 16 x 16 frames (a small classifier input)."""
    n, h = frames.shape[:2]
    flat = frames.reshape(n * h, *frames.shape[2:]).float()
    small = torch.nn.functional.adaptive_avg_pool2d(flat, 16)
    return small.reshape(n, h, -1)


def analyse_counterfactuals(
    run,
    rollouts,
    out_dir: str | os.PathLike | None = None,
    *,
    horizon: int = 64,
    actions: str = "zero",
    multiples=(1.0,),
    sign: str = "constant",
    decoder_context: str = "shifted",
    first_step: int | None = None,
    stride: int = 10,
    folds: int = 5,
    bootstrap: int = 500,
    permutations: int = 1000,
    top: int = 3,
    seed: int = 0,
    classifier=None,
    variables: dict[str, int] | None = None,
) -> CounterfactualAnalysis:
    """Counterfactual imagination and classification for every dimension of ``ĉ``, with its tables and figures.

    Args:
        run, rollouts: the :class:`~torchrl_dali.evaluation.rollouts.runs.LoadedRun` and its evaluation rollouts.
        out_dir: where ``counterfactual.csv``, ``counterfactual_tests.csv`` and the figures go (``None``: nothing).
        horizon: imagined steps ``H`` (paper: 64).
        actions: ``"zero"`` (the paper's Ball-in-Cup), ``"policy"`` (the actor's, Walker) or ``"recorded"``.
        multiples, sign, folds, bootstrap, permutations, top, seed, classifier: ``rank_dimensions``'s.
        decoder_context: see :func:`~torchrl_dali.evaluation.analysis.counterfactual.world_model_imagination`.
        first_step, stride: start states (:func:`counterfactual_starts`).
        variables: ``{name: observation index}`` to plot (default :data:`STATE_VARIABLES` of the task).

    Examples:
        >>> from torchrl_dali.envs import ContextSet
        >>> from torchrl_dali.evaluation import analyse_counterfactuals, load_run
        >>> from torchrl_dali.evaluation.rollouts.agent_rollouts import collect_agent_rollouts
        >>> from torchrl_dali.testing import trained_run
        >>> run = load_run(trained_run())
        >>> rollouts = collect_agent_rollouts(run, ContextSet("ball_in_cup-catch", [{}, {"gravity": 2.45}]))
        >>> analysis = analyse_counterfactuals(run, rollouts, horizon=4, stride=5, folds=2, bootstrap=20,
        ...                                    permutations=20, top=2)  # small: the paper's H is 64
        >>> analysis.report.table.columns.tolist()
        ['multiple', 'sign', 'dim', 'delta', 'auc', 'ci_low', 'ci_high', 'rank']
        >>> sorted(analysis.report.ranking())  # every dimension of ĉ, most distinguishable first
        [0, 1, 2, 3, 4, 5, 6, 7]
    """
    if actions not in ACTIONS:
        raise ValueError(f"actions must be one of {list(ACTIONS)}, got {actions!r}")
    agent = run.agent
    wm = agent.world_model
    recorded = horizon - 1 if actions == "recorded" else 0
    starts = counterfactual_starts(
        rollouts, wm.obs_key, first_step=first_step, stride=stride, recorded_actions=recorded
    )
    if len(starts.context) < 2 * folds:
        raise ValueError(
            f"{len(starts.context)} start states are too few for {folds}-fold cross-validation: collect more "
            f"episodes or lower stride"
        )
    actor, replay = (agent.actor if actions == "policy" else None), actions == "recorded"
    imagine = world_model_imagination(
        wm, horizon=horizon, actor=actor, recorded_actions=replay, seed=seed, decoder_context=decoder_context
    )
    protocol = CounterfactualProtocol(imagine, starts.start, starts.context)
    kwargs = dict(folds=folds, bootstrap=bootstrap, permutations=permutations, top=top, seed=seed, sign=sign)
    featurize = _downsample if wm.pixels else None
    report = rank_dimensions(protocol, multiples=tuple(multiples), classifier=classifier, featurize=featurize, **kwargs)
    files: dict[str, Path] = {}
    if out_dir is not None:
        out = Path(out_dir)
        figures = out / "figures"
        figures.mkdir(parents=True, exist_ok=True)
        report.table.to_csv(out / "counterfactual.csv", index=False)
        report.tests.to_csv(out / "counterfactual_tests.csv", index=False)
        files["table"], files["tests"] = out / "counterfactual.csv", out / "counterfactual_tests.csv"
        for m in multiples:
            files[f"auc_{m:g}"] = plot_auc(report, figures / f"counterfactual_auc_{m:g}.png", multiple=m)
        best = report.ranking()[0]
        delta = float(perturbation_scales(starts.context, multiples[0])[best])
        signs = counterfactual_signs(horizon, best, seed) if sign == "random" else None  # (rank_dimensions' signs)
        original, counterfactual = imagine_pair(protocol, best, delta, signs=signs)
        sample = int((counterfactual - original).flatten(1).abs().sum(1).argmax())  # the most affected start
        shift = "±" if sign == "random" else "+"
        title = f"ĉ{best} {shift} {multiples[0]:g} σ ({run.label}, start {sample})"
        if wm.pixels:
            files["frames"] = plot_frame_strip(
                original[sample], counterfactual[sample], figures / "counterfactual_frames.png", every=5, title=title
            )
        else:
            chosen = variables or STATE_VARIABLES.get(rollouts.task, {"observation 0": 0})
            chosen = {k: v for k, v in chosen.items() if v < original.shape[-1]}
            files["trajectories"] = plot_trajectories(
                original[sample],
                counterfactual[sample],
                figures / "counterfactual_trajectories.png",
                variables=list(chosen.values()),
                names=list(chosen),
                title=title,
            )
    return CounterfactualAnalysis(report, starts, files)
