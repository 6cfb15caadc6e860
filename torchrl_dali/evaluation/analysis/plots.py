"""PNG figures of a zero-shot evaluation: IQM / PoI intervals, return heat-maps, learning curves.

Figures are drawn on Agg-canvas :class:`matplotlib.figure.Figure` objects (no ``pyplot``, no global backend);
each ``plot_*`` function writes one PNG and returns its path; :func:`heatmap_data` and
:func:`learning_curve_data` give the data shown, to check or plot differently.
"""

from __future__ import annotations

import math
import os
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from torchrl_dali._optional import require
from torchrl_dali.envs.contexts import REGIMES, task_features

__all__ = [
    "REGIME_TITLES",
    "new_figure",
    "save_figure",
    "plot_iqm",
    "plot_poi",
    "HeatmapData",
    "heatmap_data",
    "plot_heatmaps",
    "learning_curve_data",
    "plot_learning_curves",
]

REGIME_TITLES = {"interpolate": "Interpolate", "extrapolate": "Extrapolate", "mixed": "Mixed"}
# Okabe-Ito colours, as the reference figures.
_COLORS = ("#0072B2", "#E69F00", "#009E73", "#CC79A7", "#D55E00", "#56B4E9", "#F0E442", "#000000")


def new_figure(nrows: int = 1, ncols: int = 1, *, figsize: tuple[float, float] | None = None):
    """A figure with an Agg canvas and a ``[nrows, ncols]`` array of axes."""
    figure_mod = require("matplotlib.figure")
    agg = require("matplotlib.backends.backend_agg")
    figsize = figsize or (4.0 * ncols, 3.0 * nrows)
    fig = figure_mod.Figure(figsize=figsize, dpi=100, layout="constrained")  # room for suptitles
    agg.FigureCanvasAgg(fig)
    axes = fig.subplots(nrows, ncols, squeeze=False)
    return fig, axes


def save_figure(fig, path: str | os.PathLike) -> Path:
    """Writes ``fig`` as a PNG (the suffix must be ``.png``) and returns the path."""
    path = Path(path)
    if path.suffix.lower() != ".png":
        raise ValueError(f"figures are written as PNG: the path must end in .png, got {str(path)!r}")
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, format="png", bbox_inches="tight")
    return path


def _select(frame, **filters):
    for column, value in filters.items():
        if value is None:
            continue
        values = set(frame[column].unique())
        if value not in values:
            raise ValueError(f"no rows with {column} {value!r}; the table has {sorted(values)}")
        frame = frame[frame[column] == value]
    return frame


def _single(frame, column: str, given):
    if given is not None:
        return given
    values = sorted(frame[column].unique())
    if len(values) != 1:
        raise ValueError(f"the table holds several {column} values {values}: pass {column}=...")
    return values[0]


def _colors(names: Sequence[str], colors: Mapping[str, str] | None) -> dict[str, str]:
    colors = dict(colors or {})
    return {n: colors.get(n, _COLORS[i % len(_COLORS)]) for i, n in enumerate(names)}


def _interval_panels(axes, frame, regimes, rows, label_column, value_column, colors, xlabel, reference_line=None):
    ticker = require("matplotlib.ticker")
    for ax, regime_ in zip(axes, regimes, strict=True):
        part = frame[frame["regime"] == regime_].set_index(label_column)
        for y, name in enumerate(rows):
            if name not in part.index:
                continue
            entry = part.loc[name]
            low, high, value = float(entry["ci_low"]), float(entry["ci_high"]), float(entry[value_column])
            ax.barh(y, high - low, left=low, height=0.6, color=colors[name], alpha=0.75)
            ax.vlines(value, y - 0.3, y + 0.3, color="black", linewidth=1.5)
            if high == low:  # a tick and no bar: say why (one seed: the bootstrap over runs has nothing to resample)
                runs = int(entry["num_runs"]) if "num_runs" in entry.index else None
                note = "1 seed: no interval" if runs == 1 else "no interval: every resample equal"
                ax.text(value, y - 0.33, note, ha="center", va="bottom", fontsize=6, color="dimgray")
        if reference_line is not None:
            ax.axvline(reference_line, color="grey", linestyle="--", linewidth=1)
        ax.set_yticks(range(len(rows)))
        ax.set_yticklabels(rows if ax is axes[0] else [])
        ax.set_ylim(-0.6, len(rows) - 0.4)
        ax.invert_yaxis()
        ax.set_title(REGIME_TITLES.get(regime_, regime_))
        ax.set_xlabel(xlabel)
        # at most ~5 ticks: a collapsed CI (one seed, --quick) gave eight overlapping labels, -0.1450 ... -0.1275
        ax.xaxis.set_major_locator(ticker.MaxNLocator(nbins=4, steps=[1, 2, 5, 10]))
        ax.use_sticky_edges = False  # (a bar's left end would pin the axis limit there)
        ax.margins(x=0.08)
        ax.grid(axis="x", alpha=0.3)
        for side in ("top", "right"):
            ax.spines[side].set_visible(False)


def plot_iqm(
    report,
    path: str | os.PathLike,
    *,
    metric: str = "iqm",
    task: str | None = None,
    modality: str | None = None,
    variants: Sequence[str] | None = None,
    regimes: Sequence[str] | None = None,
    colors: Mapping[str, str] | None = None,
    title: str | None = None,
) -> Path:
    """The paper's Figure 2 layout: one panel per regime, one row per variant, the CI as a bar, the estimate a tick.

    ``report`` is :func:`~torchrl_dali.evaluation.statistics.aggregate.iqm_report`'s DataFrame; ``task`` and
    ``modality`` pick its group, ``variants`` (rows, top to bottom), ``regimes`` (panels) and ``colors`` (variant
    -> colour) default to the report's.

    Examples:
        >>> import tempfile
        >>> from pathlib import Path
        >>> import pandas as pd
        >>> from torchrl_dali.evaluation import iqm_report, poi_report
        >>> table = pd.DataFrame({"variant": ["a"] * 4 + ["b"] * 4, "task": "walker-walk", "modality": "featurized",
        ...                       "regime": "interpolate", "seed": [0, 0, 1, 1] * 2, "context_index": [0, 1] * 4,
        ...                       "episode": 0, "normalized_score": [0.9, 0.8, 0.7, 0.9, 0.1, 0.2, 0.3, 0.2]})
        >>> folder = Path(tempfile.mkdtemp())
        >>> plot_iqm(iqm_report(table, reps=100), folder / "iqm.png").read_bytes()[1:4]
        b'PNG'
        >>> plot_poi(poi_report(table, variant="a", reps=100), folder / "poi.png").name
        'poi.png'
    """
    frame = _select(report, metric=metric, task=task, modality=modality)
    task, modality = _single(frame, "task", task), _single(frame, "modality", modality)
    regimes = list(regimes) if regimes else [r for r in REGIMES if r in set(frame["regime"])]
    variants = list(variants) if variants else list(dict.fromkeys(frame["variant"]))
    missing = [v for v in variants if v not in set(frame["variant"])]
    if missing:
        raise ValueError(f"the report has no variants {missing}; it has {sorted(set(frame['variant']))}")
    fig, axes = new_figure(1, len(regimes), figsize=(3.2 * len(regimes) + 1.2, 0.45 * len(variants) + 1.3))
    _interval_panels(
        list(axes[0]),
        frame,
        regimes,
        variants,
        "variant",
        "value",
        _colors(variants, colors),
        metric.upper() if metric == "iqm" else metric.replace("_", " "),
    )
    fig.suptitle(title or f"{task} ({modality})")
    return save_figure(fig, path)


def plot_poi(
    poi,
    path: str | os.PathLike,
    *,
    task: str | None = None,
    modality: str | None = None,
    regimes: Sequence[str] | None = None,
    colors: Mapping[str, str] | None = None,
    title: str | None = None,
) -> Path:
    """Probability of improvement (:func:`~torchrl_dali.evaluation.statistics.aggregate.poi_report`'s DataFrame)
    per pair: one panel per regime, one row ``"X vs Y"`` per pair, 0.5 dashed (example: :func:`plot_iqm`)."""
    frame = _select(poi, task=task, modality=modality)
    task, modality = _single(frame, "task", task), _single(frame, "modality", modality)
    frame = frame.assign(pair=frame["variant_x"] + " vs " + frame["variant_y"])
    regimes = list(regimes) if regimes else [r for r in REGIMES if r in set(frame["regime"])]
    pairs = list(dict.fromkeys(frame["pair"]))
    by_y = dict(zip(frame["pair"], frame["variant_y"], strict=True))
    y_colors = _colors(list(dict.fromkeys(frame["variant_y"])), colors)
    fig, axes = new_figure(1, len(regimes), figsize=(3.2 * len(regimes) + 1.8, 0.45 * len(pairs) + 1.3))
    _interval_panels(
        list(axes[0]),
        frame,
        regimes,
        pairs,
        "pair",
        "poi",
        {p: y_colors[by_y[p]] for p in pairs},
        "P(X > Y)",
        reference_line=0.5,
    )
    for ax in axes[0]:
        ax.set_xlim(0.0, 1.0)
    fig.suptitle(title or f"Probability of improvement, {task} ({modality})")
    return save_figure(fig, path)


@dataclass
class HeatmapData:
    """The two-factor product of the evaluation grid as a matrix: ``values`` (mean per context, NaN where not
    evaluated) and ``counts`` ``[len(rows), len(columns)]``, the features and their coarse grid values (ascending),
    and the ``(first, last)`` indices inside the training range (the training box) or ``None``."""

    values: np.ndarray
    counts: np.ndarray
    row_feature: str
    column_feature: str
    rows: tuple[float, ...]
    columns: tuple[float, ...]
    train_rows: tuple[int, int] | None
    train_columns: tuple[int, int] | None


def _train_span(feature, values) -> tuple[int, int] | None:
    inside = [i for i, v in enumerate(values) if feature.in_train_range(v)]
    return (inside[0], inside[-1]) if inside else None


def heatmap_data(
    table,
    *,
    task: str,
    variant: str,
    modality: str | None = None,
    value: str = "return",
    seeds: Iterable[int] | None = None,
) -> HeatmapData:
    """The mean ``value`` (over seeds and episodes) of one variant on the grid's 8 x 7 two-factor product: rows the
    task's first feature, columns its second, ascending (the training box is one block); other rows are ignored.
    """
    first, second = task_features(task)
    frame = _select(table, task=task, variant=variant, modality=modality)
    if modality is None and frame["modality"].nunique() > 1:
        raise ValueError(f"the table holds several modalities {sorted(frame['modality'].unique())}: pass modality=...")
    if value not in frame.columns:
        raise KeyError(f"the table has no column {value!r}")
    if seeds is not None:
        frame = frame[frame["seed"].isin(list(seeds))]
    rows, columns = tuple(sorted(first.grid_coarse)), tuple(sorted(second.grid_coarse))
    a, b = frame[first.name].to_numpy(float), frame[second.name].to_numpy(float)
    v = frame[value].to_numpy(float)
    sums = np.zeros((len(rows), len(columns)))
    counts = np.zeros((len(rows), len(columns)), dtype=np.int64)
    row_match = np.isclose(a[:, None], np.asarray(rows)[None, :], rtol=0, atol=1e-9)
    col_match = np.isclose(b[:, None], np.asarray(columns)[None, :], rtol=0, atol=1e-9)
    keep = row_match.any(1) & col_match.any(1)
    i, j = row_match[keep].argmax(1), col_match[keep].argmax(1)
    np.add.at(sums, (i, j), v[keep])
    np.add.at(counts, (i, j), 1)
    with np.errstate(invalid="ignore", divide="ignore"):
        values = np.where(counts > 0, sums / np.maximum(counts, 1), np.nan)
    return HeatmapData(
        values, counts, first.name, second.name, rows, columns, _train_span(first, rows), _train_span(second, columns)
    )


def plot_heatmaps(
    table,
    path: str | os.PathLike,
    *,
    task: str,
    variants: Sequence[str],
    modality: str | None = None,
    value: str = "return",
    vmin: float | None = None,
    vmax: float | None = None,
    annotate: bool = True,
) -> Path:
    """One heat-map per variant of ``value`` (:func:`heatmap_data`) over the two-factor grid, the training box
    outlined, on a shared colour scale (``vmin`` / ``vmax``, default 0 to 1000 for returns, 0 to 1 for normalised
    scores, else the data's range).
    """
    if isinstance(variants, str):
        variants = [variants]
    datas = [heatmap_data(table, task=task, variant=v, modality=modality, value=value) for v in variants]
    if vmin is None or vmax is None:
        defaults = {"return": (0.0, 1000.0), "normalized_score": (0.0, 1.0)}
        finite = np.concatenate([d.values[np.isfinite(d.values)] for d in datas] + [np.zeros(0)])
        low, high = defaults.get(value, (finite.min() if finite.size else 0.0, finite.max() if finite.size else 1.0))
        vmin = low if vmin is None else vmin
        vmax = high if vmax is None else vmax
    patches = require("matplotlib.patches")
    fig, axes = new_figure(1, len(datas), figsize=(4.4 * len(datas) + 0.8, 4.2))
    image = None
    for ax, variant, data in zip(axes[0], variants, datas, strict=True):
        image = ax.imshow(data.values, origin="lower", cmap="viridis", vmin=vmin, vmax=vmax, aspect="auto")
        ax.set_xticks(range(len(data.columns)))
        ax.set_xticklabels([f"{c:g}" for c in data.columns], rotation=45)
        ax.set_yticks(range(len(data.rows)))
        ax.set_yticklabels([f"{r:g}" for r in data.rows])
        ax.set_xlabel(data.column_feature.replace("_", " "))
        if ax is axes[0, 0]:
            ax.set_ylabel(data.row_feature.replace("_", " "))
        ax.set_title(variant)
        if data.train_rows and data.train_columns:
            (r0, r1), (c0, c1) = data.train_rows, data.train_columns
            ax.add_patch(
                patches.Rectangle(
                    (c0 - 0.5, r0 - 0.5),
                    c1 - c0 + 1,
                    r1 - r0 + 1,
                    fill=False,
                    edgecolor="white",
                    linewidth=2.5,
                    linestyle="--",
                )
            )
        if annotate:
            for (i, j), cell in np.ndenumerate(data.values):
                if math.isfinite(cell):
                    text = f"{cell:.0f}" if abs(vmax) > 10 else f"{cell:.2f}"
                    ax.text(j, i, text, ha="center", va="center", fontsize=6, color="white")
    fig.colorbar(image, ax=list(axes[0]), shrink=0.8, label=value.replace("_", " "))
    if modality is None:
        modalities = sorted(_select(table, task=task)["modality"].unique())
        modality = modalities[0] if len(modalities) == 1 else "all modalities"
    fig.suptitle(f"{value.replace('_', ' ')}, {task} ({modality}), training box dashed")
    return save_figure(fig, path)


def _read_log(path, step: str, value: str):
    """A CSV with a header, or TorchRL's ``CSVLogger`` scalar file (no header)."""
    pd = require("pandas")
    frame = pd.read_csv(path)
    if step not in frame.columns and frame.shape[1] == 2:
        try:
            [float(c) for c in frame.columns]
        except ValueError:
            return frame
        frame = pd.read_csv(path, header=None, names=[step, value])
    return frame


def _curve_frames(logs, step: str, value: str):
    pd = require("pandas")
    if isinstance(logs, (str, os.PathLike, pd.DataFrame)):
        logs = [logs]
    frames = []
    for log in logs:
        frame = _read_log(log, step, value) if isinstance(log, (str, os.PathLike)) else log
        lacking = [c for c in (step, value) if c not in frame.columns]
        if lacking:
            raise KeyError(f"a training log lacks the columns {lacking}; it has {list(frame.columns)}")
        if "seed" in frame.columns:
            frames += [g for _, g in frame.groupby("seed", sort=True)]
        else:
            frames.append(frame)
    if not frames:
        raise ValueError("no training logs given")
    return frames


def learning_curve_data(logs, *, step: str = "step", value: str = "return"):
    """Mean and min-max band over seeds of training curves: ``step, mean, min, max, num_seeds``.

    ``logs``: a CSV path or DataFrame with columns ``step`` and ``value`` (several seeds: a ``seed`` column), or
    a list of them (one per seed); a header-less two-column CSV (TorchRL's ``CSVLogger`` scalar file) reads as
    ``step, value``. Each seed's curve (duplicate steps averaged) is interpolated onto the union of all logged
    steps inside its own range: a step counts the seeds that cover it.
    """
    pd = require("pandas")
    curves = []
    for frame in _curve_frames(logs, step, value):
        curve = frame.groupby(step)[value].mean().sort_index()
        curves.append((curve.index.to_numpy(float), curve.to_numpy(float)))
    grid = np.unique(np.concatenate([s for s, _ in curves]))
    stacked = np.full((len(curves), grid.size), np.nan)
    for k, (steps, values) in enumerate(curves):
        inside = (grid >= steps[0]) & (grid <= steps[-1])
        stacked[k, inside] = np.interp(grid[inside], steps, values)
    counts = np.isfinite(stacked).sum(0)
    return pd.DataFrame(
        {
            "step": grid,
            "mean": np.nanmean(stacked, 0),
            "min": np.nanmin(stacked, 0),
            "max": np.nanmax(stacked, 0),
            "num_seeds": counts.astype(float),
        }
    )


def plot_learning_curves(
    curves: Mapping[str, object],
    path: str | os.PathLike,
    *,
    step: str = "step",
    value: str = "return",
    colors: Mapping[str, str] | None = None,
    title: str | None = None,
) -> Path:
    """Learning curves, one line (mean over seeds) and min-max band per label (``curves``: label -> logs, as
    :func:`learning_curve_data` takes).
    """
    if not curves:
        raise ValueError("no curves to plot")
    palette = _colors(list(curves), colors)
    fig, axes = new_figure(1, 1, figsize=(6.0, 3.6))
    ax = axes[0, 0]
    for label, logs in curves.items():
        data = learning_curve_data(logs, step=step, value=value)
        ax.plot(data["step"], data["mean"], color=palette[label], label=label)
        ax.fill_between(data["step"], data["min"], data["max"], color=palette[label], alpha=0.2, linewidth=0)
    ax.set_xlabel(step)
    ax.set_ylabel(value)
    ax.legend(frameon=False)
    ax.grid(alpha=0.3)
    if title:
        ax.set_title(title)
    return save_figure(fig, path)
