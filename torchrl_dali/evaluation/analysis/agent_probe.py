"""Context identifiability of a trained agent: ridge probes from ``ĉ_t`` and from ``h_t`` to the ground truth.

:func:`probe_agent` takes :class:`~torchrl_dali.evaluation.rollouts.agent_rollouts.AgentRollouts` (the
acting policy's per-step ``ĉ_t`` and ``h_t`` along evaluation episodes) and fits
:func:`~torchrl_dali.evaluation.analysis.identifiability.probe_context` on training-range
(Interpolate) contexts, once per feature: ``c_hat`` (re-encoded for each window ``K'`` asked,
the trained ``K`` included: R² against K) and ``belief`` (``h_t``, every variant, e.g.
Dreamer-DR). Both use the same held-out split of the Interpolate contexts (same ``seed``), so
their R² on held-out Interpolate and on Extrapolate / Mixed contexts compare directly
(Theorem 1: ``ĉ`` should carry more context information than ``h_t``). With ``initial_encoder``
a third feature, ``c_hat_initial``, re-encodes the same windows with the encoder before training:
what random features of the window already carry.

Results: :attr:`AgentProbeReport.scores` (``feature, window, split, level, factor, r2,
num_samples``), :attr:`AgentProbeReport.by_step` (R² per step bin) and one
:class:`~torchrl_dali.evaluation.analysis.identifiability.ProbeReport` per feature;
:func:`plot_agent_probe` draws ``ĉ`` vs ``h`` per split and factor, R² vs step and vs K.
"""

from __future__ import annotations

import dataclasses
import os
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from torchrl_dali._optional import require
from torchrl_dali.envs.contexts import REGIMES
from torchrl_dali.evaluation.analysis.identifiability import ProbeReport, probe_context

__all__ = ["AgentProbeReport", "default_windows", "probe_agent", "plot_agent_probe"]


@dataclass
class AgentProbeReport:
    """The probes of one agent: ``scores`` / ``by_step`` DataFrames (a ``feature`` column) and the reports."""

    scores: object
    by_step: object
    reports: dict[str, ProbeReport] = field(default_factory=dict)
    window: int | None = None

    def r2(self, feature: str, split: str, level: str = "window", factor: str = "mean", window=None) -> float:
        """One R² (``feature``: ``"c_hat"`` or ``"belief"``; ``window``: default the trained K)."""
        report = self.reports[feature]
        if window is None and feature == "c_hat":
            window = self.window
        if feature == "belief":
            window = 0
        return report.r2(split, level=level, factor=factor, window=window)


def default_windows(window: int) -> list[int]:
    """Powers of two below the trained ``K`` and ``K`` itself."""
    out = [k for k in (1, 2, 4, 8, 16, 32, 64, 128, 256) if k < window]
    return out + [window]


def probe_agent(
    rollouts,
    *,
    windows: Sequence[int] | None = None,
    holdout: float = 0.3,
    seed: int = 0,
    l2: float = 1e-3,
    step_bins: int | Sequence[int] | None = 8,
    fit_episodes: Sequence[bool] | None = None,
    initial_encoder=None,
) -> AgentProbeReport:
    """Ridge probes ``ĉ_t`` -> context (per window) and ``h_t`` -> context, fit on Interpolate contexts.

    Args:
        rollouts: :func:`~torchrl_dali.evaluation.rollouts.agent_rollouts.collect_agent_rollouts`'s output.
        windows: the ``K'`` to re-encode ``ĉ`` with (default :func:`default_windows`); ignored without ``ĉ``.
        holdout, seed, l2, step_bins: as for :func:`probe_context` (the same split for both features).
        fit_episodes: per episode, whether the probes are fit on it (training-range episodes only,
            e.g. those of the run's training contexts; every other episode is evaluated). Default:
            ``holdout`` of the distinct Interpolate contexts are held out, the rest fit on.
        initial_encoder: also probe ``c_hat_initial``: ĉ re-encoded from the same windows by this
            encoder (e.g. :func:`~torchrl_dali.evaluation.rollouts.runs.initial_context_encoder`, the run's
            encoder before training), same windows and split as ``c_hat``.

    Raises:
        ValueError: fewer than 2 distinct Interpolate contexts, a window outside ``[1, K]``, an
            ``initial_encoder`` for rollouts without an encoder.

    Examples:
        >>> from torchrl_dali.envs import ContextSet
        >>> from torchrl_dali.evaluation import load_run, probe_agent
        >>> from torchrl_dali.evaluation.rollouts.agent_rollouts import collect_agent_rollouts
        >>> from torchrl_dali.testing import trained_run
        >>> gravities = (4.9, 7.35, 9.81, 12.25, 14.7, 0.98, 19.6)  # 5 Interpolate, 2 Extrapolate
        >>> contexts = ContextSet("ball_in_cup-catch", [{"gravity": g} for g in gravities])
        >>> rollouts = collect_agent_rollouts(load_run(trained_run()), contexts, max_episode_steps=20)
        >>> report = probe_agent(rollouts, windows=[2, 4], holdout=0.4)
        >>> sorted(report.scores["feature"].unique()), sorted(report.scores["split"].unique())
        (['belief', 'c_hat'], ['extrapolate', 'fit', 'interpolate'])
    """
    pd = require("pandas")
    labels = rollouts.row_labels()
    common = dict(
        episode=labels["episode"],
        step=labels["step"],
        regime=labels["regime"],
        task=rollouts.task,
        holdout=holdout,
        seed=seed,
        l2=l2,
        step_bins=step_bins,
    )
    if fit_episodes is not None:
        if len(fit_episodes) != rollouts.num_episodes:
            raise ValueError(
                f"fit_episodes has {len(fit_episodes)} entries, the rollouts {rollouts.num_episodes} episodes"
            )
        common["fit"] = np.repeat(np.asarray(fit_episodes, dtype=bool), rollouts.num_steps)
    if initial_encoder is not None and rollouts.encoder is None:
        raise ValueError(f"variant {rollouts.variant!r} infers no context: there is no initial encoder to compare")
    reports: dict[str, ProbeReport] = {}
    if rollouts.encoder is not None:
        windows = list(windows) if windows is not None else default_windows(rollouts.window)
        features = {k: rollouts.flat(rollouts.reencode(int(k))) for k in windows}
        reports["c_hat"] = probe_context(features, labels["contexts"], **common)
        if initial_encoder is not None:
            initial = dataclasses.replace(rollouts, encoder=initial_encoder)
            features = {k: initial.flat(initial.reencode(int(k))) for k in windows}
            reports["c_hat_initial"] = probe_context(features, labels["contexts"], **common)
    elif rollouts.context_embedding is not None:  # cRSSM: the normalised ground truth itself
        reports["c_hat"] = probe_context({0: rollouts.flat(rollouts.context_embedding)}, labels["contexts"], **common)
    reports["belief"] = probe_context({0: rollouts.flat(rollouts.belief)}, labels["contexts"], **common)
    scores = pd.concat([r.scores.assign(feature=name) for name, r in reports.items()], ignore_index=True)
    by_step = pd.concat([r.by_step.assign(feature=name) for name, r in reports.items()], ignore_index=True)
    first = ["feature"]
    scores = scores[first + [c for c in scores.columns if c not in first]]
    by_step = by_step[first + [c for c in by_step.columns if c not in first]]
    return AgentProbeReport(scores, by_step, reports, rollouts.window)


def _legend_below(ax, ncol: int) -> None:
    """The panel's legend under its x label, outside the axes: inside, it covered a curve or a bar."""
    ax.legend(fontsize=6, frameon=False, ncol=ncol, loc="upper center", bbox_to_anchor=(0.5, -0.2))


def plot_agent_probe(report: AgentProbeReport, path: str | os.PathLike, *, title: str | None = None) -> Path:
    """``ĉ`` vs ``h``: per-episode R² per split and factor; R² vs step (trained K); ĉ's R² vs K.

    Examples:
        >>> import tempfile
        >>> from pathlib import Path
        >>> from torchrl_dali.envs import ContextSet
        >>> from torchrl_dali.evaluation import load_run, probe_agent
        >>> from torchrl_dali.evaluation.analysis.agent_probe import plot_agent_probe
        >>> from torchrl_dali.evaluation.rollouts.agent_rollouts import collect_agent_rollouts
        >>> from torchrl_dali.testing import trained_run
        >>> gravities = (4.9, 7.35, 9.81, 12.25, 14.7, 0.98, 19.6)  # 5 Interpolate, 2 Extrapolate
        >>> contexts = ContextSet("ball_in_cup-catch", [{"gravity": g} for g in gravities])
        >>> rollouts = collect_agent_rollouts(load_run(trained_run()), contexts, max_episode_steps=20)
        >>> report = probe_agent(rollouts, windows=[4])
        >>> path = plot_agent_probe(report, Path(tempfile.mkdtemp()) / "probe.png")
        >>> path.name, path.read_bytes()[1:4] == b"PNG"
        ('probe.png', True)
    """
    from torchrl_dali.evaluation.analysis.plots import new_figure, save_figure

    s, b = report.scores, report.by_step
    trained = {"c_hat": report.window or 0, "belief": 0}
    features = [f for f in ("c_hat", "belief") if f in set(s["feature"])]
    names = {"c_hat": "ĉ", "belief": "h"}
    splits = [x for x in REGIMES if x in set(s["split"])]
    factors = [f for f in dict.fromkeys(s["factor"]) if f != "mean"] + ["mean"]
    windows = sorted(s[s["feature"] == "c_hat"]["window"].unique()) if "c_hat" in features else []
    panels = 3 if len(windows) > 1 else 2
    fig, axes = new_figure(1, panels, figsize=(4.8 * panels, 3.6))
    ax = axes[0, 0]
    groups = [(f, x) for f in features for x in splits]
    width = 0.8 / max(1, len(groups))
    for g, (feature, split) in enumerate(groups):
        part = s[(s["feature"] == feature) & (s["window"] == trained[feature]) & (s["level"] == "episode")]
        values = [part[(part["split"] == split) & (part["factor"] == f)]["r2"].iloc[0] for f in factors]
        ax.bar(
            np.arange(len(factors)) - 0.4 + width * (g + 0.5),
            values,
            width,
            color=f"C{splits.index(split)}",
            alpha=1.0 if feature == "c_hat" else 0.45,
            hatch=None if feature == "c_hat" else "//",
            label=f"{names[feature]}, {split}",
        )
    ax.set_xticks(range(len(factors)))
    ax.set_xticklabels(factors)
    ax.axhline(0, color="black", linewidth=0.8)
    finite = s["r2"][np.isfinite(s["r2"])]
    ax.set_ylim(max(-1.0, min(-0.1, float(finite.min()) if len(finite) else 0.0)), 1.05)
    ax.set_ylabel("R² (per episode, held-out contexts)")
    ax.set_title("probe R²: ĉ (solid) vs h (hatched)")
    _legend_below(ax, ncol=2)
    ax = axes[0, 1]
    for feature in features:
        for split in splits:
            part = b[
                (b["feature"] == feature)
                & (b["window"] == trained[feature])
                & (b["split"] == split)
                & (b["factor"] == "mean")
            ]
            ax.plot(
                (part["step_low"] + part["step_high"]) / 2,
                part["r2"],
                marker="o",
                color=f"C{splits.index(split)}",
                linestyle="-" if feature == "c_hat" else "--",
                label=f"{names[feature]}, {split}",
            )
    ax.set_xlabel("step within the episode")
    ax.set_ylabel("R² (mean over factors)")
    ax.set_title("R² vs step")
    _legend_below(ax, ncol=2)
    if panels == 3:
        ax = axes[0, 2]
        part = s[(s["feature"] == "c_hat") & (s["factor"] == "mean") & (s["level"] == "window")]
        for split in splits:
            rows = part[part["split"] == split].sort_values("window")
            ax.plot(rows["window"], rows["r2"], marker="o", color=f"C{splits.index(split)}", label=split)
        ax.set_xscale("log", base=2)
        ax.set_xticks(windows)
        ax.set_xticklabels([str(int(w)) for w in windows])
        ax.set_xlabel("window K' (re-encoded)")
        ax.set_ylabel("R² of ĉ (per step, mean over factors)")
        ax.set_title("R² vs K")
        _legend_below(ax, ncol=len(splits))
    for a in axes[0]:
        a.grid(alpha=0.3)
    if title:
        fig.suptitle(title)
    return save_figure(fig, path)
