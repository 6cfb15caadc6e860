"""Soak test of crash-safe resume: a run killed with ``kill -9`` at random moments ends as the uninterrupted run.

    OMP_NUM_THREADS=1 python benchmarks/soak_resume.py              # 10 kills, seed 0, test preset
    OMP_NUM_THREADS=1 python benchmarks/soak_resume.py --kills 2 --total-steps 160

Goal: ``torchrl-dali train --auto-resume``, restarted after every ``SIGKILL``, ends with the weights, the
replay, the logs (every CSV scalar; of the two wall-clock rates only their steps; the in-training probe's R²
to 1e-9 relative, as it differs in the last digits from one call to the next even on the same inputs) and the
zero-shot summary of a run that was never interrupted (same config, same seed, one torch thread).

How: one uninterrupted ``test``-preset run of ``--total-steps`` env steps, then the same command in another
run directory, killed ``--kills`` times. The kill moments are drawn from ``--seed``: an env step, uniform over
the run (sorted), and a delay in [0, ``--max-delay``) seconds; each session is killed that delay after its
logs reach that step (a kill lands anywhere: collecting, updating, writing a checkpoint or a log row; a target
the session has already passed kills it that delay after it starts logging). After the last kill, one more
``--auto-resume`` runs to the end. The script prints what matched and the kill moments, ``PASS`` or ``FAIL``,
and exits 1 on a mismatch (2 if a session failed).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import random
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
#: scalars holding wall-clock rates: only their steps can match between two runs
TIMING = ("env_steps_per_s.csv", "updates_per_s.csv")
#: The in-training probe's R² (float64 ridge fits) is not bit for bit reproducible, even in one process on the same
#: inputs (repeated calls of context_monitor.probe_scores differ in the last digits: measured on torch 2.13 + MKL),
#: so its rows are compared to a relative tolerance; every other row must be identical.
PROBE, PROBE_RTOL = "context/", 1e-9


def train_command(run_dir: Path, total_steps: int, variant: str) -> list[str]:
    sets = [f"total_steps={total_steps}", "logger=csv", "log_every=20", "checkpoint_every=80"]
    return [
        sys.executable,
        "-m",
        "torchrl_dali.cli.train",
        *("--variant", variant, "--task", "walker-walk", "--preset", "test", "--run-dir", str(run_dir)),
        *[item for s in sets for item in ("--set", s)],
        "--auto-resume",
    ]


def _env() -> dict[str, str]:
    path = os.environ.get("PYTHONPATH")
    return dict(os.environ, OMP_NUM_THREADS="1", PYTHONPATH=str(ROOT) + (os.pathsep + path if path else ""))


def _sessions(run_dir: Path) -> int:
    path = run_dir / "config_history.jsonl"  # one line per session, written once its logs are cut back
    return len(path.read_text().splitlines()) if path.is_file() else 0


def _logged_step(run_dir: Path) -> int:
    path = run_dir / "logs" / "scalars" / "train" / "updates.csv"
    steps = [0]
    for row in path.read_text().splitlines() if path.is_file() else []:
        try:
            steps.append(int(row.split(",")[0]))
        except ValueError:
            pass
    return max(steps)


def killed_session(command: list[str], run_dir: Path, step: int, delay: float, log) -> dict:
    """Starts ``command``, kills it (SIGKILL) ``delay`` s after its logs reach env step ``step``; what happened."""
    sessions = _sessions(run_dir)
    start = time.monotonic()
    with open(log, "a") as out:
        proc = subprocess.Popen(command, stdout=out, stderr=subprocess.STDOUT, env=_env(), cwd=ROOT)
        while proc.poll() is None and (_sessions(run_dir) == sessions or _logged_step(run_dir) < step):
            time.sleep(0.02)
        time.sleep(delay)
        finished = proc.poll() is not None
        if not finished:
            proc.send_signal(signal.SIGKILL)
        proc.wait()
    return {
        "target_step": step,
        "delay_s": round(delay, 2),
        "killed_after_s": round(time.monotonic() - start, 1),
        "logged_step": _logged_step(run_dir),
        "finished_first": finished,
    }


def _csv_logs(run_dir: Path) -> dict[str, list[str]]:
    root = run_dir / "logs" / "scalars"
    logs = {}
    for path in sorted(root.rglob("*.csv")):
        rows = path.read_text().splitlines()
        logs[path.relative_to(root).as_posix()] = [r.split(",")[0] if path.name in TIMING else r for r in rows]
    return logs


def _same_rows(name: str, a: list[str] | None, b: list[str] | None) -> bool:
    if a == b:
        return True
    if a is None or b is None or len(a) != len(b) or not name.startswith(PROBE):
        return False
    pairs = [(x.split(","), y.split(",")) for x, y in zip(a, b, strict=True)]
    return all(
        x[0] == y[0] and math.isclose(float(x[1]), float(y[1]), rel_tol=PROBE_RTOL, abs_tol=PROBE_RTOL)
        for x, y in pairs
    )


def compare(a: Path, b: Path) -> dict[str, str]:
    """What matched between two finished run directories: ``{"weights": "match" | reason, ...}``."""
    import torch

    from torchrl_dali.training.checkpoint import CheckpointManager

    out = {}
    managers = [CheckpointManager(d / "checkpoints") for d in (a, b)]
    states = [m.load() for m in managers]
    bad = [k for k, v in states[0]["modules"].items() if not torch.equal(v, states[1]["modules"][k])]
    out["weights"] = "match" if not bad else f"{len(bad)} tensors differ, e.g. {bad[0]}"
    keys = ("env_steps", "updates", "episodes", "last_return")
    counters = [{k: s["counters"][k] for k in keys} for s in states]
    out["counters"] = "match" if counters[0] == counters[1] else f"{counters[0]} vs {counters[1]}"
    replays = [torch.cat(list(m.replay_chunks(s))) for m, s in zip(managers, states, strict=True)]
    if replays[0].shape != replays[1].shape:
        out["replay"] = f"{replays[0].shape[0]} vs {replays[1].shape[0]} steps"
    else:
        bad = [k for k in replays[0].keys(True, True) if not torch.equal(replays[0][k], replays[1][k])]
        out["replay"] = f"match ({replays[0].shape[0]} steps)" if not bad else f"differs in {bad}"
    logs = [_csv_logs(d) for d in (a, b)]
    names = sorted(set(logs[0]) | set(logs[1]))
    bad = [k for k in names if not _same_rows(k, logs[0].get(k), logs[1].get(k))]
    rows = sum(len(v) for v in logs[0].values())
    close = sum(
        x != y for k, v in logs[0].items() if k.startswith(PROBE) for x, y in zip(v, logs[1].get(k) or [], strict=False)
    )
    detail = f"; {close} rows of {PROBE} equal to {PROBE_RTOL:g} relative, not bit for bit" if close else ""
    out["logs"] = f"match ({len(logs[0])} files, {rows} rows{detail})" if not bad else f"differ: {bad}"
    summaries = [json.loads((d / "summary.json").read_text()) for d in (a, b)]
    same = summaries[0]["zero_shot"] == summaries[1]["zero_shot"]
    out["zero-shot summary"] = "match" if same else "differs"
    return out


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--kills", type=int, default=10)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--total-steps", type=int, default=400, help="a multiple of 40 (the test preset's episodes)")
    parser.add_argument("--variant", default="dali-s-x")
    parser.add_argument("--max-delay", type=float, default=1.0, help="seconds")
    parser.add_argument("--workdir", default=None, help="default: a temporary folder, removed on PASS")
    args = parser.parse_args(argv)
    workdir = Path(args.workdir or tempfile.mkdtemp(prefix="soak_resume_"))
    rng = random.Random(args.seed)
    moments = sorted((rng.randrange(20, args.total_steps), rng.uniform(0, args.max_delay)) for _ in range(args.kills))
    log = workdir / "sessions.log"
    workdir.mkdir(parents=True, exist_ok=True)

    start = time.monotonic()
    straight, killed = workdir / "straight", workdir / "killed"
    with open(log, "a") as out:
        code = subprocess.run(
            train_command(straight, args.total_steps, args.variant),
            stdout=out,
            stderr=subprocess.STDOUT,
            env=_env(),
            cwd=ROOT,
        ).returncode
    if code != 0:
        print(f"FAIL: the uninterrupted run exited with {code} (see {log})")
        return 2
    straight_time = time.monotonic() - start
    command = train_command(killed, args.total_steps, args.variant)
    kills = [killed_session(command, killed, step, delay, log) for step, delay in moments]
    with open(log, "a") as out:
        code = subprocess.run(command, stdout=out, stderr=subprocess.STDOUT, env=_env(), cwd=ROOT).returncode
    if code != 0:
        print(f"FAIL: the last resume exited with {code} (see {log})")
        return 2
    results = compare(straight, killed)

    print(
        f"soak_resume: {args.variant} walker-walk, test preset, {args.total_steps} env steps, seed {args.seed}, "
        f"{args.kills} kills (kill -9), resumed with --auto-resume"
    )
    print(f"uninterrupted run: {straight_time:.0f} s; all sessions: {time.monotonic() - start:.0f} s")
    print("kill  target step  delay s  killed after s  logged step at kill")
    for i, k in enumerate(kills, 1):
        note = "  (finished before the kill)" if k["finished_first"] else ""
        print(
            f"{i:>4}  {k['target_step']:>11}  {k['delay_s']:>7.2f}  {k['killed_after_s']:>14.1f}  "
            f"{k['logged_step']:>19}{note}"
        )
    for what, verdict in results.items():
        print(f"{what:>18}: {verdict}")
    ok = all(v.startswith("match") for v in results.values())
    print(
        ("PASS" if ok else "FAIL") + f": weights, replay and logs {'identical to' if ok else 'differ from'} "
        f"the uninterrupted run after {args.kills} kills"
    )
    if ok and args.workdir is None:
        shutil.rmtree(workdir, ignore_errors=True)
    elif not ok:
        print(f"run directories and session output kept in {workdir}")
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
