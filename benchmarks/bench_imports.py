"""CPU seconds of importing the CLI with bytecode and without it, and of compiling it (the choices of `.ci/run`).

With ``PYTHONDONTWRITEBYTECODE=1`` and no ``.pyc`` files, every Python process compiles the modules it
imports from source again; every test subprocess (and every `torchrl-dali` call) pays that. The
"without" rows point ``PYTHONPYCACHEPREFIX`` at an empty folder, so Python finds no bytecode and, with
``PYTHONDONTWRITEBYTECODE=1``, writes none.

``--compile-cost`` compares what compiling costs (in memory, nothing written): every ``.py`` file of the
environment's site-packages, as pip does at install by default, against only the modules the test suite
imports (``pytest --collect-only`` and the report libraries), as Python does at first import.

``--help-time`` times, in wall-clock seconds, what a user waits for ``torchrl-dali <command> --help`` against a
bare ``python -c pass`` and ``python -c "import torchrl"`` (what the help took when the commands imported
torchrl at the top), interleaved round by round, in the same run: the help should answer in about a second.

    python benchmarks/bench_imports.py [--repeats 3] [--module torchrl_dali.cli.train] [--compile-cost]
    python benchmarks/bench_imports.py --help-time [--repeats 5]

The cases alternate round by round (``harness.py``); ``--json OUT`` also writes every round, the medians and
the load. The quickest run: ``--help-time --repeats 1``.
"""

from __future__ import annotations

import argparse
import os
import resource
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import harness


def child_cpu_seconds(module: str, env: dict) -> float:
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    subprocess.run([sys.executable, "-c", f"import {module}"], env=env, check=True)
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    return (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)


def help_time(repeats: int, record: harness.Record) -> None:
    """Wall seconds of ``--help`` of every command against a bare interpreter and an import of torchrl."""
    env = dict(os.environ)
    python = [sys.executable]
    cases = {
        "python -c pass": [*python, "-c", "pass"],
        "torchrl-dali --help": [*python, "-m", "torchrl_dali", "--help"],
        **{f"torchrl-dali {c} --help": [*python, "-m", "torchrl_dali", c, "--help"] for c in ("train", "analyse")},
        "python -c 'import torchrl'": [*python, "-c", "import torchrl"],
    }
    fns = {
        name: (lambda argv=argv: subprocess.run(argv, env=env, check=True, stdout=subprocess.DEVNULL))
        for name, argv in cases.items()
    }
    # one untimed round warms the file cache (and writes bytecode); then interleaved, so that a change of load
    # hits every case alike
    rounds = harness.interleaved_rounds(fns, repeats, warmup=1)
    rows = record.add_timing("help", rounds, baseline="python -c pass")
    print(f"wall seconds, median of {repeats}; load {os.getloadavg()[0]:.1f}, {os.cpu_count()} cores")
    for name, row in rows.items():
        print(f"  {name:28s} {row['median_wall']:6.2f} s  ({row['ratio_wall']:5.1f}x python -c pass)")


def compile_seconds(files) -> tuple[int, float]:
    """(files compiled, CPU seconds) of compiling ``files`` in memory; unreadable or invalid files are skipped."""
    start, count = time.process_time(), 0
    for path in files:
        try:
            compile(Path(path).read_bytes(), str(path), "exec", dont_inherit=True)
            count += 1
        except (OSError, SyntaxError, ValueError):
            pass
    return count, time.process_time() - start


def compile_cost(record: harness.Record) -> None:
    import contextlib
    import io
    import sysconfig

    import pytest

    site = Path(sysconfig.get_paths()["purelib"])
    with contextlib.redirect_stdout(io.StringIO()):
        pytest.main(["--collect-only", "-q", "-p", "no:cacheprovider", "-n", "0"])
    import matplotlib.pyplot  # noqa: F401  (the reports import them)
    import pandas  # noqa: F401

    imported = {m.__file__ for m in list(sys.modules.values()) if (getattr(m, "__file__", None) or "").endswith(".py")}
    print(f"compiling in memory (load {os.getloadavg()[0]:.1f}):")
    sets = {f"every .py in {site}": sorted(site.rglob("*.py")), "the modules the tests import": sorted(imported)}
    for name, files in sets.items():
        count, seconds = compile_seconds(files)
        print(f"  {name}: {count} files, {seconds:.1f} CPU s")
        record.add(f"compile: {name}", {"files": count, "cpu_s": seconds})


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--module", default="torchrl_dali.cli.train")
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument(
        "--compile-cost", action="store_true", help="also time compiling site-packages against what the tests import"
    )
    parser.add_argument("--help-time", action="store_true", help="time the commands' --help against python -c pass")
    harness.add_json_argument(parser)
    args = parser.parse_args(argv)
    record = harness.Record("bench_imports.py", args)
    if args.help_time:
        help_time(args.repeats, record)
        record.write(args.json)
        return 0
    base = dict(os.environ, PYTHONDONTWRITEBYTECODE="1")
    base.pop("PYTHONPYCACHEPREFIX", None)
    with tempfile.TemporaryDirectory() as empty:
        without = dict(base, PYTHONPYCACHEPREFIX=empty)
        rows = {"with bytecode": [], "without bytecode": []}  # the children's CPU seconds, the measure here
        envs = {"with bytecode": base, "without bytecode": without}
        fns = {name: (lambda name=name: rows[name].append(child_cpu_seconds(args.module, envs[name]))) for name in rows}
        rounds = harness.interleaved_rounds(fns, args.repeats, warmup=0)  # interleaved: a change of load hits both
    print(f"import {args.module}: CPU seconds (user + system), median of {args.repeats}; load {os.getloadavg()[0]:.1f}")
    for name, times in rows.items():
        print(f"  {name:17s} {statistics.median(times):6.2f} s  ({', '.join(f'{t:.2f}' for t in times)})")
    ratio = statistics.median(rows["without bytecode"]) / statistics.median(rows["with bytecode"])
    print(f"  without / with: {ratio:.2f}x")
    record.add_timing("import", rounds, baseline="with bytecode", child_cpu=rows, child_cpu_ratio=ratio)
    if args.compile_cost:
        compile_cost(record)
    record.write(args.json)
    return 0


if __name__ == "__main__":
    sys.exit(main())
