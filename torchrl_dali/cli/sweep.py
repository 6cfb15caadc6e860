"""Launch many runs of torchrl-dali train: seeds x variants x context settings (x modalities).

    torchrl-dali sweep --task walker-walk --variants dali-s-x dreamer-dr --seeds 0 1 2 \\
        --contexts single_0 double --preset cpu --launcher local --jobs 1
    torchrl-dali sweep ... --launcher submitit --partition gpu --timeout-min 2880 --gpus 1
    torchrl-dali sweep ... --launcher ray --address auto --cpus-per-run 2
    torchrl-dali sweep ... --dry-run           # print the commands only

Every run gets its own directory ``<sweep-dir>/<task>_<variant>_<modality>_<contexts>_s<seed>``
and is started with ``--auto-resume``: launching the same sweep again (or a cluster
requeueing a preempted job) resumes the runs that have a checkpoint and skips the
finished ones. ``submitit`` and ``ray`` are imported only when asked for; neither is a
dependency of torchrl_dali (``pip install submitit`` / ``pip install ray``).
"""

from __future__ import annotations

import argparse
import itertools
import json
import subprocess
import sys
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

from torchrl_dali._optional import require
from torchrl_dali.cli._args import threads
from torchrl_dali.training.config import make_config

# The training command, run with this interpreter (a checkout or an installed package alike).
TRAIN = ["-m", "torchrl_dali.cli.train"]


def parse_args(argv=None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(prog="torchrl-dali sweep", description=__doc__.split("\n\n")[0])
    parser.add_argument("--task", default="ball_in_cup-catch")
    parser.add_argument("--variants", nargs="+", default=["dali-s-x"])
    parser.add_argument("--seeds", nargs="+", type=int, default=[0])
    parser.add_argument("--contexts", nargs="+", default=["double"])
    parser.add_argument("--modalities", nargs="+", default=["featurized"])
    parser.add_argument("--preset", default="paper")
    parser.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE")
    parser.add_argument("--sweep-dir", default="runs/sweep")
    parser.add_argument("--launcher", choices=["local", "submitit", "ray"], default="local")
    parser.add_argument("--jobs", type=int, default=1, help="local: runs at a time")
    parser.add_argument("--threads", type=threads, default=1, help="torch threads per run (default 1)")
    parser.add_argument("--partition", default=None, help="submitit: Slurm partition")
    parser.add_argument("--timeout-min", type=int, default=60 * 48, help="submitit: job time limit")
    parser.add_argument("--gpus", type=int, default=0, help="submitit: GPUs per run")
    parser.add_argument("--cpus-per-run", type=int, default=2, help="submitit / ray: CPUs per run")
    parser.add_argument("--address", default=None, help="ray: cluster address (None: a local Ray)")
    parser.add_argument("--dry-run", action="store_true")
    return parser.parse_args(argv)


def runs(args) -> list[tuple[Path, list[str]]]:
    """``(run_dir, command)`` per combination, each config validated first (bad input fails before launching)."""
    result = []
    for variant, contexts, modality, seed in itertools.product(
        args.variants, args.contexts, args.modalities, args.seeds
    ):
        make_config(
            variant,
            args.task,
            modality=modality,
            contexts=contexts,
            preset=args.preset,
            seed=seed,
            overrides=args.overrides,
        )
        run_dir = Path(args.sweep_dir) / f"{args.task}_{variant}_{modality}_{contexts}_s{seed}"
        command = [
            sys.executable,
            *TRAIN,
            "--variant",
            variant,
            "--task",
            args.task,
            "--modality",
            modality,
            "--contexts",
            contexts,
            "--seed",
            str(seed),
            "--preset",
            args.preset,
            "--run-dir",
            str(run_dir),
            "--auto-resume",
            "--threads",
            str(args.threads),
        ]
        for item in args.overrides:
            command += ["--set", item]
        result.append((run_dir, command))
    return result


def finished(run_dir: Path) -> bool:
    summary = run_dir / "summary.json"
    return summary.is_file() and json.loads(summary.read_text()).get("finished", False)


def run_local(command: list[str], run_dir: Path) -> int:
    run_dir.mkdir(parents=True, exist_ok=True)
    with open(run_dir / "stdout.log", "a") as log:
        return subprocess.run(command, stdout=log, stderr=subprocess.STDOUT).returncode


def main(argv=None) -> int:
    args = parse_args(argv)
    try:
        if args.launcher != "local" and not args.dry_run:
            require(args.launcher)  # fail before anything else when the launcher is not installed
        todo = [(d, c) for d, c in runs(args) if not finished(d)]
    except (ValueError, ImportError) as error:
        print(f"error: {error}", file=sys.stderr)
        return 2
    print(f"{len(todo)} runs to launch with {args.launcher} ({args.sweep_dir})")
    if args.dry_run:
        for _, command in todo:
            print(" ".join(command))
        return 0
    if args.launcher == "local":
        with ThreadPoolExecutor(max_workers=max(1, args.jobs)) as pool:
            codes = list(pool.map(lambda item: run_local(item[1], item[0]), todo))
        failed = [str(d) for (d, _), code in zip(todo, codes, strict=True) if code]
        print(f"done: {len(todo) - len(failed)} ok, {len(failed)} failed {failed}")
        return 1 if failed else 0
    if args.launcher == "submitit":
        submitit = require("submitit")
        executor = submitit.AutoExecutor(folder=str(Path(args.sweep_dir) / "submitit"))
        params = dict(
            timeout_min=args.timeout_min, cpus_per_task=args.cpus_per_run, gpus_per_node=args.gpus, name="torchrl_dali"
        )
        if args.partition:
            params["slurm_partition"] = args.partition
        executor.update_parameters(**params)
        with executor.batch():
            jobs = [executor.submit(submitit.helpers.CommandFunction(command)) for _, command in todo]
        print("submitted:", " ".join(job.job_id for job in jobs))
        return 0
    ray = require("ray")
    ray.init(address=args.address)

    @ray.remote(num_cpus=args.cpus_per_run, num_gpus=args.gpus)
    def remote(command: list[str]) -> int:
        return subprocess.run(command).returncode

    codes = ray.get([remote.remote(command) for _, command in todo])
    print(f"done: {sum(c == 0 for c in codes)} ok, {sum(c != 0 for c in codes)} failed")
    return 1 if any(codes) else 0


if __name__ == "__main__":
    sys.exit(main())
