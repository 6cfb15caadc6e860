"""rliable aggregates of a results table: IQM with stratified-bootstrap CIs, probability of improvement.

A group's score matrix has the training seeds as runs and the regime's contexts as tasks, each cell the mean
score over a seed's episodes there; bootstraps resample seeds within contexts, ``reps`` times (default 2000),
reproducibly (NumPy's global generator, which rliable draws from, is seeded for the call and restored).
"""

from __future__ import annotations

import contextlib
import itertools
from collections.abc import Callable, Iterable, Sequence

import numpy as np

from torchrl_dali._constants import DEFAULT_REPS
from torchrl_dali._optional import require
from torchrl_dali.envs.contexts import REGIMES
from torchrl_dali.evaluation.statistics.scores import RANDOM_VARIANT, SCORE_COLUMN, results_table

__all__ = [
    "DEFAULT_REPS",
    "METRICS",
    "interquartile_mean",
    "probability_of_improvement",
    "check_report_request",
    "score_matrix",
    "iqm_report",
    "poi_report",
]


def interquartile_mean(scores) -> float:
    """The mean of the middle 50% of all scores (rliable's IQM: a 25% trimmed mean over every cell)."""
    values = np.sort(np.asarray(scores, dtype=float).ravel())
    cut = int(0.25 * values.size)
    return float(values[cut : values.size - cut].mean())


def probability_of_improvement(scores_x, scores_y) -> float:
    """``P(X > Y)`` of ``[runs, tasks]`` matrices, averaged over the tasks (columns), ties half: rliable's value,
    vectorised (about 100x faster inside a bootstrap).
    """
    x, y = np.asarray(scores_x, dtype=float), np.asarray(scores_y, dtype=float)
    if x.ndim != 2 or y.ndim != 2 or x.shape[1] != y.shape[1]:
        raise ValueError(f"expected [runs, tasks] matrices with the same tasks, got {x.shape} and {y.shape}")
    wins = (x[:, None, :] > y[None, :, :]).mean((0, 1))
    ties = (x[:, None, :] == y[None, :, :]).mean((0, 1))
    return float(np.mean(wins + 0.5 * ties))


#: Aggregate metrics of :func:`iqm_report` (rliable's definitions).
METRICS: dict[str, Callable[[np.ndarray], float]] = {
    "iqm": interquartile_mean,
    "mean": lambda scores: float(np.mean(np.mean(scores, axis=0))),
    "median": lambda scores: float(np.median(np.mean(scores, axis=0))),
    "optimality_gap": lambda scores: float(1.0 - np.mean(np.minimum(scores, 1.0))),
}


@contextlib.contextmanager
def _seeded_global_numpy(seed: int):
    state = np.random.get_state()
    np.random.seed(seed)
    try:
        yield
    finally:
        np.random.set_state(state)


def _as_list(value, name: str) -> list | None:
    if value is None:
        return None
    value = [value] if isinstance(value, str) else list(value)
    if not value:
        raise ValueError(f"{name} must not be empty")
    return value


def _agent_rows(table):
    """The rows that set the default tasks, modalities and regimes: the agents' (random rows pool modalities)."""
    agents = table[table["variant"] != RANDOM_VARIANT]
    return agents if len(agents) else table


def check_report_request(
    table,
    *,
    variants: Iterable[str],
    regimes: Iterable[str],
    tasks: Iterable[str] | None = None,
    modalities: Iterable[str] | None = None,
    score: str = SCORE_COLUMN,
) -> None:
    """Raises before any work if the table cannot give the report asked for: a ``KeyError`` for a missing score
    column, a ``ValueError`` for an unknown regime or a variant / task / modality / regime without rows."""
    regimes = list(regimes)
    unknown = [r for r in regimes if r not in REGIMES]
    if unknown:
        raise ValueError(f"unknown regimes {unknown}; allowed regimes are {list(REGIMES)}")
    if score not in table.columns:
        hint = " (run normalize_scores(table) first)" if score == SCORE_COLUMN else ""
        raise KeyError(f"the results table has no {score!r} column{hint}; columns are {list(table.columns)}")
    for column, asked in (("variant", variants), ("task", tasks), ("modality", modalities), ("regime", regimes)):
        present = set(table[column].unique())
        missing = [a for a in asked or () if a not in present]
        if missing:
            raise ValueError(
                f"the report asks for {column} {missing}, but the results table has only {sorted(present)}"
            )
    agents = _agent_rows(table)
    tasks = sorted(agents["task"].unique()) if tasks is None else list(tasks)
    modalities = sorted(agents["modality"].unique()) if modalities is None else list(modalities)
    present = set(table.groupby(["variant", "task", "modality", "regime"]).groups)
    for task, modality, variant, regime_ in itertools.product(tasks, modalities, variants, regimes):
        if (variant, task, modality, regime_) not in present:
            raise ValueError(
                f"the results table has no rows of variant {variant!r} for task {task!r}, modality {modality!r}, "
                f"regime {regime_!r}, which the report asks for"
            )


def score_matrix(
    table,
    *,
    variant: str,
    task: str,
    modality: str,
    regime: str,
    score: str = SCORE_COLUMN,
    context_columns: Sequence[str] = ("context_index",),
    incomplete: str = "error",
) -> tuple[np.ndarray, list, list]:
    """rliable's ``(num_runs, num_tasks)`` matrix of one group, ``(matrix [seeds, contexts], seeds, contexts)``
    (sorted), each cell the mean ``score`` over the seed's episodes under the context.

    ``context_columns`` name an rliable task (add e.g. ``"train_set"`` when the table pools agents trained on
    several sets); ``incomplete``: ``"error"`` if some seed lacks a context, ``"drop"`` to keep those every seed has.
    """
    if incomplete not in ("error", "drop"):
        raise ValueError(f"incomplete must be 'error' or 'drop', got {incomplete!r}")
    context_columns = list(context_columns)
    lacking = [c for c in [score, *context_columns] if c not in table.columns]
    if lacking:
        raise KeyError(f"the results table has no columns {lacking}")
    group = (table["variant"] == variant) & (table["task"] == task) & (table["modality"] == modality)
    rows = table[group & (table["regime"] == regime)]
    if rows.empty:
        raise ValueError(f"no rows of variant {variant!r}, task {task!r}, modality {modality!r}, regime {regime!r}")
    key = ["seed", *context_columns]
    if "episode" in rows.columns:
        duplicated = rows.duplicated([*key, "episode"])
        if duplicated.any():
            example = rows.loc[duplicated, [*key, "episode"]].iloc[0].to_dict()
            raise ValueError(
                f"variant {variant!r} has the same episode twice under one context column set {context_columns} "
                f"(e.g. {example}): add the column that tells them apart (e.g. 'train_set') to context_columns"
            )
    wide = rows.groupby(key)[score].mean().unstack(context_columns if len(context_columns) > 1 else context_columns[0])
    if wide.isna().any().any():
        if incomplete == "error":
            holes = np.argwhere(wide.isna().to_numpy())
            seed, context = wide.index[holes[0][0]], wide.columns[holes[0][1]]
            context = tuple(_plain(c) for c in (context if isinstance(context, tuple) else (context,)))
            raise ValueError(
                f"variant {variant!r} ({task}, {modality}, {regime}) has no episode of seed {_plain(seed)} under "
                f"context {dict(zip(context_columns, context, strict=True))} ({len(holes)} missing cells): finish "
                f"the evaluation or pass incomplete='drop'"
            )
        wide = wide.dropna(axis=1)
        if wide.shape[1] == 0:
            raise ValueError(f"variant {variant!r} ({task}, {modality}, {regime}): no context has every seed")
    wide = wide.sort_index().sort_index(axis=1)
    return wide.to_numpy(dtype=float), wide.index.tolist(), wide.columns.tolist()


def _plain(value):
    return value.item() if hasattr(value, "item") else value


def _groups(table, tasks, modalities, regimes):
    agents = _agent_rows(table)
    tasks = sorted(agents["task"].unique()) if tasks is None else tasks
    modalities = sorted(agents["modality"].unique()) if modalities is None else modalities
    if regimes is None:
        regimes = [r for r in REGIMES if r in set(agents["regime"])]
    return [(t, m, r) for t in tasks for m in modalities for r in regimes], regimes


def _matrices(table, variants, regimes, tasks, modalities, score, reps, **matrix_kwargs):
    """The checked groups and the ``score_matrix`` of every group and variant, keyed ``(t, m, r, v)``: every
    matrix is built (and checked) before the first bootstrap."""
    if reps < 1:
        raise ValueError(f"reps must be >= 1, got {reps}")
    regimes = _as_list(regimes, "regimes")
    tasks, modalities = _as_list(tasks, "tasks"), _as_list(modalities, "modalities")
    groups, regimes = _groups(table, tasks, modalities, regimes)
    check_report_request(table, variants=variants, regimes=regimes, tasks=tasks, modalities=modalities, score=score)
    built = {
        (t, m, r, v): score_matrix(table, variant=v, task=t, modality=m, regime=r, score=score, **matrix_kwargs)
        for (t, m, r) in groups
        for v in variants
    }
    return groups, built


def _prepare(table):
    pd = require("pandas")
    return table if isinstance(table, pd.DataFrame) else results_table(table)


def iqm_report(
    table,
    *,
    variants: Iterable[str] | None = None,
    regimes: Iterable[str] | None = None,
    tasks: Iterable[str] | None = None,
    modalities: Iterable[str] | None = None,
    metrics: Iterable[str] = ("iqm",),
    score: str = SCORE_COLUMN,
    reps: int = DEFAULT_REPS,
    confidence: float = 0.95,
    seed: int = 0,
    context_columns: Sequence[str] = ("context_index",),
    incomplete: str = "error",
):
    """Aggregate scores with stratified-bootstrap CIs per (task, modality, regime, variant).

    Args:
        table: the normalised results table (:func:`~torchrl_dali.evaluation.statistics.scores.normalize_scores`).
        variants, regimes, tasks, modalities: what to report (default: every variant but ``"random"``, and what the
            agent rows have); an asked group without rows is an error, before any bootstrap.
        metrics: names from :data:`METRICS` (``"iqm"``, ``"mean"``, ``"median"``, ``"optimality_gap"``).
        score: the column aggregated.
        reps, confidence, seed: bootstrap resamples (default 2000), CI coverage, seed.
        context_columns, incomplete: see :func:`score_matrix`.

    Returns:
        A DataFrame ``task, modality, regime, variant, metric, value, ci_low, ci_high, num_runs, num_contexts, reps``.

    Examples:
        >>> import pandas as pd
        >>> t = pd.DataFrame({"variant": "a", "task": "walker-walk", "modality": "pixels", "regime": "interpolate",
        ...                   "seed": [0, 0, 1, 1], "context_index": [0, 1, 0, 1], "episode": 0,
        ...                   "normalized_score": [0.1, 0.9, 0.5, 0.6]})
        >>> r = iqm_report(t, reps=200)
        >>> float(r["value"].iloc[0]), bool(r["ci_low"].iloc[0] <= 0.55 <= r["ci_high"].iloc[0])
        (0.55, True)
    """
    rly, pd = require("rliable.library"), require("pandas")
    table = _prepare(table)
    metrics = _as_list(metrics, "metrics")
    unknown = [m for m in metrics if m not in METRICS]
    if unknown:
        raise ValueError(f"unknown metrics {unknown}; allowed metrics are {list(METRICS)}")
    if not 0 < confidence < 1:
        raise ValueError(f"confidence must be in (0, 1), got {confidence}")
    variants = _as_list(variants, "variants") or sorted(set(table["variant"]) - {RANDOM_VARIANT})
    _, built = _matrices(
        table, variants, regimes, tasks, modalities, score, reps, context_columns=context_columns, incomplete=incomplete
    )

    def func(scores):
        return np.array([METRICS[name](scores) for name in metrics])

    rows = []
    for index, (key, (matrix, _, _)) in enumerate(built.items()):
        with _seeded_global_numpy(seed + index):
            point, interval = rly.get_interval_estimates(
                {"x": matrix}, func, reps=reps, confidence_interval_size=confidence
            )
        for i, name in enumerate(metrics):
            rows.append(
                dict(
                    zip(("task", "modality", "regime", "variant"), key, strict=True),
                    metric=name,
                    value=float(point["x"][i]),
                    ci_low=float(interval["x"][0, i]),
                    ci_high=float(interval["x"][1, i]),
                    num_runs=matrix.shape[0],
                    num_contexts=matrix.shape[1],
                    reps=reps,
                )
            )
    return pd.DataFrame(rows)


def poi_report(
    table,
    *,
    pairs: Iterable[tuple[str, str]] | None = None,
    variant: str | None = None,
    baselines: Iterable[str] | None = None,
    regimes: Iterable[str] | None = None,
    tasks: Iterable[str] | None = None,
    modalities: Iterable[str] | None = None,
    score: str = SCORE_COLUMN,
    reps: int = DEFAULT_REPS,
    confidence: float = 0.95,
    seed: int = 0,
    context_columns: Sequence[str] = ("context_index",),
    incomplete: str = "error",
):
    """Probability of improvement ``P(X > Y)`` with stratified-bootstrap CIs.

    Give either ``pairs`` (``[(X, Y), ...]``) or ``variant`` X and its ``baselines`` Ys (default: every other
    non-random variant), as the paper's Figure 2 does; the other arguments are :func:`iqm_report`'s.

    Returns:
        A DataFrame ``task, modality, regime, variant_x, variant_y, poi, ci_low, ci_high, num_runs_x, num_runs_y,
        num_contexts, reps``; X and Y must share their contexts.

    Examples:
        >>> import pandas as pd
        >>> t = pd.DataFrame({"variant": ["a"] * 4 + ["b"] * 4, "task": "walker-walk", "modality": "pixels",
        ...                   "regime": "mixed", "seed": [0, 0, 1, 1] * 2, "context_index": [0, 1] * 4, "episode": 0,
        ...                   "normalized_score": [0.9, 0.8, 0.7, 0.9, 0.1, 0.2, 0.3, 0.2]})
        >>> poi_report(t, variant="a", reps=100)[["variant_x", "variant_y", "poi"]].values.tolist()
        [['a', 'b', 1.0]]
    """
    rly, pd = require("rliable.library"), require("pandas")
    table = _prepare(table)
    if pairs is not None and variant is not None:
        raise ValueError("give either pairs=[(x, y), ...] or variant=x (with baselines=...), not both")
    if pairs is None:
        if variant is None:
            raise ValueError("poi_report needs pairs=[(x, y), ...] or variant=x")
        if baselines is None:
            baselines = sorted(set(table["variant"]) - {RANDOM_VARIANT, variant})
        pairs = [(variant, b) for b in _as_list(baselines, "baselines")]
    pairs = [tuple(p) for p in pairs]
    if not pairs or any(len(p) != 2 for p in pairs):
        raise ValueError(f"pairs must be a non-empty list of (x, y) variant names, got {pairs}")
    variants = list(dict.fromkeys(v for p in pairs for v in p))
    groups, built = _matrices(
        table, variants, regimes, tasks, modalities, score, reps, context_columns=context_columns, incomplete=incomplete
    )
    jobs = []
    for t, m, r in groups:
        for x, y in pairs:
            (mx, _, cx), (my, _, cy) = built[t, m, r, x], built[t, m, r, y]
            if cx != cy:
                if incomplete == "drop":
                    common = [c for c in cx if c in set(cy)]
                    if not common:
                        raise ValueError(f"{x!r} and {y!r} share no context in ({t}, {m}, {r})")
                    mx, my = mx[:, [cx.index(c) for c in common]], my[:, [cy.index(c) for c in common]]
                else:
                    only = sorted(set(cx) ^ set(cy), key=str)
                    raise ValueError(
                        f"{x!r} and {y!r} were evaluated on different contexts in ({t}, {m}, {r}): "
                        f"{only[:5]} appear for one only; PoI compares them context by context"
                    )
            jobs.append(((t, m, r, x, y), mx, my))
    rows = []
    for index, (key, mx, my) in enumerate(jobs):
        with _seeded_global_numpy(seed + index):
            point, interval = rly.get_interval_estimates(
                {"x": [mx, my]}, probability_of_improvement, reps=reps, confidence_interval_size=confidence
            )
        low, high = np.asarray(interval["x"]).reshape(2)
        rows.append(
            dict(
                zip(("task", "modality", "regime", "variant_x", "variant_y"), key, strict=True),
                poi=float(point["x"]),
                ci_low=float(low),
                ci_high=float(high),
                num_runs_x=mx.shape[0],
                num_runs_y=my.shape[0],
                num_contexts=mx.shape[1],
                reps=reps,
            )
        )
    return pd.DataFrame(rows)
