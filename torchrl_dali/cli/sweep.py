"""Launch many runs of torchrl-dali train: seeds x variants x context settings (x modalities).

    torchrl-dali sweep --task walker-walk --variants dali-s-x dreamer-dr --seeds 0 1 2 \\
        --contexts single_0 double --preset cpu --launcher local --jobs 1
    torchrl-dali sweep ... --launcher submitit --partition gpu --timeout-min 2880 --gpus 1
    torchrl-dali sweep ... --launcher ray --address auto --cpus-per-run 2
    torchrl-dali sweep ... --dry-run           # print the commands only

Every run gets its own directory ``<sweep-dir>/<task>_<variant>_<modality>_<contexts>_s<seed>`` (``--label`` in
place of the variant) and starts with ``--auto-resume``: launching the same sweep again resumes the runs with a
checkpoint and skips the finished ones; a run whose directory another process holds (its lock) is reported as
running. The local launcher ties each run to the driver (Ctrl-C or SIGTERM stops them at their next checkpoint:
``torchrl_dali.cli.local_runs``); ``submitit`` and ``ray`` are optional, imported only when asked for.
"""

from __future__ import annotations

import argparse
import itertools
import json
import subprocess
import sys
from pathlib import Path

from torchrl_dali._optional import require
from torchrl_dali.cli._args import add_overrides, fail, threads
from torchrl_dali.cli.local_runs import LocalRuns
from torchrl_dali.cli.ray_connect import RayConnectError, connect

# the training code (torch, torchrl) loads in the functions that use it: --help and bad arguments answer at once.

# The training command, run with this interpreter (a checkout or an installed package alike).
TRAIN = ["-m", "torchrl_dali.cli.train"]


def parse_args(argv=None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(prog="torchrl-dali sweep", description=__doc__.split("\n\n")[0])
    add = parser.add_argument
    add("--task", default="ball_in_cup-catch")
    add("--variants", nargs="+", default=["dali-s-x"])
    add("--seeds", nargs="+", type=int, default=[0])
    add("--contexts", nargs="+", default=["double"])
    add("--modalities", nargs="+", default=["featurized"])
    add("--preset", default="paper")
    add_overrides(parser)
    add("--sweep-dir", default="runs/sweep")
    label = "the name of the run directories in place of the variant's (one variant only; e.g. a control with --set)"
    add("--label", default=None, help=label)
    add("--launcher", choices=["local", "submitit", "ray"], default="local")
    add("--jobs", type=int, default=1, help="local: runs at a time")
    add("--threads", type=threads, default=1, help="torch threads per run (default 1)")
    add("--partition", default=None, help="submitit: Slurm partition")
    add("--timeout-min", type=int, default=60 * 48, help="submitit: job time limit")
    add("--gpus", type=int, default=0, help="submitit: GPUs per run")
    add("--cpus-per-run", type=int, default=2, help="submitit / ray: CPUs per run")
    add("--address", default=None, help="ray: cluster address (None: a local Ray)")
    add("--connect-timeout", type=float, default=30.0, help="ray: seconds to wait for the cluster at --address")
    add("--dry-run", action="store_true")
    return parser.parse_args(argv)


def runs(args) -> list[tuple[Path, list[str]]]:
    """``(run_dir, command)`` per combination, each config validated first (bad input fails before launching)."""
    from torchrl_dali.training.config import make_config

    if args.label is not None and len(args.variants) != 1:
        raise ValueError(f"--label names the runs of one variant, got --variants {' '.join(args.variants)}")
    result = []
    for variant, contexts, modality, seed in itertools.product(
        args.variants, args.contexts, args.modalities, args.seeds
    ):
        make_config(variant, args.task, modality=modality, contexts=contexts, preset=args.preset, seed=seed,
                    overrides=args.overrides)  # fmt: skip
        run_dir = Path(args.sweep_dir) / f"{args.task}_{args.label or variant}_{modality}_{contexts}_s{seed}"
        command = [sys.executable, *TRAIN, "--variant", variant, "--task", args.task, "--modality", modality,
                   "--contexts", contexts, "--seed", str(seed), "--preset", args.preset, "--run-dir", str(run_dir),
                   "--auto-resume", "--threads", str(args.threads)]  # fmt: skip
        result.append((run_dir, command + [word for item in args.overrides for word in ("--set", item)]))
    return result


def finished(run_dir: Path) -> bool:
    summary = run_dir / "summary.json"
    return summary.is_file() and json.loads(summary.read_text()).get("finished", False)


def to_launch(every: list[tuple[Path, list[str]]]) -> tuple[list[tuple[Path, list[str]]], dict]:
    """The runs to launch (neither finished nor held by another process), and ``{run_dir: holder}`` of the
    held ones, each reported as running."""
    from torchrl_dali.training.run_lock import describe, lock_holder

    unfinished = [(d, c) for d, c in every if not finished(d)]
    running = {d: lock_holder(d) for d, _ in unfinished}
    running = {d: holder for d, holder in running.items() if holder is not None}
    for run_dir, holder in running.items():
        print(f"running: {run_dir} ({describe(holder)}): not launched again")
    return [(d, c) for d, c in unfinished if d not in running], running


def main(argv=None) -> int:
    args = parse_args(argv)
    from torchrl_dali.training.run_lock import EXIT_LOCKED

    try:
        if args.launcher != "local" and not args.dry_run:
            require(args.launcher)  # fail before anything else when the launcher is not installed
        if args.connect_timeout <= 0:
            raise ValueError(f"--connect-timeout must be positive, got {args.connect_timeout:g}")
        every = runs(args)
    except (ValueError, ImportError) as error:
        return fail(error)
    todo, running = to_launch(every)
    if not todo:
        if running:
            done = len(every) - len(running)
            print(f"nothing to run: {done} of {len(every)} runs are finished, {len(running)} running")
        else:
            print(f"nothing to run: all {len(every)} runs are finished ({args.sweep_dir})")
        return 0
    print(f"{len(todo)} runs to launch with {args.launcher} ({args.sweep_dir})")
    if args.dry_run:
        for _, command in todo:
            print(" ".join(command))
        return 0
    if args.launcher == "local":
        return report_local(LocalRuns(todo, args.jobs, say=lambda line: print(line, flush=True)).run(), todo)
    if args.launcher == "submitit":
        submitit = require("submitit")
        executor = submitit.AutoExecutor(folder=str(Path(args.sweep_dir) / "submitit"))
        partition = {"slurm_partition": args.partition} if args.partition else {}
        executor.update_parameters(timeout_min=args.timeout_min, cpus_per_task=args.cpus_per_run,
                                   gpus_per_node=args.gpus, name="torchrl_dali", **partition)  # fmt: skip
        with executor.batch():
            jobs = [executor.submit(submitit.helpers.CommandFunction(command)) for _, command in todo]
        print("submitted:", " ".join(job.job_id for job in jobs))
        return 0
    ray = require("ray")
    try:
        connect(ray, args.address, args.connect_timeout)
    except RayConnectError as error:
        return fail(error)

    @ray.remote(num_cpus=args.cpus_per_run, num_gpus=args.gpus)
    def remote(command: list[str]) -> int:
        return subprocess.run(command).returncode

    codes = ray.get([remote.remote(command) for _, command in todo])
    failed = sum(c not in (0, EXIT_LOCKED) for c in codes)
    print(f"done: {codes.count(0)} ok, {codes.count(EXIT_LOCKED)} running elsewhere, {failed} failed")
    return 1 if failed else 0


def report_local(result: LocalRuns, todo: list[tuple[Path, list[str]]]) -> int:
    """Prints what the local runs did; the exit status (128 + signal when the driver was stopped)."""
    from torchrl_dali.training.run_lock import EXIT_LOCKED

    groups: dict[str, list[str]] = {"finished": [], "stopped": [], "running": [], "failed": [], "not started": []}
    for run_dir, _ in todo:
        code = result.codes.get(run_dir)
        if code is None:
            groups["not started"].append(str(run_dir))
        elif code == EXIT_LOCKED:  # another process took the directory between the check and the start
            groups["running"].append(str(run_dir))
        elif code == 0:
            groups["finished" if finished(run_dir) else "stopped"].append(str(run_dir))
        else:
            groups["failed"].append(f"{run_dir} (exit {code})")
    print("done: " + ", ".join(f"{len(v)} {k}" for k, v in groups.items() if v or k in ("finished", "failed")))
    for key in ("stopped", "running", "failed"):
        for line in groups[key]:
            print(f"  {key}: {line}")
    if result.stopped_by is not None:
        print("rerun the same command to resume the stopped runs")
        return 128 + int(result.stopped_by)
    return 1 if groups["failed"] else 0


if __name__ == "__main__":
    sys.exit(main())
