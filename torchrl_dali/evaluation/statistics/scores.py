"""The tidy results table of a zero-shot evaluation (one row per episode), its normalisation and its files.

``normalized_score = (return - random) / (reference - random)``, ``random`` the mean random-policy return under
the same context, ``reference`` 1000 or per-context expert returns. :class:`ResultsLog` writes rows as they come,
so an interrupted evaluation resumes. The table is a :class:`pandas.DataFrame` (the ``eval`` extra).
"""

from __future__ import annotations

import json
import math
import os
from collections.abc import Iterable, Mapping, Sequence
from pathlib import Path
from typing import Any

from torchrl_dali._optional import require
from torchrl_dali.envs.contexts import REGIMES, TASKS, feature_names, regime, validate_context
from torchrl_dali.envs.factory import MODALITIES
from torchrl_dali.evaluation.statistics.table_files import read_table_text, resolve_table, table_suffix

__all__ = [
    "REQUIRED_COLUMNS",
    "SCORE_COLUMN",
    "RANDOM_VARIANT",
    "RESUME_KEY",
    "DEFAULT_REFERENCE",
    "result_row",
    "episode_rows",
    "grid_index",
    "results_table",
    "context_columns",
    "random_returns",
    "normalize_scores",
    "write_results",
    "read_results",
    "ResultsLog",
    "completed_episodes",
]

#: Columns every row has (the context feature columns come on top, one per feature of the row's task).
REQUIRED_COLUMNS = ("variant", "seed", "task", "modality", "regime", "context_index", "episode", "return")
#: The normalised score written by :func:`normalize_scores`.
SCORE_COLUMN = "normalized_score"
#: The variant name of the uniform-random policy rows.
RANDOM_VARIANT = "random"
#: The columns that identify an evaluated episode for resuming (within one task and modality).
RESUME_KEY = ("variant", "seed", "context_index", "episode")
#: The reference return of DeepMind Control tasks (their maximum).
DEFAULT_REFERENCE = 1000.0

_IDENTITY = ("variant", "seed", "task", "modality", "context_index", "episode")
_ALL_FEATURES = tuple(dict.fromkeys(f.name for features in TASKS.values() for f in features))
_GRID_INDEX: dict[str, dict[tuple, int]] = {}


def result_row(
    *,
    variant: str,
    seed: int,
    task: str,
    modality: str,
    context: Mapping[str, float],
    context_index: int,
    episode: int,
    episode_return: float,
    **extra: Any,
) -> dict[str, Any]:
    """One validated row of the results table (plain Python, no pandas needed).

    The context is completed with the task's defaults and checked for physical values; the regime is derived
    from it. Pass the evaluated set's exact values, not float32 read-backs from the env: random and reference
    returns are matched by context values rounded to 9 digits (:func:`episode_rows` snaps grid contexts).

    ``variant`` is the agent's name or ``"random"``, ``seed`` its training seed, ``context`` the (possibly
    partial) physical context, ``context_index`` its index in the evaluated set; ``**extra`` are more columns
    (e.g. ``train_set="double"``). Bad values raise a ``ValueError`` naming them.

    Examples:
        >>> row = result_row(variant="dali-s", seed=0, task="walker-walk", modality="featurized",
        ...                  context={"gravity": 2.45}, context_index=3, episode=0, episode_return=512.0)
        >>> row["regime"], row["actuator_strength"], row["return"]
        ('extrapolate', 1.0, 512.0)
    """
    if modality not in MODALITIES:
        raise ValueError(f"unknown modality {modality!r}; allowed modalities are {list(MODALITIES)}")
    if not isinstance(variant, str) or not variant:
        raise ValueError(f"variant must be a non-empty string, got {variant!r}")
    context = validate_context(task, context)
    for name, value in (("seed", seed), ("context_index", context_index), ("episode", episode)):
        if isinstance(value, bool) or int(value) != value or (name != "seed" and value < 0):
            raise ValueError(f"{name} must be a {'non-negative ' if name != 'seed' else ''}integer, got {value!r}")
    episode_return = float(episode_return)
    if not math.isfinite(episode_return):
        raise ValueError(f"episode_return must be finite, got {episode_return!r}")
    clash = sorted(set(extra) & (set(REQUIRED_COLUMNS) | set(_ALL_FEATURES)))
    if clash:
        raise ValueError(f"extra columns {clash} clash with the table's own columns")
    row: dict[str, Any] = {"variant": variant, "seed": int(seed), "task": task, "modality": modality, **context}
    row.update(regime=regime(task, context), context_index=int(context_index), episode=int(episode))
    row["return"] = episode_return
    return {**row, **extra}


def grid_index(task: str, context: Mapping[str, float]) -> int:
    """The index of ``context`` in the task's evaluation grid, values compared at 4 decimals (float32 read-backs
    match); a ``ValueError`` off the grid.
    """
    table = _GRID_INDEX.get(task)
    if table is None:
        from torchrl_dali.envs.contexts import ContextSet

        grid = ContextSet.evaluation_grid(task)
        table = _GRID_INDEX[task] = {_grid_key(c): i for i, c in enumerate(grid)}
    key = _grid_key(validate_context(task, context))
    if key not in table:
        raise ValueError(f"context {dict(context)} is not on the evaluation grid of {task!r}: pass context indices")
    return table[key]


def _grid_key(context: Mapping[str, float]) -> tuple:
    return tuple(round(float(v), 4) for v in context.values())


def episode_rows(
    *,
    variant: str,
    seed: int,
    task: str,
    modality: str,
    contexts: Sequence[Mapping[str, float]],
    returns: Sequence[Sequence[float]],
    context_indices: Sequence[int] | str = "grid",
    first_episode: int = 0,
    **extra: Any,
) -> list[dict[str, Any]]:
    """Rows for the returns of several episodes under each of several contexts (any evaluation loop's output).

    ``returns[k]`` are the returns under ``contexts[k]``, the first of episode ``first_episode``;
    ``context_indices``: ``"grid"`` (:func:`grid_index`, the grid's exact values replacing the given ones),
    ``"position"`` (``k``) or one index per context; the other arguments are :func:`result_row`'s.
    """
    contexts, returns = list(contexts), list(returns)
    if len(contexts) != len(returns):
        raise ValueError(f"got {len(contexts)} contexts but {len(returns)} lists of returns: one list per context")
    if context_indices == "grid":
        from torchrl_dali.envs.contexts import ContextSet

        indices = [grid_index(task, c) for c in contexts]
        grid = ContextSet.evaluation_grid(task)
        contexts = [grid[i] for i in indices]  # the grid's exact values (a float32 0.3 is not the default 0.3)
    elif context_indices == "position":
        indices = list(range(len(contexts)))
    elif isinstance(context_indices, str):
        raise ValueError(f"context_indices must be 'grid', 'position' or a list of ints, got {context_indices!r}")
    else:
        indices = list(context_indices)
        if len(indices) != len(contexts):
            raise ValueError(f"got {len(indices)} context indices for {len(contexts)} contexts")
    common = dict(variant=variant, seed=seed, task=task, modality=modality, **extra)
    return [
        result_row(context=context, context_index=index, episode=first_episode + e, episode_return=value, **common)
        for context, index, values in zip(contexts, indices, returns, strict=True)
        for e, value in enumerate(values)
    ]


def context_columns(table) -> tuple[str, ...]:
    """The context feature columns present in a table (or a row), in the tasks' canonical order."""
    columns = table.keys() if isinstance(table, Mapping) else table.columns
    return tuple(name for name in _ALL_FEATURES if name in columns)


def results_table(rows, *, check_regimes: bool = True):
    """Validates rows (a DataFrame, or a list of dicts) and returns a canonical DataFrame.

    Checks the required and every task's feature columns (``KeyError``), known tasks, modalities and regimes,
    integer indices, finite returns, no episode twice and (``check_regimes``) each row's regime against its
    context (``ValueError``).
    """
    pd = require("pandas")
    table = rows.copy() if isinstance(rows, pd.DataFrame) else pd.DataFrame(list(rows))
    if table.empty:
        raise ValueError("the results table is empty")
    missing = [c for c in REQUIRED_COLUMNS if c not in table.columns]
    if missing:
        raise KeyError(f"the results table lacks the columns {missing}; required columns are {list(REQUIRED_COLUMNS)}")
    bad = sorted(set(table["task"]) - set(TASKS))
    if bad:
        raise ValueError(f"unknown tasks {bad} in the results table; allowed tasks are {sorted(TASKS)}")
    for task in table["task"].unique():
        lacking = [n for n in feature_names(task) if n not in table.columns]
        if lacking:
            raise KeyError(f"the results table has rows of task {task!r} but no context columns {lacking}")
    for column, plural, allowed in (("modality", "modalities", MODALITIES), ("regime", "regimes", REGIMES)):
        bad = sorted(set(table[column]) - set(allowed))
        if bad:
            raise ValueError(f"unknown {plural} {bad} in the results table; allowed {plural} are {list(allowed)}")
    for column in ("seed", "context_index", "episode"):
        values = pd.to_numeric(table[column], errors="coerce")
        if values.isna().any() or (values != values.round()).any():
            raise ValueError(f"column {column!r} must hold integers, got {table[column][values.isna()].tolist()[:3]}")
        table[column] = values.astype("int64")
    table["return"] = pd.to_numeric(table["return"], errors="coerce").astype("float64")
    if not table["return"].map(math.isfinite).all():
        raise ValueError("the results table has missing or non-finite returns")
    table["variant"] = table["variant"].astype(str)
    duplicated = table.duplicated(list(_IDENTITY))
    if duplicated.any():
        first = table.loc[duplicated, list(_IDENTITY)].iloc[0].to_dict()
        raise ValueError(f"{int(duplicated.sum())} duplicated episodes in the results table, e.g. {first}")
    if check_regimes:
        for task, group in table.groupby("task", sort=False):
            names = list(feature_names(task))
            for values, labels in group.groupby(names, sort=False)["regime"]:
                context = dict(zip(names, values if isinstance(values, tuple) else (values,), strict=True))
                expected = regime(task, {k: float(v) for k, v in context.items()})
                wrong = sorted(set(labels) - {expected})
                if wrong:
                    raise ValueError(
                        f"rows of task {task!r} with context {context} are labelled {wrong}, but that context is "
                        f"{expected!r}"
                    )
    first = [c for c in ("variant", "seed", "task", "modality") if c in table.columns]
    order = first + list(context_columns(table)) + ["regime", "context_index", "episode", "return"]
    return table[order + [c for c in table.columns if c not in order]].reset_index(drop=True)


def _context_keys(table, round_to: int = 9):
    """A hashable key per row: the task and its context values (rounded, so float noise still matches)."""
    keys = [None] * len(table)
    for task, index in table.groupby("task", sort=False).groups.items():
        names = list(feature_names(task))
        values = table.loc[index, names].astype(float).round(round_to).itertuples(index=False, name=None)
        for position, value in zip(table.index.get_indexer(index), values, strict=True):
            keys[position] = (task, *value)
    return keys


def random_returns(table):
    """Mean random-policy return per context: ``task``, the feature columns, ``random_return``, ``random_episodes``."""
    table = results_table(table, check_regimes=False)
    rand = table[table["variant"] == RANDOM_VARIANT]
    if rand.empty:
        raise ValueError(
            f"the results table has no rows of variant {RANDOM_VARIANT!r}: evaluate the random policy on the "
            f"same contexts (its returns are the zero of the normalised score)"
        )
    rand = rand.assign(_key=_context_keys(rand))
    out = rand.groupby("_key", sort=False).agg(random_return=("return", "mean"), random_episodes=("return", "size"))
    first = rand.drop_duplicates("_key").set_index("_key")[["task", *context_columns(rand)]]
    return first.join(out).reset_index(drop=True)


def _per_context(values, column: str, table, missing: str) -> list[float]:
    """``values[column]`` (a per-context table) matched to every row of ``table`` by context."""
    mapping = dict(zip(_context_keys(values.reset_index(drop=True)), values[column].astype(float), strict=True))
    keys = _context_keys(table)
    lacking = sorted({k for k in keys if k not in mapping}, key=str)
    if lacking:
        raise ValueError(missing.format(n=len(lacking), examples=lacking[:3]))
    return [mapping[k] for k in keys]


def _reference_returns(reference, table) -> list[float]:
    pd = require("pandas")
    if isinstance(reference, (int, float)):
        if not math.isfinite(reference):
            raise ValueError(f"the reference return must be finite, got {reference!r}")
        return [float(reference)] * len(table)
    ref = reference if isinstance(reference, pd.DataFrame) else pd.DataFrame(list(reference))
    lacking = [c for c in ["task", "reference_return"] if c not in ref.columns]
    if lacking:
        raise KeyError(
            f"the reference table lacks the columns {lacking}; it needs 'task', the context columns and "
            f"'reference_return'"
        )
    for task in ref["task"].unique():
        lacking = [n for n in feature_names(task) if n not in ref.columns]
        if lacking:
            raise KeyError(f"the reference table has rows of task {task!r} but no context columns {lacking}")
    keys = pd.Series(_context_keys(ref.reset_index(drop=True)))
    if keys.duplicated().any():
        raise ValueError(f"the reference table gives several returns for {keys[keys.duplicated()].iloc[0]}")
    return _per_context(
        ref, "reference_return", table, "no reference return for {n} evaluated contexts, e.g. {examples}"
    )


def normalize_scores(table, *, reference=DEFAULT_REFERENCE, random=None):
    """Adds ``random_return``, ``reference_return`` and ``normalized_score`` to every row.

    Args:
        table: the results table (rows of the agents and of the random policy, ``"random"``).
        reference: ``1000.0`` (default), another number, or per-context expert returns: a DataFrame / list of
            dicts with ``task``, the context columns and ``reference_return``.
        random: the per-context random returns (:func:`random_returns` of another table; default: this one's).

    Examples:
        >>> rows = [result_row(variant=v, seed=0, task="walker-walk", modality="featurized", context={},
        ...                    context_index=0, episode=0, episode_return=r)
        ...         for v, r in [("random", 40.0), ("dali-s", 520.0)]]
        >>> normalize_scores(results_table(rows))["normalized_score"].tolist()
        [0.0, 0.5]
    """
    table = results_table(table)
    rand = random_returns(table) if random is None else random
    table["random_return"] = _per_context(
        rand,
        "random_return",
        table,
        "no random-policy return for {n} evaluated contexts (task, context values), e.g. {examples}: evaluate "
        f"variant {RANDOM_VARIANT!r} on them",
    )
    table["reference_return"] = _reference_returns(reference, table)
    span = table["reference_return"] - table["random_return"]
    degenerate = span.abs() < 1e-9
    if degenerate.any():
        row = table.loc[degenerate].iloc[0]
        raise ValueError(
            f"the reference return equals the random return ({row['random_return']}) under context "
            f"{_context_keys(table.loc[degenerate])[0]}: the normalised score is undefined there"
        )
    table[SCORE_COLUMN] = (table["return"] - table["random_return"]) / span
    return table


def _json_value(value):
    if hasattr(value, "item"):  # numpy scalars
        value = value.item()
    return None if isinstance(value, float) and not math.isfinite(value) else value


def write_results(table, path: str | os.PathLike) -> Path:
    """Writes a results table as ``.csv``, ``.json`` (a list of records) or ``.jsonl`` (one record per line),
    floats exactly (shortest round-trip representation).
    """
    path = Path(path)
    pd = require("pandas")
    table = table if isinstance(table, pd.DataFrame) else pd.DataFrame(list(table))
    path.parent.mkdir(parents=True, exist_ok=True)
    if path.suffix == ".csv":
        table.to_csv(path, index=False)
    elif path.suffix in (".json", ".jsonl"):
        records = [{k: _json_value(v) for k, v in r.items()} for r in table.to_dict(orient="records")]
        with path.open("w") as f:
            if path.suffix == ".json":
                json.dump(records, f)
            else:
                f.writelines(json.dumps(r) + "\n" for r in records)
    else:
        raise ValueError(f"unknown results file type {path.suffix!r} of {str(path)!r}; use .csv, .json or .jsonl")
    return path


def read_results(path: str | os.PathLike, *, validate: bool = True):
    """Reads a table written by :func:`write_results` or :class:`ResultsLog` (``.csv``, ``.json``, ``.jsonl``),
    each perhaps gzip-compressed (either name finds it, see :mod:`~torchrl_dali.evaluation.statistics.table_files`)."""
    asked = Path(path)
    path = resolve_table(asked)
    pd = require("pandas")
    if not path.is_file():
        raise FileNotFoundError(f"no results file {str(asked)!r} (nor the same with or without .gz)")
    suffix = table_suffix(path)
    if suffix == ".csv":
        table = pd.read_csv(path, float_precision="round_trip")  # pandas infers the compression from .gz
    elif suffix == ".json":
        table = pd.DataFrame(json.loads(read_table_text(path)))
    elif suffix == ".jsonl":
        table = pd.DataFrame(_read_jsonl(path))
    else:
        raise ValueError(
            f"unknown results file type {suffix!r} of {str(path)!r}; use .csv, .json or .jsonl (each may end in .gz)"
        )
    return results_table(table) if validate else table


def _read_jsonl(path: Path) -> list[dict]:
    text = read_table_text(path)
    lines = text.split("\n")
    rows = []
    for number, line in enumerate(lines if text.endswith("\n") else lines[:-1], 1):  # a torn last line: dropped
        if not line.strip():
            continue
        try:
            rows.append(json.loads(line))
        except json.JSONDecodeError as error:
            raise ValueError(f"{str(path)!r} line {number} is not valid JSON: {error}") from None
    return rows


class ResultsLog:
    """An append-only JSON Lines file of result rows, for evaluations that resume.

    Every :meth:`append` validates its rows (:func:`result_row`'s checks), refuses an episode already in the
    log, writes complete lines and flushes them (``fsync=True``: to disk). Opening a log drops a last line torn
    by an interrupted write. A missing ``path`` beside a ``path.gz`` (committed compressed) starts as its
    decompressed copy, so an evaluation resumes from it.

    Examples:
        >>> import tempfile, os
        >>> path = os.path.join(tempfile.mkdtemp(), "results.jsonl")
        >>> log = ResultsLog(path)
        >>> log.append(result_row(variant="dali-s", seed=1, task="walker-walk", modality="featurized",
        ...                       context={}, context_index=0, episode=0, episode_return=900.0))
        >>> ResultsLog(path).completed()  # a new process, same file
        {('dali-s', 1, 0, 0)}
    """

    def __init__(self, path: str | os.PathLike, *, fsync: bool = False):
        self.path = Path(path)
        if self.path.suffix != ".jsonl":
            raise ValueError(f"a results log is a .jsonl file, got {str(self.path)!r}")
        self.fsync = fsync
        self.path.parent.mkdir(parents=True, exist_ok=True)
        packed = resolve_table(self.path)
        if packed != self.path and packed.is_file():  # committed compressed: appends go to plain text
            self.path.write_text(read_table_text(packed))
        if self.path.exists():
            with self.path.open("rb+") as f:  # drop a torn last line
                data = f.read()
                if data and not data.endswith(b"\n"):
                    f.truncate(data.rfind(b"\n") + 1)
            self._rows = _read_jsonl(self.path)
        else:
            self.path.touch()
            self._rows = []
        self._identities = {self._identity(r) for r in self._rows}

    @staticmethod
    def _identity(row: Mapping[str, Any]) -> tuple:
        return tuple(row[c] for c in _IDENTITY)

    @staticmethod
    def _check(row: Mapping[str, Any]) -> dict[str, Any]:
        missing = [c for c in REQUIRED_COLUMNS if c not in row]
        if missing:
            raise KeyError(f"result row lacks the columns {missing}: build rows with result_row(...)")
        task = row["task"]
        context = {n: row[n] for n in feature_names(task) if n in row}
        extra = {k: v for k, v in row.items() if k not in REQUIRED_COLUMNS and k not in _ALL_FEATURES}
        extra.pop(SCORE_COLUMN, None)
        identity = {k: row[k] for k in _IDENTITY}
        checked = result_row(context=context, episode_return=row["return"], **identity, **extra)
        if checked["regime"] != row["regime"]:
            raise ValueError(f"row labelled {row['regime']!r} but its context {context} is {checked['regime']!r}")
        return checked

    def append(self, rows: Mapping[str, Any] | Iterable[Mapping[str, Any]]) -> None:
        """Validates and appends one row or several (all or none: a bad row writes nothing)."""
        rows = [rows] if isinstance(rows, Mapping) else list(rows)
        checked, new = [], set()
        for row in rows:
            row = self._check(row)
            identity = self._identity(row)
            if identity in self._identities or identity in new:
                episode = dict(zip(_IDENTITY, identity, strict=True))
                raise ValueError(f"episode {episode} is already in {str(self.path)!r}")
            new.add(identity)
            checked.append({k: _json_value(v) for k, v in row.items()})
        with self.path.open("a") as f:
            f.writelines(json.dumps(r) + "\n" for r in checked)
            f.flush()
            if self.fsync:
                os.fsync(f.fileno())
        self._rows += checked
        self._identities |= new

    def __len__(self) -> int:
        return len(self._rows)

    def rows(self) -> list[dict[str, Any]]:
        """The rows written so far (copies)."""
        return [dict(r) for r in self._rows]

    def read(self):
        """The log as a validated results table (DataFrame)."""
        return results_table(self._rows)

    def completed(self, **filters) -> set[tuple]:
        """:func:`completed_episodes` of the log (``task``, ``modality``, ``variant``, ``seed``, ``key``)."""
        return completed_episodes(self._rows, **filters)


def completed_episodes(
    source,
    *,
    task: str | None = None,
    modality: str | None = None,
    variant: str | None = None,
    seed: int | None = None,
    key: Sequence[str] = RESUME_KEY,
) -> set[tuple]:
    """The ``key`` tuples present in a results log / file (a missing file has none) / table / list of rows,
    optionally filtered; a ``ValueError`` for rows of several tasks or modalities that ``key`` does not tell
    apart."""
    if isinstance(source, ResultsLog):
        rows = source.rows()
    elif isinstance(source, (str, os.PathLike)):
        path = resolve_table(source)
        if not path.exists():
            return set()
        jsonl = table_suffix(path) == ".jsonl"
        rows = _read_jsonl(path) if jsonl else read_results(path, validate=False).to_dict("records")
    elif hasattr(source, "to_dict"):
        rows = source.to_dict("records")
    else:
        rows = list(source)
    filters = {"task": task, "modality": modality, "variant": variant, "seed": seed}
    rows = [r for r in rows if all(v is None or r[k] == v for k, v in filters.items())]
    for column in ("task", "modality"):
        if column not in key and len({r[column] for r in rows}) > 1:
            raise ValueError(
                f"the rows hold several values of {column!r} ({sorted({r[column] for r in rows})}); pass "
                f"{column}=... or add {column!r} to key"
            )
    return {tuple(_json_value(r[k]) for k in key) for r in rows}
