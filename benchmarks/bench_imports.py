"""CPU seconds of importing the CLI with the installed bytecode and without it (why `.ci/run` lets pip compile).

With ``PYTHONDONTWRITEBYTECODE=1`` and no ``.pyc`` files, every Python process compiles the modules it
imports from source again; every test subprocess (and every `torchrl-dali` call) pays that. The
"without" rows point ``PYTHONPYCACHEPREFIX`` at an empty folder, so Python finds no bytecode and, with
``PYTHONDONTWRITEBYTECODE=1``, writes none.

    python benchmarks/bench_imports.py [--repeats 3] [--module torchrl_dali.cli.train]
"""

from __future__ import annotations

import argparse
import os
import resource
import statistics
import subprocess
import sys
import tempfile


def child_cpu_seconds(module: str, env: dict) -> float:
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    subprocess.run([sys.executable, "-c", f"import {module}"], env=env, check=True)
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    return (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--module", default="torchrl_dali.cli.train")
    parser.add_argument("--repeats", type=int, default=3)
    args = parser.parse_args(argv)
    base = dict(os.environ, PYTHONDONTWRITEBYTECODE="1")
    base.pop("PYTHONPYCACHEPREFIX", None)
    with tempfile.TemporaryDirectory() as empty:
        without = dict(base, PYTHONPYCACHEPREFIX=empty)
        rows = {"with bytecode": [], "without bytecode": []}
        for _ in range(args.repeats):  # interleaved, so that a change of load hits both alike
            rows["with bytecode"].append(child_cpu_seconds(args.module, base))
            rows["without bytecode"].append(child_cpu_seconds(args.module, without))
    print(f"import {args.module}: CPU seconds (user + system), median of {args.repeats}; load {os.getloadavg()[0]:.1f}")
    for name, times in rows.items():
        print(f"  {name:17s} {statistics.median(times):6.2f} s  ({', '.join(f'{t:.2f}' for t in times)})")
    ratio = statistics.median(rows["without bytecode"]) / statistics.median(rows["with bytecode"])
    print(f"  without / with: {ratio:.2f}x")
    return 0


if __name__ == "__main__":
    sys.exit(main())
