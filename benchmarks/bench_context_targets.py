"""End-only vs all-step context targets for the χ variants: ``fd_targets`` / ``cross_targets``.

Algorithm 2 (and 4) states L_FD and L_cross at the end of the K + 1-step segment (``"end"``:
one target per sequence, 16 per update with B = 16); the authors' code takes both at every step
of the sample (``"all"``: 16 x (L - 1)). This trains one DALI-S-χ run per setting from the same
seed (same data up to where the policies part) and fits the context-identifiability probe
(``torchrl-dali analyse probe --quick``) on each: R² of ĉ (the trained K) and of h_t per split
(``fit``: the training contexts the probe is fit on; the others held out), window level, mean over
factors, and ĉ's held-out Interpolate R² of ``all`` next to ``end``.

The measurement that decides the default is a trained agent (``--preset paper``, or ``cpu`` with
many more steps); the short run only checks the pipeline::

    OMP_NUM_THREADS=1 python benchmarks/bench_context_targets.py --preset test --steps 400      # ~ minutes
    OMP_NUM_THREADS=2 python benchmarks/bench_context_targets.py --preset cpu --steps 50000 \\
        --task ball_in_cup-catch --contexts double                                               # hours

Settings: ``--settings end,end all,all`` (``fd,cross`` pairs; default both plain readings).
"""

from __future__ import annotations

import argparse
import csv
import tempfile
import time
from pathlib import Path

import torch

from torchrl_dali.cli import analyse
from torchrl_dali.training.config import make_config
from torchrl_dali.training.loop import Training


def train(args, fd: str, cross: str, run_dir: Path) -> float:
    overrides = [f"total_steps={args.steps}", f"agent.fd_targets={fd}", f"agent.cross_targets={cross}"]
    overrides += ["eval_every=0", "logger=none", "progress=false"] + list(args.overrides)
    cfg = make_config(
        args.variant, args.task, preset=args.preset, contexts=args.contexts, seed=args.seed, overrides=overrides
    )
    torch.manual_seed(args.seed)
    start = time.monotonic()
    Training(cfg, run_dir).run()
    return time.monotonic() - start


def probe(run_dir: Path, out: Path, seed: int) -> dict[tuple[str, str], float]:
    """R² per (feature, split) at the window level, mean over factors, from ``analyse probe --quick``."""
    status = analyse.main(["probe", str(run_dir), "--out", str(out), "--quick", "--seed", str(seed)])
    if status:
        raise RuntimeError(f"analyse probe exited with status {status}")
    scores = {}
    with open(out / "probe.csv") as f:
        for row in csv.DictReader(f):
            window = row["window"]
            trained = row["feature"] == "belief" or int(float(window)) == max_window(out)
            if row["level"] == "window" and row["factor"] == "mean" and trained:
                scores[(row["feature"], row["split"])] = float(row["r2"])
    return scores


def max_window(out: Path) -> int:
    with open(out / "probe.csv") as f:
        return max(int(float(r["window"])) for r in csv.DictReader(f) if r["feature"] == "c_hat")


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--variant", default="dali-s-x")
    parser.add_argument("--task", default="ball_in_cup-catch")
    parser.add_argument("--contexts", default="double")
    parser.add_argument("--preset", default="cpu")
    parser.add_argument("--steps", type=int, default=2500, help="env steps per run")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--settings", nargs="+", default=["end,end", "all,all"], help="fd_targets,cross_targets")
    parser.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE")
    parser.add_argument("--out", default=None, help="where the runs go (default: a temporary folder)")
    args = parser.parse_args()
    root = Path(args.out or tempfile.mkdtemp(prefix="bench_context_targets_"))
    results = {}
    for setting in args.settings:
        fd, cross = setting.split(",")
        run_dir = root / f"fd_{fd}_cross_{cross}"
        seconds = train(args, fd, cross, run_dir)
        results[setting] = (probe(run_dir, run_dir / "probe", args.seed), seconds)
    splits = sorted({split for scores, _ in results.values() for _, split in scores})
    print(f"{args.variant} on {args.task} ({args.contexts}), preset {args.preset}, {args.steps} env steps, ", end="")
    print(f"seed {args.seed}")
    print(f"{'fd,cross':10s} {'train s':>8s} " + " ".join(f"{'ĉ ' + s:>16s} {'h ' + s:>16s}" for s in splits))
    for setting, (scores, seconds) in results.items():
        cells = " ".join(
            f"{scores.get(('c_hat', s), float('nan')):16.3f} {scores.get(('belief', s), float('nan')):16.3f}"
            for s in splits
        )
        print(f"{setting:10s} {seconds:8.0f} {cells}")
    if "end,end" in results and "all,all" in results:
        key = next((k for k in (("c_hat", "holdout"), ("c_hat", "interpolate")) if k in results["end,end"][0]), None)
        if key is not None:
            end, every = results["end,end"][0][key], results["all,all"][0][key]
            print(f"ĉ R² ({key[1]}): all {every:.3f} vs end {end:.3f} (difference {every - end:+.3f})")
    print(f"runs in {root}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
