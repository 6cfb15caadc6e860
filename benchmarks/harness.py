"""The timing harness of the benchmark suite: interleaved rounds, medians, ratios, differences, load, JSON.

A benchmark hands :func:`interleaved_rounds` one callable per option; each round calls every option once, in
the same order (ABC ABC ...), so that a shared machine's load falls on all options alike. :func:`summarize`
gives each option's median wall-clock and process-CPU seconds and its ratio to a baseline measured in the
same run (:func:`per_round_ratios`: the median of the ratios within each round, steadier when the load
drifts). :func:`max_abs_difference` compares what two options computed (a faster path that computes
something else does not count). :func:`load_average` records the machine's load (``uptime``) before and
after; :func:`write_json` stores the result. A script's ``--json OUT`` (:func:`add_json_argument`) writes a
:class:`Record`: the script, its arguments, torch's version and threads, the load before and after, and each
table it printed. The goals the suite measures against are ``goals.GOALS`` (``python benchmarks/goals.py`` prints them).

>>> import time
>>> times = interleaved_rounds({"a": lambda: None, "b": lambda: time.sleep(0.002)}, rounds=3, warmup=0)
>>> [len(times[name]["wall"]) for name in ("a", "b")]
[3, 3]
>>> rows = summarize(times, baseline="a")
>>> rows["b"]["ratio_wall"] > 1, rows["a"]["ratio_wall"]
(True, 1.0)
"""

from __future__ import annotations

import argparse
import datetime
import json
import math
import os
import platform
import statistics
import subprocess
import sys
import time
from collections.abc import Callable, Iterable, Mapping
from pathlib import Path
from typing import TYPE_CHECKING

if TYPE_CHECKING:  # torch is not imported here: a benchmark of subprocesses or imports need not load it
    import torch

__all__ = [
    "interleaved_rounds",
    "summarize",
    "per_round_ratios",
    "add_json_argument",
    "Record",
    "max_abs_difference",
    "load_average",
    "write_json",
    "format_table",
]


def interleaved_rounds(
    fns: Mapping[str, Callable[[], object]], rounds: int, warmup: int = 1
) -> dict[str, dict[str, list[float]]]:
    """Calls every option once per round, in order, after ``warmup`` untimed calls each.

    Returns:
        ``{name: {"wall": [seconds per round], "cpu": [process CPU seconds per round]}}``.

    Raises:
        ValueError: ``rounds`` < 1 or ``warmup`` < 0.
    """
    if rounds < 1 or warmup < 0:
        raise ValueError(f"need rounds >= 1 and warmup >= 0, got rounds={rounds}, warmup={warmup}")
    for _ in range(warmup):
        for fn in fns.values():
            fn()
    times = {name: {"wall": [], "cpu": []} for name in fns}
    for _ in range(rounds):
        for name, fn in fns.items():
            w0, c0 = time.perf_counter(), time.process_time()
            fn()
            times[name]["cpu"].append(time.process_time() - c0)
            times[name]["wall"].append(time.perf_counter() - w0)
    return times


def summarize(times: Mapping[str, Mapping[str, list[float]]], baseline: str) -> dict[str, dict[str, float]]:
    """Median wall / CPU seconds of each option and the ratio ``median(option) / median(baseline)`` (> 1: slower).

    Raises:
        KeyError: ``baseline`` is not one of the timed options.
    """
    if baseline not in times:
        raise KeyError(f"baseline {baseline!r} was not timed; timed options are {sorted(times)}")
    medians = {
        name: {clock: statistics.median(values) for clock, values in clocks.items()} for name, clocks in times.items()
    }
    base = medians[baseline]
    return {
        name: {
            "median_wall": m["wall"],
            "median_cpu": m["cpu"],
            "ratio_wall": m["wall"] / base["wall"],
            "ratio_cpu": m["cpu"] / base["cpu"],
        }
        for name, m in medians.items()
    }


def per_round_ratios(
    times: Mapping[str, Mapping[str, list[float]]], baseline: str, clock: str = "wall"
) -> dict[str, float]:
    """The median over rounds of ``option / baseline`` within the same round (> 1: slower).

    Raises:
        KeyError: ``baseline`` is not one of the timed options, or ``clock`` is not one of their clocks.

    Examples:
        >>> per_round_ratios({"a": {"wall": [1.0, 2.0, 4.0]}, "b": {"wall": [2.0, 4.0, 4.0]}}, baseline="a")
        {'a': 1.0, 'b': 2.0}
    """
    if baseline not in times:
        raise KeyError(f"baseline {baseline!r} was not timed; timed options are {sorted(times)}")
    if clock not in times[baseline]:
        raise KeyError(f"clock {clock!r} was not recorded; recorded clocks are {sorted(times[baseline])}")
    base = times[baseline][clock]
    return {
        name: statistics.median(value / ref for value, ref in zip(clocks[clock], base, strict=True))
        for name, clocks in times.items()
    }


def max_abs_difference(reference: Mapping[str, torch.Tensor], other: Mapping[str, torch.Tensor]) -> dict[str, float]:
    """Largest absolute and relative (to the reference tensor's largest magnitude) difference over shared keys.

    Returns:
        ``{"abs": ..., "rel": ..., "compared": n, "missing": [keys of reference absent from other]}``;
        a key whose shapes differ counts as ``inf``.

    Examples:
        >>> import torch
        >>> d = max_abs_difference({"x": torch.tensor([1.0, 2.0])}, {"x": torch.tensor([1.0, 2.5])})
        >>> d["abs"], d["rel"], d["missing"]
        (0.5, 0.25, [])
    """
    worst_abs = worst_rel = 0.0
    missing = []
    for key, ref in reference.items():
        if key not in other or other[key] is None or ref is None:
            if (ref is None) != (other.get(key) is None):
                missing.append(key)
            continue
        value = other[key]
        if value.shape != ref.shape:
            return {"abs": math.inf, "rel": math.inf, "compared": len(reference), "missing": missing}
        diff = (value.detach().double() - ref.detach().double()).abs().max().item() if ref.numel() else 0.0
        scale = ref.detach().double().abs().max().item() if ref.numel() else 0.0
        worst_abs = max(worst_abs, diff)
        worst_rel = max(worst_rel, diff / scale if scale > 0 else (0.0 if diff == 0 else math.inf))
    return {"abs": worst_abs, "rel": worst_rel, "compared": len(reference) - len(missing), "missing": missing}


def load_average() -> dict[str, object]:
    """The machine's load: ``os.getloadavg()`` and the ``uptime`` line (``None`` where unavailable)."""
    try:
        line = subprocess.run(["uptime"], capture_output=True, text=True, timeout=5).stdout.strip()
    except (OSError, subprocess.SubprocessError):
        line = None
    return {"loadavg": list(os.getloadavg()), "uptime": line, "cpus": os.cpu_count()}


def write_json(path: str | os.PathLike, payload: object) -> Path:
    """Writes ``payload`` as indented JSON (``inf`` / ``nan`` as strings, so the file stays valid JSON)."""

    def clean(value):
        if isinstance(value, float) and not math.isfinite(value):
            return str(value)
        if isinstance(value, Mapping):
            return {str(k): clean(v) for k, v in value.items()}
        if isinstance(value, (list, tuple)):
            return [clean(v) for v in value]
        return value

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(clean(payload), indent=2, default=str) + "\n")
    return path


def add_json_argument(parser: argparse.ArgumentParser) -> None:
    """Adds the suite's ``--json OUT`` option (default ``None``: nothing written) to a script's parser."""
    parser.add_argument(
        "--json",
        metavar="OUT",
        default=None,
        help="also write what is printed, the arguments and the machine's load before and after to OUT (JSON)",
    )


class Record:
    """What one run of a benchmark writes with ``--json``: the script, its arguments, the machine, its tables.

    The load is read when the record is made (``load_before``) and again when it is written (``load_after``).
    Each :meth:`add` stores one printed table under its name; :meth:`add_timing` stores a table of
    :func:`summarize` with the per-round seconds it came from.

    Examples:
        >>> import json, tempfile
        >>> record = Record("bench_x.py", {"rounds": 3})
        >>> times = {"old": {"wall": [2.0, 2.0, 2.0], "cpu": [1.0] * 3}, "new": {"wall": [1.0] * 3, "cpu": [1.0] * 3}}
        >>> record.add_timing("update", times, baseline="old")["new"]["ratio_wall"]
        0.5
        >>> with tempfile.TemporaryDirectory() as folder:
        ...     saved = json.loads(record.write(f"{folder}/x.json").read_text())
        >>> saved["benchmark"], saved["args"], sorted(saved["tables"]["update"])
        ('bench_x.py', {'rounds': 3}, ['baseline', 'rows', 'times'])
        >>> "load_before" in saved and "load_after" in saved
        True
    """

    def __init__(self, benchmark: str, args: argparse.Namespace | Mapping[str, object] | None = None):
        arguments = vars(args) if isinstance(args, argparse.Namespace) else dict(args or {})
        torch = sys.modules.get("torch")  # the versions of a benchmark that loaded torch; None otherwise
        self.payload: dict[str, object] = {
            "benchmark": benchmark,
            "argv": sys.argv[1:],
            "args": arguments,
            "started": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
            "python": platform.python_version(),
            "torch": torch.__version__ if torch else None,
            "torch_threads": torch.get_num_threads() if torch else None,
            "omp_num_threads": os.environ.get("OMP_NUM_THREADS"),
            "load_before": load_average(),
            "tables": {},
        }

    @property
    def tables(self) -> dict[str, object]:
        return self.payload["tables"]

    def add(self, name: str, rows: object, **info: object) -> object:
        """Stores ``rows`` (any JSON-able value: a list of row dicts, a dict of options) as table ``name``."""
        if name in self.tables:
            raise ValueError(f"table {name!r} is already in the record; tables so far: {sorted(self.tables)}")
        self.tables[name] = {"rows": rows, **info}
        return rows

    def add_timing(
        self, name: str, times: Mapping[str, Mapping[str, list[float]]], baseline: str, **info: object
    ) -> dict[str, dict[str, float]]:
        """Stores and returns ``summarize(times, baseline)``, with ``times`` (every round's seconds) beside it."""
        rows = summarize(times, baseline)
        self.add(name, rows, baseline=baseline, times={k: dict(v) for k, v in times.items()}, **info)
        return rows

    def write(self, path: str | os.PathLike | None) -> Path | None:
        """Reads the load again and writes the record to ``path`` (nothing when ``path`` is ``None``)."""
        if path is None:
            return None
        self.payload["load_after"] = load_average()
        self.payload["finished"] = datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds")
        return write_json(path, self.payload)


def format_table(rows: Iterable[Mapping[str, object]], columns: Iterable[tuple[str, str, str]]) -> str:
    """A plain-text table: ``columns`` are ``(key, header, format spec)``; a missing value prints as ``-``.

    Examples:
        >>> print(format_table([{"n": "a", "x": 1.5}, {"n": "b"}], [("n", "name", ""), ("x", "x", ".2f")]))
        name    x
        a    1.50
        b       -
    """
    columns = list(columns)
    rows = list(rows)
    cells = [[header for _, header, _ in columns]]
    for row in rows:
        line = []
        for key, _, spec in columns:
            value = row.get(key)
            line.append("-" if value is None else format(value, spec) if spec else str(value))
        cells.append(line)
    widths = [max(len(line[i]) for line in cells) for i in range(len(columns))]
    return "\n".join(
        " ".join(
            cell.ljust(w) if i == 0 else cell.rjust(w) for i, (cell, w) in enumerate(zip(line, widths, strict=True))
        )
        for line in cells
    )
