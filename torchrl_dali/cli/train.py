"""Train any variant on any task / modality / context set, then evaluate it zero-shot.

    torchrl-dali train --variant dali-s-x --task ball_in_cup-catch --preset cpu
    torchrl-dali train --variant dreamer-dr --task walker-walk --contexts single_0 \\
        --set batch_size=8 --set agent.lr_context=3e-4
    torchrl-dali train --run-dir runs/my_run --resume          # continue a killed run
    torchrl-dali train --preset cpu --set num_envs=2 --set total_steps=3000   # two envs in lockstep

Every hyper-parameter lives in ``torchrl_dali.training.config.TrainConfig`` (``--set key=value``,
``model.<field>`` / ``agent.<field>`` for the nested ones; ``--show-config`` prints them and exits). Without
``--preset``: ``paper`` where CUDA is available, else ``cpu`` (stderr says which). Ctrl-C or SIGTERM stops at
the next update or batch end with a checkpoint there (a second signal: at once); ``--resume`` continues exactly
and may change the optimiser settings (``torchrl_dali.training.resume``). Bad input exits with status 2, a NaN /
inf loss or a full disk with 1. After training, the policy runs deterministically on a few Interpolate and
Extrapolate contexts of the task's evaluation grid and the returns are printed per regime (docs/training.md).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path
from typing import TYPE_CHECKING

from torchrl_dali._constants import (
    CHECKPOINT_DIR,
    CONTEXT_SET_NAMES,
    MODALITIES,
    TASK_NAMES,
    TRAIN_PRESETS,
    VARIANT_NAMES,
)
from torchrl_dali.cli._args import add_overrides, fail, threads

if TYPE_CHECKING:
    from torchrl_dali.training.config import TrainConfig

# torch, torchrl and the training code load in the functions that use them: --help and bad arguments answer at once.


def parse_args(argv=None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(prog="torchrl-dali train", description=__doc__.split("\n\n")[0])
    add = parser.add_argument
    add("--variant", help=f"{', '.join(VARIANT_NAMES)} (default dali-s-x)")
    add("--task", help=", ".join(TASK_NAMES))
    add("--modality", help="featurized or pixels")
    add("--contexts", help="training contexts: default, single_0, single_1, double")
    add("--preset", choices=TRAIN_PRESETS, help="model size and schedule (default: paper with CUDA, else cpu)")
    add("--seed", type=int)
    add_overrides(parser)
    add("--run-dir", help="default: runs/TASK_VARIANT_MODALITY_CONTEXTS_sSEED_PRESET")
    add("--resume", action="store_true", help="continue the run in --run-dir from its last checkpoint")
    add("--auto-resume", action="store_true", help="resume if --run-dir holds a checkpoint, else start (sweeps)")
    add("--threads", type=threads, help="torch threads (default: 1 for test / cpu, else torch's; OMP_NUM_THREADS kept)")
    baseline = "evaluate the uniform random policy on the same contexts, its return beside each (default: on)"
    add("--random-baseline", action=argparse.BooleanOptionalAction, default=True, help=baseline)
    add("--show-config", action="store_true", help="print the resolved config and exit")
    return parser.parse_args(argv)


def unknown_name(args: argparse.Namespace) -> str | None:
    """The error for a variant, task, modality or context set that does not exist, before torch is imported
    (the messages of the config's own checks, which would otherwise take the seconds of that import)."""
    if args.variant is not None and args.variant not in VARIANT_NAMES:
        return f"unknown variant {args.variant!r}; allowed variants are {list(VARIANT_NAMES)}"
    if args.task is not None and args.task not in TASK_NAMES:
        return f"unknown task {args.task!r}; allowed tasks are {sorted(TASK_NAMES)}"
    for name, allowed in (("modality", MODALITIES), ("contexts", CONTEXT_SET_NAMES)):
        value = getattr(args, name)
        if value is not None and value not in allowed:
            return f"unknown {name} {value!r}; allowed values are {list(allowed)}"
    return None


def default_preset() -> tuple[str, str]:
    """The preset of a run started without ``--preset`` (``paper`` is made for a GPU: ``cpu`` without CUDA, so
    that a bare ``torchrl-dali train`` takes minutes, not days), and the line that says why."""
    import torch

    if torch.cuda.is_available():
        return "paper", "no --preset given: using the paper preset (CUDA is available)"
    return "cpu", (
        "no --preset given and CUDA is not available: using the cpu preset (a tiny model, a run of minutes); "
        "--preset paper trains the paper's model"
    )


def paper_on_cpu_warning(config: TrainConfig) -> str | None:
    """The warning for the ``paper`` preset on a CPU device (``None`` otherwise)."""
    if config.preset != "paper" or not config.device.startswith("cpu"):
        return None
    return (
        f"warning: the paper preset trains DreamerV3 small for {config.total_steps:,} env steps on device "
        f"{config.device!r}: this will be very slow on a CPU (it is made for a GPU: --set device=cuda); "
        "--preset cpu is a run of minutes"
    )


def resolve_config(args: argparse.Namespace) -> tuple[TrainConfig, Path]:
    """The config and run directory: from the command line, or from the run directory when resuming."""
    from torchrl_dali.training.checkpoint import CheckpointManager
    from torchrl_dali.training.config import apply_overrides, load_config_file, make_config

    if args.auto_resume and args.run_dir:
        args.resume = CheckpointManager(Path(args.run_dir) / CHECKPOINT_DIR).exists()
    names = ("variant", "task", "modality", "contexts", "preset", "seed")
    explicit = {k: getattr(args, k) for k in names if getattr(args, k) is not None}
    if args.resume and args.run_dir and (Path(args.run_dir) / "config.json").is_file():
        config = load_config_file(Path(args.run_dir) / "config.json")  # (a ValueError naming the file)
        clash = {k: (getattr(config, k), v) for k, v in explicit.items() if getattr(config, k) != v}
        if clash:
            raise ValueError(f"--resume: the command line differs from the saved run (saved, given): {clash}")
        return apply_overrides(config, args.overrides), Path(args.run_dir)
    preset = explicit.get("preset")
    if preset is None:
        preset, why = default_preset()
        print(why, file=sys.stderr)
    given = {k: explicit[k] for k in ("modality", "contexts", "seed") if k in explicit}
    variant, task = explicit.get("variant", "dali-s-x"), explicit.get("task", "ball_in_cup-catch")
    config = make_config(variant, task, preset=preset, overrides=args.overrides, **given)
    name = f"{config.task}_{config.variant}_{config.modality}_{config.contexts}_s{config.seed}_{config.preset}"
    return config, Path(args.run_dir or Path("runs") / name)


def main(argv=None) -> int:
    args = parse_args(argv)
    if bad := unknown_name(args):
        return fail(bad)
    from torchrl_dali.evaluation.rollouts.zero_shot import evaluate, format_summary, select_contexts, summarize
    from torchrl_dali.threads import set_threads
    from torchrl_dali.training.faults import NoSpaceError, no_space_guard
    from torchrl_dali.training.loop import NonFiniteLossError, Training
    from torchrl_dali.training.run_lock import EXIT_LOCKED, RunLock, RunLockedError

    try:
        config, run_dir = resolve_config(args)
    except ValueError as error:  # bad input: before any work
        return fail(error)
    if args.show_config:
        print(json.dumps(config.to_dict(), indent=2))
        return 0
    if warning := paper_on_cpu_warning(config):
        print(warning, file=sys.stderr, flush=True)
    threads_used = set_threads(args.threads, config.preset)
    try:  # one process per run directory, for the whole command (training, zero-shot, summary.json)
        _lock = RunLock(run_dir, purpose="training").acquire()  # released when main returns
    except RunLockedError as error:
        return fail(error, EXIT_LOCKED)
    print(
        f"{config.variant} on {config.task} ({config.modality}, contexts {config.contexts}, seed {config.seed}), "
        f"preset {config.preset}: {config.total_steps} env steps, {config.updates_per_env_step:g} updates per env "
        f"step after {config.prefill_steps} random steps, {threads_used} torch thread(s) -> {run_dir}",
        flush=True,
    )
    start = time.monotonic()
    try:
        training = Training(config, run_dir, resume=args.resume, evaluate=evaluate)
        print(training.start_text(), flush=True)
        try:
            summary = training.run(handle_signals=True)
        finally:
            training.close()  # (the worker processes of --set env_backend=parallel)
    except (ValueError, FileExistsError, FileNotFoundError, ImportError, NonFiniteLossError, NoSpaceError) as error:
        # a NaN / inf loss, a full disk: exit status 1, the last good checkpoint is kept
        return fail(error, 1 if isinstance(error, (NonFiniteLossError, NoSpaceError)) else 2)
    except KeyboardInterrupt:  # a second stop signal (or Ctrl-C before training started): at once
        print(
            f"interrupted: the last checkpoint in {run_dir / 'checkpoints'} is kept (if any); continue with: "
            f"torchrl-dali train --run-dir {run_dir} --auto-resume",
            file=sys.stderr,
        )
        return 130
    last = summary["last_return"]
    print(
        f"trained: {summary['env_steps']} env steps, {summary['updates']} updates, {summary['episodes']} episodes "
        f"in {time.monotonic() - start:.0f} s (last training return {'none yet' if last is None else f'{last:.1f}'})",
        flush=True,
    )
    if summary["stopped"]:
        print(f"stopped at a checkpoint; continue with: torchrl-dali train --run-dir {run_dir} --resume")
        return 0
    report = {**summary, "zero_shot": {}, "random": {}}
    if config.zero_shot_per_regime and config.zero_shot_episodes:
        contexts = select_contexts(config.task, config.zero_shot_per_regime, ("interpolate", "extrapolate"))
        kwargs = dict(episodes=config.zero_shot_episodes, modality=config.modality, seed=config.seed + 20_000,
                      action_repeat=config.action_repeat, max_episode_steps=config.max_episode_steps)  # fmt: skip
        results = evaluate(training.agent, config.task, contexts, **kwargs)
        baseline = evaluate("random", config.task, contexts, **kwargs) if args.random_baseline else None
        print(format_summary(results, f"zero-shot returns of {config.variant} (deterministic policy)", baseline))
        report["zero_shot"] = summarize(results)
        if baseline is not None:
            report["random"] = summarize(baseline)
    try:
        with no_space_guard(run_dir / "summary.json"):
            (run_dir / "summary.json").write_text(json.dumps(report, indent=2))
    except NoSpaceError as error:
        return fail(error, 1)
    print(f"done in {time.monotonic() - start:.0f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
