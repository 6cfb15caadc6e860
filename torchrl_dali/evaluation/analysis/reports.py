"""The reports of an evaluation: IQM / PoI tables with rliable CIs and the paper's figures, from a results table."""

from __future__ import annotations

import os
from collections.abc import Mapping, Sequence
from pathlib import Path

from torchrl_dali.envs.contexts import REGIMES, task_features
from torchrl_dali.evaluation.statistics.aggregate import DEFAULT_REPS, check_report_request, iqm_report, poi_report
from torchrl_dali.evaluation.statistics.scores import (
    DEFAULT_REFERENCE,
    RANDOM_VARIANT,
    SCORE_COLUMN,
    normalize_scores,
    read_results,
)

__all__ = ["check_planned_report", "write_reports", "report_from_file"]


def check_planned_report(
    *,
    labels: Sequence[str],
    regimes: Sequence[str],
    variants: Sequence[str] | None,
    asked_regimes=None,
    poi_variant=None,
) -> None:
    """Raises if a report asks for variants / regimes that an evaluation of ``labels`` on ``regimes`` lacks."""
    unknown = [r for r in asked_regimes or () if r not in REGIMES]
    if unknown:
        raise ValueError(f"unknown regimes {unknown}; allowed regimes are {list(REGIMES)}")
    missing = [r for r in asked_regimes or () if r not in set(regimes)]
    if missing:
        raise ValueError(
            f"the report asks for regimes {missing}, but the evaluated contexts have only {sorted(set(regimes))}"
        )
    asked = list(variants or []) + ([poi_variant] if poi_variant else [])
    missing = [v for v in asked if v not in set(labels)]
    if missing:
        raise ValueError(f"the report asks for variants {missing}, but the evaluated runs are {sorted(set(labels))}")


def _has_product_contexts(table, task: str) -> bool:
    first, second = task_features(task)
    rows = table[table["task"] == task]
    a = rows[first.name].round(6).isin([round(v, 6) for v in first.grid_coarse])
    b = rows[second.name].round(6).isin([round(v, 6) for v in second.grid_coarse])
    return bool((a & b & ~rows[second.name].round(6).eq(round(second.default, 6))).any())


def write_reports(
    table,
    out_dir: str | os.PathLike,
    *,
    variants: Sequence[str] | None = None,
    regimes: Sequence[str] | None = None,
    poi_variant: str | None = None,
    reps: int = DEFAULT_REPS,
    seed: int = 0,
    learning_curves: Mapping[str, Sequence[str | os.PathLike]] | None = None,
    incomplete: str = "error",
    reference=DEFAULT_REFERENCE,
) -> dict[str, Path]:
    """Writes the tables and figures (see the module docstring); returns ``{name: path}``.

    Args:
        table: a results table (normalised here, with ``reference``, if it has no ``normalized_score`` yet).
        out_dir: the folder (``figures/`` goes under it).
        variants, regimes: what to report (default: all but ``"random"``, in plot order; the agent rows' regimes).
        poi_variant: PoI of this variant against each other one (default: every pair).
        reps, seed, incomplete: as for :func:`~torchrl_dali.evaluation.statistics.aggregate.iqm_report`.
        learning_curves: label -> CSV logs (one per seed) for the learning-curve figure.

    Raises:
        KeyError, ValueError: a variant / regime the table lacks (before any bootstrap).

    Examples:
        >>> import tempfile
        >>> from torchrl_dali.envs import ContextSet
        >>> from torchrl_dali.evaluation import evaluate_runs, write_reports
        >>> from torchrl_dali.testing import trained_run
        >>> contexts = ContextSet("ball_in_cup-catch", [{}, {"gravity": 2.45}])
        >>> result = evaluate_runs([trained_run()], tempfile.mkdtemp(), contexts=contexts, episodes=1,
        ...                        max_episode_steps=10)
        >>> files = write_reports(result.table, tempfile.mkdtemp(), reps=50)
        >>> all(path.is_file() for path in files.values()), sorted(files)[0]
        (True, 'iqm')
    """
    from torchrl_dali.evaluation.analysis.plots import plot_heatmaps, plot_iqm, plot_learning_curves, plot_poi

    if SCORE_COLUMN not in table.columns:
        table = normalize_scores(table, reference=reference)
    variants = list(variants) if variants else sorted(set(table["variant"]) - {RANDOM_VARIANT})
    if not variants:
        raise ValueError("the results table has no variant besides the random policy: nothing to report")
    agent_regimes = set(table.loc[table["variant"] != RANDOM_VARIANT, "regime"])
    regimes = list(regimes) if regimes else [r for r in REGIMES if r in agent_regimes]
    check_report_request(table, variants=variants, regimes=regimes)
    if poi_variant is not None and poi_variant not in variants:
        raise ValueError(f"poi_variant {poi_variant!r} is not among the reported variants {variants}")
    out = Path(out_dir)
    figures = out / "figures"
    figures.mkdir(parents=True, exist_ok=True)
    files: dict[str, Path] = {}
    iqm = iqm_report(table, variants=variants, regimes=regimes, reps=reps, seed=seed, incomplete=incomplete)
    iqm.to_csv(out / "iqm.csv", index=False)
    files["iqm"] = out / "iqm.csv"
    poi = None
    if len(variants) > 1:
        if poi_variant is not None:
            kwargs = dict(variant=poi_variant, baselines=[v for v in variants if v != poi_variant])
        else:
            kwargs = dict(pairs=[(x, y) for i, x in enumerate(variants) for y in variants[i + 1 :]])
        poi = poi_report(table, regimes=regimes, reps=reps, seed=seed, incomplete=incomplete, **kwargs)
        poi.to_csv(out / "poi.csv", index=False)
        files["poi"] = out / "poi.csv"
    for (task, modality), _ in iqm.groupby(["task", "modality"]):
        tag = f"{task}_{modality}"
        files[f"iqm_{tag}"] = plot_iqm(iqm, figures / f"iqm_{tag}.png", task=task, modality=modality, variants=variants)
        if poi is not None:
            files[f"poi_{tag}"] = plot_poi(poi, figures / f"poi_{tag}.png", task=task, modality=modality)
        if _has_product_contexts(table, task):
            for value in ("return", SCORE_COLUMN):
                name = f"heatmap_{tag}_{value}"
                files[name] = plot_heatmaps(
                    table, figures / f"{name}.png", task=task, variants=variants, modality=modality, value=value
                )
    if learning_curves:
        curves = {label: list(logs) for label, logs in learning_curves.items() if logs}
        if curves:
            files["learning_curves"] = plot_learning_curves(
                curves, figures / "learning_curves.png", title="training episode return"
            )
    return files


def report_from_file(path: str | os.PathLike, out_dir: str | os.PathLike | None = None, **kwargs) -> dict[str, Path]:
    """:func:`write_reports` of a results file (``.jsonl`` / ``.csv`` / ``.json``); errors name the file.

    Examples:
        >>> report_from_file("missing.jsonl")
        Traceback (most recent call last):
        ...
        FileNotFoundError: no results file 'missing.jsonl'...
    """
    path = Path(path)
    try:
        table = read_results(path)
        return write_reports(table, out_dir or path.parent, **kwargs)
    except (KeyError, ValueError) as error:
        message = error.args[0] if error.args else str(error)
        raise type(error)(f"{path}: {message}") from None
