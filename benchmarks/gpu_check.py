"""One call that checks and measures this package on a CUDA GPU, every part time-boxed, one report.

Run from the repository root on the GPU machine::

    python benchmarks/gpu_check.py --out "$OUT"          # at most --budget seconds (default 320)

The default budget keeps one device call within 6 minutes with the bundle's install (benchmarks/README.md, "The
GPU check on the device machine"), so that a second call still fits in a session's 15 minutes of device time.

Parts, each in its own subprocess with its own time box (a part that runs out is killed and reported as
``timeout``; what it measured up to then is kept):

1. ``env``: torch / CUDA / GPU / package versions, ``nvidia-smi``, the machine load, and one rendered
   64 x 64 walker frame (pixels need EGL there);
2. ``tests``: ``pytest -m "cuda and not slow"`` (tests/test_cuda.py and the ``cuda`` cases of
   tests/test_rollout_backend.py and tests/test_gradient_rules.py: compiled vs eager update, gradient rules,
   a short ``--preset cpu --set device=cuda`` training run, its checkpoint read on the CPU);
3. ``update``: ms per full update (forward, backward, clipping, Adam, slow critic) at the small preset,
   batch 16 x 64 (``benchmarks/bench_update.py``'s cases) for TorchRL's own DreamerV3 losses
   (``torchrl-dreamer``), ``dreamer-dr`` and ``dali-s-x`` (this package's losses on TorchRL's modules);
   eager, and peak GPU memory;
4. ``compiled``: the same three, compiled and CUDA-graphed as TorchRL 0.15's DreamerV3 recipe does
   (``Agent.compile("update+cudagraphs")``: ``torch.compile`` of the forward + backward inside
   tensordict's ``CudaGraphModule``): the compile time apart (the first calls), then ms per compiled call
   and per graph replay;
5. ``training``: a short paper-preset ``dali-s-x`` training run on ``walker-walk`` (5 random prefill
   episodes, then updates at train ratio 512): env steps/s while collecting, updates/s, GPU memory peak.

The report: ``gpu_check.md`` and ``gpu_check.json`` under ``--out`` (default ``$OUT``, else
``gpu_check_out``), and ``gpu_check.log`` (every part's output). Exit status: 0 when every part ran
(timeouts included, they are in the report), 1 when a part failed, **2 when there is no CUDA device**
(it prints ``no CUDA device: ...``, the report says so, and only the ``env`` part runs). ``--cpu-dry-run``
runs every part on the CPU at tiny sizes (K = 8, 80 training steps) with short time boxes, one torch
thread unless ``OMP_NUM_THREADS`` says otherwise (no CUDA graphs, and ``torch.compile`` replaced by
the identity): a check of the script itself (tests/test_gpu_check.py).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import shutil
import signal
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PARTS = ("env", "tests", "update", "compiled", "training")
#: Seconds per part on a GPU (the sum stays under the default budget with room for the subprocess starts). A part
#: that needs more gets it in a second call, e.g. ``--parts env,compiled --box compiled=290``.
GPU_BOXES = {"env": 25, "tests": 90, "update": 40, "compiled": 110, "training": 50}
GPU_BUDGET = 320.0
#: ... and in a CPU dry run (tiny sizes; the compiled part without compiling): about twice what each part took
#: on the 2-core development machine at load 3 (11, 23, 57, 46, 47 s), the sum within the default budget.
DRY_BOXES = {"env": 45, "tests": 90, "update": 120, "compiled": 100, "training": 100}
DRY_BUDGET = 470.0
#: In the order the compiled part measures them (the goal's pair first: compiling takes most of its box).
CONFIGS = ("dali-s-x", "dreamer-dr", "torchrl-dreamer")
NO_CUDA = "no CUDA device: torch.cuda.is_available() is False"


# ---------------------------------------------------------------------------------------------- parts
def _write(path: Path, result: dict) -> None:
    tmp = path.with_suffix(".tmp")
    tmp.write_text(json.dumps(result, indent=2, default=str))
    os.replace(tmp, path)


def part_env(args, result: dict, save) -> None:
    import torch

    result["python"] = platform.python_version()
    result["torch"] = torch.__version__
    result["torch_cuda"] = torch.version.cuda
    result["cuda_available"] = torch.cuda.is_available()
    if torch.cuda.is_available():
        props = torch.cuda.get_device_properties(0)
        result["gpu"] = torch.cuda.get_device_name(0)
        result["gpu_memory_gib"] = round(props.total_memory / 2**30, 1)
        result["multiprocessors"] = props.multi_processor_count
    for name in ("torchrl", "tensordict", "dm_control", "mujoco", "torchrl_dali"):
        try:
            module = __import__(name)
            result[name] = getattr(module, "__version__", "installed")
        except Exception as error:  # a missing package is what this part is for
            result[name] = f"MISSING ({type(error).__name__}: {error})"
    result["cpus"] = os.cpu_count()
    result["mujoco_gl"] = os.environ.get("MUJOCO_GL")
    result["torch_threads"] = torch.get_num_threads()
    result["load"] = os.getloadavg()
    if shutil.which("nvidia-smi"):
        smi = subprocess.run(["nvidia-smi", "-L"], capture_output=True, text=True, timeout=20)
        result["nvidia_smi"] = smi.stdout.strip()
    save()
    start = time.perf_counter()
    try:  # pixels need EGL: with no libEGL there, the featurized parts fail too (dm_control imports it)
        from dm_control import _render

        from torchrl_dali.envs import make_env

        env = make_env("walker-walk", modality="pixels", seed=0, image_size=64)
        frame = env.reset()["pixels"]
        env.close()
        seconds = time.perf_counter() - start
        result["render"] = (
            f"ok: {_render.BACKEND}, frame {tuple(frame.shape)}, std {float(frame.std()):.3f}, {seconds:.1f} s"
        )
    except Exception as error:  # reported, and the other parts still run
        result["render"] = f"FAILED ({type(error).__name__}: {error})"
    save()


def part_tests(args, result: dict, save) -> None:
    marker = "cuda and not slow"
    command = [sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider", "-m", marker, "-rs", "tests"]
    result["command"] = " ".join(command).replace(f"-m {marker}", f"-m '{marker}'")
    save()
    env = dict(os.environ, CUDA_VISIBLE_DEVICES="") if args.cpu_dry_run else None  # a dry run: they all skip
    proc = subprocess.run(command, cwd=ROOT, capture_output=True, text=True, env=env)
    lines = (proc.stdout + proc.stderr).strip().splitlines()
    result["returncode"] = proc.returncode
    result["summary"] = lines[-1] if lines else ""
    result["tail"] = lines[-40:]
    save()
    if proc.returncode not in (0, 5):  # 5: nothing collected / everything deselected
        raise RuntimeError(f"pytest -m {marker!r} failed: {result['summary']}")


def _sync(device) -> None:
    import torch

    if device.type == "cuda":
        torch.cuda.synchronize(device)


def _sizes(args) -> tuple[str, int, int, int]:
    """``(preset, batch, sequence length, context window K)``: a dry run checks the wiring, so K is small too."""
    return ("tiny", 2, 8, 8) if args.cpu_dry_run else ("small", 16, 64, 64)


def _make(config: str, args):
    import torch
    from bench_update import Update, synthetic_sample

    size, batch, length, window = _sizes(args)
    torch.manual_seed(0)
    update = Update(config, size, window=window, device=args.device)
    sample = synthetic_sample(batch, update.sample_length(length)).to(args.device)
    return update, sample


def _timed(fn, sample, device) -> float:
    _sync(device)
    start = time.perf_counter()
    fn(sample)
    _sync(device)
    return (time.perf_counter() - start) * 1e3


def part_update(args, result: dict, save) -> None:
    import torch

    device = torch.device(args.device)
    size, batch, length, window = _sizes(args)
    result["setting"] = f"{size} preset, batch {batch} x {length}, K = {window}, eager"
    repeats = 2 if args.cpu_dry_run else 10
    rows = result.setdefault("rows", {})
    for config in ("torchrl-dreamer", "dreamer-dr", "dali-s-x"):
        update, sample = _make(config, args)
        if device.type == "cuda":
            torch.cuda.reset_peak_memory_stats(device)
        first = _timed(update, sample, device)
        times = [_timed(update, sample, device) for _ in range(repeats)]
        rows[config] = {
            "first_ms": first,
            "median_ms": statistics.median(times),
            "min_ms": min(times),
            "peak_memory_mib": torch.cuda.max_memory_allocated(device) / 2**20 if device.type == "cuda" else None,
        }
        save()
        del update, sample
    base = rows.get("dreamer-dr", {}).get("median_ms")
    ratios = {name: row["median_ms"] / base for name, row in rows.items()} if base else {}
    result["x_dreamer_dr"] = ratios
    save()


def _graph_torchrl(update, device, warmup: int, scan: bool, **compile_kwargs) -> str:
    """TorchRL's own losses compiled and graphed the way Agent.compile("update+cudagraphs") does it, with the
    posterior rollout on TorchRL's higher-order scan (unrolled 8 steps) as its recipe's compiled step selects."""
    import torch

    agent = update.agent
    note = "scan: off"
    if scan:
        try:
            agent.world_model.rollout.compile_rollout("scan", unroll=8, compile=False)
            note = "rollout: TorchRL's scan, unroll 8"
        except Exception as error:  # (reported: the row then uses the explicit loop)
            note = f"scan not available ({type(error).__name__}: {error})"
    params = [p for group in agent.param_groups.values() for p in group]

    def forward_backward(sample):
        for p in params:
            if p.grad is not None:
                p.grad.zero_()
        losses = update.losses(sample)
        sum(v for k, v in losses.items() if k.startswith("loss_")).backward()
        return losses.detach()

    compiled = torch.compile(forward_backward, **compile_kwargs)
    if device.type == "cuda":
        from tensordict.nn import CudaGraphModule

        agent._forward_backward_fn = CudaGraphModule(compiled, warmup=warmup, in_keys=[], device=device)
        agent._graphed = True
    else:
        agent._forward_backward_fn = compiled
    return note


def part_compiled(args, result: dict, save) -> None:
    import torch

    device = torch.device(args.device)
    size, batch, length, window = _sizes(args)
    graphs = device.type == "cuda"
    warmup = 5  # calls 1-4 compiled (1-2 compile: no gradients yet, then with them), call 5 records the graph
    result["setting"] = f"{size} preset, batch {batch} x {length}, K = {window}; " + (
        "torch.compile + CudaGraphModule" if graphs else "torch.compile only (no CUDA graphs on the CPU)"
    )
    rows = result.setdefault("rows", {})
    replays = 10 if graphs else 2
    compile_kwargs = {}
    if args.cpu_dry_run:  # compiling a whole update takes minutes on a small CPU: check the wiring only
        torch.compile = lambda fn, **kwargs: fn
        result["note"] = "dry run: torch.compile replaced by the identity (the wiring is checked, not the compiler)"
    for config in CONFIGS:
        update, sample = _make(config, args)
        agent, optimizer = update.agent, update.optimizer
        row = rows.setdefault(config, {})
        if config == "torchrl-dreamer":
            row["note"] = _graph_torchrl(update, device, warmup, scan=not args.cpu_dry_run, **compile_kwargs)
        elif graphs:
            agent.compile("update+cudagraphs", warmup=warmup, **compile_kwargs)
        else:
            agent.compile("update", **compile_kwargs)

        def step(s, agent=agent, optimizer=optimizer):
            return agent.update(s, optimizer)  # the graphed (or compiled) forward + backward, then the rest

        row["phase"] = "compiling"  # (what a part that runs out of time was doing)
        save()
        t0 = time.perf_counter()
        calls = [_timed(step, sample, device) for _ in range(2)]
        row["compile_s"] = time.perf_counter() - t0
        row["phase"] = "compiled calls"
        save()
        calls = [_timed(step, sample, device) for _ in range(2)]
        row["compiled_ms"] = statistics.median(calls)
        row["phase"] = "capturing" if graphs else "timing"
        save()
        if graphs:
            row["capture_ms"] = _timed(step, sample, device)
            row["phase"] = "replaying"
            save()
        times = [_timed(step, sample, device) for _ in range(replays)]
        row["graphed_ms" if graphs else "compiled_ms"] = statistics.median(times)
        if graphs:
            row["peak_memory_mib"] = torch.cuda.max_memory_allocated(device) / 2**20
        row["phase"] = "done"
        save()
        del update, sample, agent, optimizer


def part_training(args, result: dict, save) -> None:
    import tempfile

    import torch

    from torchrl_dali.training.config import make_config
    from torchrl_dali.training.loop import Training

    device = torch.device(args.device)
    if args.cpu_dry_run:
        preset, overrides, limit = "test", ["total_steps=80"], 60.0
    else:
        preset, overrides, limit = "paper", ["total_steps=5000"], 30.0  # (its box: 50 s, the start included)
    overrides += [f"device={args.device}", "logger=none", "progress=false", "eval_every=0", "checkpoint_every=0"]
    result["setting"] = f"dali-s-x walker-walk --preset {preset} " + " ".join(f"--set {o}" for o in overrides)
    result["time_limit_s"] = limit
    save()
    cfg = make_config("dali-s-x", "walker-walk", preset=preset, overrides=overrides)
    if device.type == "cuda":
        torch.cuda.reset_peak_memory_stats(device)
    with tempfile.TemporaryDirectory() as run_dir:
        run = Training(cfg, run_dir)
        summary = run.run(time_limit=limit)
        run.close()
    timings = run.timings
    result["env_steps"] = summary["env_steps"]
    result["updates"] = summary["updates"]
    result["prefill_steps"] = cfg.prefill_steps
    result["collect_s"], result["update_s"] = timings["collect"], timings["update"]
    result["env_steps_per_s"] = summary["env_steps"] / timings["collect"] if timings["collect"] else None
    updated = timings["update"] and summary["updates"]
    result["updates_per_s"] = summary["updates"] / timings["update"] if updated else None
    result["phases_s"] = timings
    if device.type == "cuda":
        result["peak_memory_mib"] = torch.cuda.max_memory_allocated(device) / 2**20
    save()


PART_FUNCTIONS = {
    "env": part_env,
    "tests": part_tests,
    "update": part_update,
    "compiled": part_compiled,
    "training": part_training,
}


def run_part(args) -> int:
    """The ``--part`` subprocess: runs one part, saving its result as it goes."""
    sys.path.insert(0, str(ROOT / "benchmarks"))
    path = Path(args.json)
    result: dict = {"part": args.part, "device": args.device, "status": "running"}

    def save():
        _write(path, result)

    save()
    try:
        PART_FUNCTIONS[args.part](args, result, save)
    except Exception as error:
        import traceback

        result["status"] = "error"
        result["error"] = f"{type(error).__name__}: {error}"
        result["traceback"] = traceback.format_exc()[-4000:]
        save()
        return 1
    result["status"] = "ok"
    save()
    return 0


# ---------------------------------------------------------------------------------------------- driver
def _cuda_available() -> bool:
    import torch

    return torch.cuda.is_available()


def _fmt(value, digits: int = 1) -> str:
    return "-" if value is None else f"{value:.{digits}f}"


def markdown(report: dict) -> str:
    lines = ["# gpu_check report", ""]
    env = report["parts"].get("env", {})
    lines.append(f"- mode: {report['mode']}; device: {report['device']}; {env.get('gpu', 'no GPU')}")
    lines.append(
        f"- torch {env.get('torch')} (CUDA {env.get('torch_cuda')}), torchrl {env.get('torchrl')}, "
        f"tensordict {env.get('tensordict')}; load {env.get('load')}; {env.get('cpus')} CPUs"
    )
    lines.append(f"- rendering (MUJOCO_GL={env.get('mujoco_gl')}): {env.get('render', 'not tried')}")
    lines.append(f"- total {report['total_s']:.0f} s of a {report['budget_s']:.0f} s budget")
    if report.get("message"):
        lines += ["", f"**{report['message']}**"]
    lines += ["", "| part | status | seconds (box) |", "|---|---|---|"]
    for name in report["selected"]:
        part = report["parts"].get(name, {})
        lines.append(f"| {name} | {part.get('status', 'not run')} | {part.get('seconds', 0):.0f} ({part.get('box')}) |")
    tests = report["parts"].get("tests")
    if tests:
        lines += ["", f"tests: `{tests.get('command', '')}`: {tests.get('summary', '')}"]
    update = report["parts"].get("update", {})
    if update.get("rows"):
        lines += ["", f"## update ({update.get('setting')})", ""]
        lines += ["| config | ms/update (median) | min | first | x dreamer-dr | peak MiB |"]
        lines += ["|---|---|---|---|---|---|"]
        ratios = update.get("x_dreamer_dr", {})
        for name, row in update["rows"].items():
            lines.append(
                f"| {name} | {_fmt(row['median_ms'])} | {_fmt(row['min_ms'])} | {_fmt(row['first_ms'])} | "
                f"{_fmt(ratios.get(name), 2)} | {_fmt(row.get('peak_memory_mib'), 0)} |"
            )
    compiled = report["parts"].get("compiled", {})
    if compiled.get("rows"):
        lines += ["", f"## compiled ({compiled.get('setting')})", ""]
        lines += [compiled["note"], ""] if "note" in compiled else []
        lines += ["| config | compile s (first 2 calls) | compiled ms | capture ms | graphed ms | reached | note |"]
        lines += ["|---|---|---|---|---|---|---|"]
        for name, row in compiled["rows"].items():
            lines.append(
                f"| {name} | {_fmt(row.get('compile_s'))} | {_fmt(row.get('compiled_ms'))} | "
                f"{_fmt(row.get('capture_ms'))} | {_fmt(row.get('graphed_ms'))} | {row.get('phase')} | "
                f"{row.get('note', '')} |"
            )
    training = report["parts"].get("training", {})
    if "env_steps" in training:
        lines += ["", f"## training (`{training.get('setting')}`, time limit {training.get('time_limit_s')} s)", ""]
        lines.append(
            f"env steps {training['env_steps']} (prefill {training['prefill_steps']}), updates {training['updates']}; "
            f"env steps/s while collecting {_fmt(training.get('env_steps_per_s'))}, updates/s "
            f"{_fmt(training.get('updates_per_s'), 2)}, GPU memory peak {_fmt(training.get('peak_memory_mib'), 0)} MiB"
        )
    for name in report["selected"]:
        part = report["parts"].get(name, {})
        if part.get("error"):
            lines += ["", f"### {name} failed", "", "```", part.get("traceback", part["error"])[-2000:], "```"]
    return "\n".join(lines) + "\n"


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--out", default=os.environ.get("OUT") or "gpu_check_out", help="report folder ($OUT)")
    parser.add_argument(
        "--budget",
        type=float,
        help=f"seconds for everything (default {GPU_BUDGET:.0f}; {DRY_BUDGET:.0f} for a dry run)",
    )
    parser.add_argument("--cpu-dry-run", action="store_true", help="every part on the CPU at tiny sizes")
    parser.add_argument("--parts", default=",".join(PARTS), help=f"comma-separated subset of {list(PARTS)}")
    parser.add_argument(
        "--box",
        action="append",
        default=[],
        metavar="PART=SECONDS",
        help="another time box for a part, e.g. --parts compiled --box compiled=450 (still within --budget)",
    )
    parser.add_argument("--part", help=argparse.SUPPRESS)
    parser.add_argument("--device", default=None, help=argparse.SUPPRESS)
    parser.add_argument("--json", help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    if args.part:
        return run_part(args)
    if args.budget is None:
        args.budget = DRY_BUDGET if args.cpu_dry_run else GPU_BUDGET
    if args.budget <= 0:
        parser.error(f"--budget must be positive, got {args.budget}")

    start = time.monotonic()
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    selected = [p.strip() for p in args.parts.split(",") if p.strip()]
    unknown = sorted(set(selected) - set(PARTS))
    if unknown:
        parser.error(f"unknown parts {unknown}; allowed parts are {list(PARTS)}")
    device = "cpu" if args.cpu_dry_run else "cuda"
    report = {
        "mode": "cpu-dry-run" if args.cpu_dry_run else "gpu",
        "device": device,
        "budget_s": args.budget,
        "selected": selected,
        "parts": {},
        "message": None,
    }
    status = 0
    if not args.cpu_dry_run and not _cuda_available():
        report["message"] = (
            f"{NO_CUDA}: nothing was measured. Run it on a GPU machine, or with --cpu-dry-run to test the script"
        )
        print(report["message"])
        selected = report["selected"] = ["env"]
        status = 2
    boxes = dict(DRY_BOXES if args.cpu_dry_run else GPU_BOXES)
    for item in args.box:
        name, _, seconds = item.partition("=")
        if name not in PARTS or not seconds.replace(".", "", 1).isdigit():
            parser.error(f"--box {item!r}: expected PART=SECONDS with PART one of {list(PARTS)}")
        boxes[name] = float(seconds)
    if status == 2:  # only the report of versions runs: it may take the budget (imports are slow on a busy CPU)
        boxes["env"] = args.budget
    env = dict(os.environ, PYTHONPATH=os.pathsep.join(filter(None, [str(ROOT), os.environ.get("PYTHONPATH")])))
    env.setdefault("MUJOCO_GL", "egl")
    if args.cpu_dry_run:  # tiny models: one thread is the fastest on a shared CPU (torchrl_dali/threads.py)
        env.setdefault("OMP_NUM_THREADS", "1")
    scratch = Path(tempfile.mkdtemp(prefix="gpu_check_"))  # (few files may come back from $OUT: 3 go there)
    log = out / "gpu_check.log"
    log.write_text("")
    for name in selected:
        left = args.budget - (time.monotonic() - start)
        box = max(1.0, min(boxes[name], left))
        path = scratch / f"part_{name}.json"
        command = [sys.executable, __file__, "--part", name, "--device", device, "--json", str(path)]
        command += ["--cpu-dry-run"] if args.cpu_dry_run else []
        t0 = time.monotonic()
        with open(log, "a") as handle:
            handle.write(f"==== {name} (box {box:.0f} s): {' '.join(command)}\n")
            handle.flush()
            # Its own process group: a part that runs out of time is killed with its children (pytest's).
            proc = subprocess.Popen(
                command, cwd=ROOT, env=env, stdout=handle, stderr=subprocess.STDOUT, start_new_session=True
            )
            try:
                code = proc.wait(timeout=box)
            except subprocess.TimeoutExpired:
                os.killpg(proc.pid, signal.SIGKILL)
                proc.wait()
                code = None
        part = json.loads(path.read_text()) if path.is_file() else {"part": name}
        part["seconds"], part["box"] = time.monotonic() - t0, round(box)
        if code is None:
            part["status"] = "timeout"
        elif code != 0 and part.get("status") != "error":
            part["status"], part["error"] = "error", f"exit status {code} (see {log.name})"
        if part["status"] == "error" and status == 0:
            status = 1
        report["parts"][name] = part
        print(f"[gpu_check] {name}: {part['status']} in {part['seconds']:.0f} s (box {box:.0f} s)", flush=True)
    report["total_s"] = time.monotonic() - start
    shutil.rmtree(scratch, ignore_errors=True)
    _write(out / "gpu_check.json", report)
    text = markdown(report)
    (out / "gpu_check.md").write_text(text)
    print(text)
    return status


if __name__ == "__main__":
    sys.exit(main())
