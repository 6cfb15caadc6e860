"""Context identifiability: a linear probe from per-step features to the hidden physics, on held-out contexts.

:func:`probe_context` probes any ``[N, D]`` features; :func:`probe_agent` a trained agent's ``ĉ_t`` (per window
``K'``) and ``h_t`` on the same split, so their R² compare directly (Theorem 1: ``ĉ`` should carry more context).
"""

from __future__ import annotations

import dataclasses
import os
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
from torch import Tensor

from torchrl_dali._optional import require
from torchrl_dali.envs.contexts import REGIMES, feature_names, normalize_context
from torchrl_dali.linear_probe import LinearProbe, r2_or_nan, ridge_probe

__all__ = [
    "ProbeReport",
    "probe_context",
    "plot_probe",
    "AgentProbeReport",
    "default_windows",
    "probe_agent",
    "plot_agent_probe",
]


@dataclass
class ProbeReport:
    """What :func:`probe_context` measured.

    Attributes:
        scores: DataFrame ``window, split, level, factor, r2, num_samples``; ``split`` ``"fit"`` or a regime,
            ``level`` ``"window"`` or ``"episode"``, ``factor`` a feature name or ``"mean"`` (over factors).
        by_step: DataFrame ``window, split, step_low, step_high, factor, r2, num_samples`` (per-window R² of the
            rows whose step is in ``[step_low, step_high)``).
        probes: window -> the fitted :class:`LinearProbe`.
        fit_contexts, heldout_contexts: the distinct (raw) Interpolate contexts fit on / held out.
    """

    scores: object
    by_step: object
    probes: dict[int, LinearProbe] = field(default_factory=dict)
    fit_contexts: Tensor | None = None
    heldout_contexts: Tensor | None = None

    def r2(self, split: str, level: str = "window", factor: str = "mean", window: int | None = None) -> float:
        """One R² of :attr:`scores` (``window``: the only one, or the given ``K``)."""
        s = self.scores
        windows = sorted(s["window"].unique())
        window = windows[-1] if window is None and len(windows) == 1 else window
        if window is None:
            raise ValueError(f"the report has windows {windows}: pass window=...")
        hit = s[(s["window"] == window) & (s["split"] == split) & (s["level"] == level) & (s["factor"] == factor)]
        if hit.empty:
            raise KeyError(
                f"no score for split={split!r}, level={level!r}, factor={factor!r}, window={window}; splits are "
                f"{sorted(s['split'].unique())}, factors {sorted(s['factor'].unique())}"
            )
        return float(hit["r2"].iloc[0])


def _as_tensor(value, name: str, dtype=None) -> Tensor:
    tensor = value if isinstance(value, Tensor) else torch.as_tensor(np.asarray(value))
    return tensor.to(dtype) if dtype is not None else tensor


def _split_interpolate(contexts: Tensor, interpolate: Tensor, holdout: float, seed: int):
    distinct, inverse = torch.unique(contexts[interpolate].double().round(decimals=9), dim=0, return_inverse=True)
    if len(distinct) < 2:
        raise ValueError(
            f"the automatic split needs at least 2 distinct Interpolate contexts, got {len(distinct)}: "
            f"pass fit=... (a boolean mask of the rows to fit on)"
        )
    n_out = min(max(1, round(holdout * len(distinct))), len(distinct) - 1)
    order = torch.randperm(len(distinct), generator=torch.Generator().manual_seed(seed))
    held = torch.zeros(len(distinct), dtype=torch.bool)
    held[order[:n_out]] = True
    fit = torch.zeros(len(contexts), dtype=torch.bool)
    fit[interpolate] = ~held[inverse]
    return fit, distinct[~held], distinct[held]


def _episode_means(inverse: Tensor, num_episodes: int, values: Tensor) -> Tensor:
    sums = values.new_zeros(num_episodes, values.shape[1]).index_add_(0, inverse, values)
    counts = values.new_zeros(num_episodes).index_add_(0, inverse, torch.ones_like(values[:, 0]))
    return sums / counts[:, None]


def _step_edges(step: Tensor, step_bins) -> list[int]:
    if step_bins is None:
        return []
    if isinstance(step_bins, int):
        if step_bins < 1:
            raise ValueError(f"step_bins must be >= 1, got {step_bins}")
        top = int(step.max()) + 1
        edges = np.unique(np.linspace(0, top, step_bins + 1).round().astype(int))
        return edges.tolist()
    edges = sorted(int(e) for e in step_bins)
    if len(edges) < 2:
        raise ValueError(f"step_bins as edges needs at least 2 values, got {step_bins}")
    return edges


def _with_mean(names, r2: Tensor) -> list[tuple[str, float]]:
    """``(factor, R²)`` pairs and ``("mean", the mean over the finite ones or NaN)``."""
    finite = np.isfinite(r2.numpy())
    return [*zip(names, r2.tolist(), strict=True), ("mean", float(np.nanmean(r2.numpy())) if finite.any() else np.nan)]


def probe_context(
    features: Tensor | Mapping[int, Tensor],
    contexts: Tensor,
    *,
    episode: Tensor,
    step: Tensor,
    regime: Sequence[str],
    task: str | None = None,
    fit: Tensor | None = None,
    holdout: float = 0.3,
    seed: int = 0,
    l2: float = 1e-3,
    step_bins: int | Sequence[int] | None = 8,
) -> ProbeReport:
    """Fits the ridge probe features -> normalised context on Interpolate rows and scores it elsewhere.

    Args:
        features: ``[N, D]`` per-step features, or ``{K: [N, D]}`` for several window lengths (same rows).
        contexts: ``[N, F]`` raw ground-truth contexts (normalised with ``task``'s training ranges; ``task=None``:
            used as they are).
        episode, step: ``[N]`` episode ids (one context per episode) and steps within the episode.
        regime: ``N`` labels, ``"interpolate"``, ``"extrapolate"`` or ``"mixed"``.
        task: the task (factor names and normalisation).
        fit: ``[N]`` bool, the (Interpolate) rows to fit on; default: those outside a held-out ``holdout``
            fraction of the distinct Interpolate contexts, drawn with ``seed``.
        l2: ridge penalty (on standardised features).
        step_bins: number of equal step bins over ``[0, max step]``, or bin edges, or ``None``.

    Returns:
        A :class:`ProbeReport` of the rows not fit on, by regime (an R² where a factor does not vary is NaN).

    Examples:
        >>> g = torch.Generator().manual_seed(0)
        >>> c = torch.rand(40, 2, generator=g) * 2 - 1                       # 40 episodes, normalised contexts
        >>> regime = ["interpolate"] * 30 + ["extrapolate"] * 10
        >>> c[30:] *= 2                                                     # outside [-1, 1]
        >>> ctx = c.repeat_interleave(5, 0)                                  # 5 steps per episode
        >>> feats = torch.cat([ctx @ torch.randn(2, 6, generator=g), torch.randn(200, 2, generator=g)], 1)
        >>> report = probe_context(feats, ctx, episode=torch.arange(40).repeat_interleave(5),
        ...                        step=torch.arange(5).repeat(40), regime=[r for r in regime for _ in range(5)])
        >>> round(report.r2("extrapolate"), 3), round(report.r2("interpolate", level="episode"), 3)
        (1.0, 1.0)
    """
    pd = require("pandas")
    feature_sets = dict(features) if isinstance(features, Mapping) else {0: features}
    if not feature_sets:
        raise ValueError("no features given")
    contexts = _as_tensor(contexts, "contexts", torch.float64)
    if contexts.dim() != 2:
        raise ValueError(f"contexts must be [N, F], got shape {tuple(contexts.shape)}")
    n, num_factors = contexts.shape
    episode = _as_tensor(episode, "episode").long().reshape(-1)
    step = _as_tensor(step, "step").long().reshape(-1)
    regime = np.asarray(list(regime), dtype=object)
    for name, value in (("episode", episode), ("step", step), ("regime", regime)):
        if len(value) != n:
            raise ValueError(f"{name} has {len(value)} entries, contexts {n}: one per row")
    unknown = sorted(set(regime.tolist()) - set(REGIMES))
    if unknown:
        raise ValueError(f"unknown regime labels {unknown}; allowed labels are {list(REGIMES)}")
    for k, f in feature_sets.items():
        if f.dim() != 2 or len(f) != n:
            raise ValueError(f"features (window {k}) must be [N={n}, D], got shape {tuple(f.shape)}")
    if task is not None:
        names = list(feature_names(task))
        if num_factors != len(names):
            raise ValueError(f"task {task!r} has {len(names)} context features {names}, contexts have {num_factors}")
        target = normalize_context(task, contexts)
    else:
        names = [f"factor_{i}" for i in range(num_factors)]
        target = contexts

    # one context and one regime per episode
    episodes, inverse = torch.unique(episode, return_inverse=True)
    first = torch.full((len(episodes),), n, dtype=torch.long).scatter_reduce(0, inverse, torch.arange(n), "amin")
    changed = (contexts - contexts[first][inverse]).abs().sum(1) > 1e-9
    if changed.any():
        raise ValueError(f"the context changes within episode {int(episode[changed][0])}: one context per episode")
    if (regime != regime[first.numpy()][inverse.numpy()]).any():
        raise ValueError("the regime label changes within an episode")

    interpolate = torch.as_tensor(regime == "interpolate")
    if fit is None:
        fit, fit_contexts, heldout = _split_interpolate(contexts, interpolate, holdout, seed)
    else:
        fit = _as_tensor(fit, "fit").bool().reshape(-1)
        if len(fit) != n:
            raise ValueError(f"fit has {len(fit)} entries, contexts {n}")
        outside = sorted(set(regime[fit.numpy()].tolist()) - {"interpolate"})
        if outside:
            raise ValueError(f"the probe is fit on training-range contexts only, but fit selects {outside} rows")
        fit_contexts = torch.unique(contexts[fit].round(decimals=9), dim=0)
        heldout = torch.unique(contexts[interpolate & ~fit].round(decimals=9), dim=0)
    if int(fit.sum()) < 2:
        raise ValueError(f"the probe needs at least 2 rows to fit on, got {int(fit.sum())}")

    splits = {"fit": fit}
    for r in REGIMES:
        mask = torch.as_tensor(regime == r) & ~fit
        if mask.any():
            splits[r] = mask
    edges = _step_edges(step, step_bins)

    score_rows, step_rows, probes = [], [], {}
    for window, feats in feature_sets.items():
        x = feats.detach().double()
        probe = probes[window] = ridge_probe(x[fit], target[fit], l2=l2)
        prediction = probe(x)
        for split, mask in splits.items():
            rows = mask.nonzero().squeeze(1)
            ep_ids, ep_inv = torch.unique(episode[rows], return_inverse=True)
            ep_x, ep_y = _episode_means(ep_inv, len(ep_ids), x[rows]), _episode_means(ep_inv, len(ep_ids), target[rows])
            for level, r2, count in (
                ("window", r2_or_nan(prediction[rows], target[rows]), len(rows)),
                ("episode", r2_or_nan(probe(ep_x), ep_y), len(ep_ids)),
            ):
                for name, value in _with_mean(names, r2):
                    score_rows.append(
                        dict(window=window, split=split, level=level, factor=name, r2=value, num_samples=count)
                    )
            for low, high in zip(edges[:-1], edges[1:], strict=True):
                in_bin = rows[(step[rows] >= low) & (step[rows] < high)]
                if len(in_bin):
                    for name, value in _with_mean(names, r2_or_nan(prediction[in_bin], target[in_bin])):
                        row = dict(window=window, split=split, step_low=low, step_high=high, factor=name, r2=value)
                        step_rows.append(dict(row, num_samples=len(in_bin)))
    return ProbeReport(pd.DataFrame(score_rows), pd.DataFrame(step_rows), probes, fit_contexts, heldout)


def plot_probe(
    report: ProbeReport, path: str | os.PathLike, *, window: int | None = None, title: str | None = None
) -> Path:
    """Probe figure of :func:`probe_context`'s report: per-factor R² by split (window and episode level), R² vs
    step (both at ``window``, default the largest K), and R² vs K if several.
    """
    from torchrl_dali.evaluation.analysis.plots import new_figure, save_figure

    scores, by_step = report.scores, report.by_step
    windows = sorted(scores["window"].unique())
    window = windows[-1] if window is None else window
    if window not in windows:
        raise ValueError(f"the report has windows {windows}, not {window}")
    splits = [s for s in ["fit", *REGIMES] if s in set(scores["split"])]
    factors = [f for f in dict.fromkeys(scores["factor"]) if f != "mean"]
    panels = 3 if len(windows) > 1 else 2
    fig, axes = new_figure(1, panels, figsize=(4.6 * panels, 3.6))
    ax = axes[0, 0]
    part = scores[scores["window"] == window]
    width = 0.8 / (2 * len(splits))
    for k, split in enumerate(splits):
        for m, level in enumerate(("window", "episode")):
            values = [
                part[(part["split"] == split) & (part["level"] == level) & (part["factor"] == f)]["r2"].iloc[0]
                for f in factors
            ]
            offset = (2 * k + m) * width - 0.4 + width / 2
            ax.bar(
                np.arange(len(factors)) + offset,
                values,
                width,
                label=f"{split} ({level})",
                alpha=1.0 if level == "episode" else 0.55,
                color=f"C{k}",
            )
    ax.set_xticks(range(len(factors)))
    ax.set_xticklabels(factors)
    ax.set_ylabel("R²")
    ax.set_ylim(min(-0.1, float(np.nanmin(part["r2"])) if part["r2"].notna().any() else 0.0), 1.05)
    ax.axhline(0, color="black", linewidth=0.8)
    ax.legend(fontsize=6, frameon=False, loc="upper center", bbox_to_anchor=(0.5, -0.12), ncol=2)
    ax.set_title(f"probe R² per factor (K={window})")
    ax = axes[0, 1]
    steps = by_step[(by_step["window"] == window) & (by_step["factor"] == "mean")]
    for k, split in enumerate(splits):
        s = steps[steps["split"] == split]
        ax.plot((s["step_low"] + s["step_high"]) / 2, s["r2"], marker="o", color=f"C{k}", label=split)
    ax.set_xlabel("step within the episode")
    ax.set_ylabel("R² (mean over factors)")
    ax.legend(fontsize=7, frameon=False)
    ax.set_title("R² vs step")
    if panels == 3:
        ax = axes[0, 2]
        for k, split in enumerate(splits):
            s = scores[(scores["split"] == split) & (scores["factor"] == "mean") & (scores["level"] == "window")]
            ax.plot(s["window"], s["r2"], marker="o", color=f"C{k}", label=split)
        ax.set_xscale("log", base=2)
        ax.set_xticks(windows)
        ax.set_xticklabels([str(w) for w in windows])
        ax.set_xlabel("window K")
        ax.set_ylabel("R² (per window, mean over factors)")
        ax.legend(fontsize=7, frameon=False)
        ax.set_title("R² vs K")
    for a in axes[0]:
        a.grid(alpha=0.3)
    if title:
        fig.suptitle(title)
    return save_figure(fig, path)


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
        holdout, seed, l2, step_bins: as for :func:`probe_context` (the same split for every feature).
        fit_episodes: per episode, whether the probes are fit on it (training-range episodes only; default: the
            split of :func:`probe_context`).
        initial_encoder: also probe ``c_hat_initial``, ĉ of the same windows by this encoder (e.g.
            :func:`~torchrl_dali.evaluation.rollouts.runs.initial_context_encoder`).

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
    common = dict(holdout=holdout, seed=seed, l2=l2, step_bins=step_bins, task=rollouts.task)
    common.update(episode=labels["episode"], step=labels["step"], regime=labels["regime"])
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
    frames = [
        pd.concat([getattr(r, kind).assign(feature=name) for name, r in reports.items()], ignore_index=True)
        for kind in ("scores", "by_step")
    ]
    scores, by_step = (f[["feature", *(c for c in f.columns if c != "feature")]] for f in frames)
    return AgentProbeReport(scores, by_step, reports, rollouts.window)


def _legend_below(ax, ncol: int) -> None:
    """The panel's legend under its x label, outside the axes: inside, it covered a curve or a bar."""
    ax.legend(fontsize=6, frameon=False, ncol=ncol, loc="upper center", bbox_to_anchor=(0.5, -0.2))


def plot_agent_probe(report: AgentProbeReport, path: str | os.PathLike, *, title: str | None = None) -> Path:
    """``ĉ`` vs ``h``: per-episode R² per split and factor; R² vs step (trained K); ĉ's R² vs K.

    (``torchrl-dali analyse probe`` draws it.)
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
