"""Speed of the contextual DeepMind Control environments (``torchrl_dali.envs``).

Prints three tables, everything measured in one process, the variants of a
table run back to back in ``--repeats`` rounds; times are medians over the
rounds and ratios medians of the per-round ratios, so that they hold on a
noisy shared machine:

a. state-based steps/s of ``walker-walk`` with random actions (resets
   included, action repeat 1): raw dm_control, plain TorchRL
   ``DMControlEnv``, ``make_env``'s pipeline built by hand without the
   ``ContextTransform`` (so the standard TorchRL transforms' cost shows
   apart from the context transform's), and ``make_env(contexts="double")``.
   Goal: ``make_env`` >= 0.9x ``DMControlEnv``.
b. one context change of ``ball_in_cup-catch`` (gravity + string_length):
   in place (``ContextualPhysics.apply``) vs rebuilding the environment from
   XML edited as CARL does (``xml.etree`` edit, ``Physics.from_xml_string``,
   a new ``control.Environment``). Goal: in place >= 100x cheaper. The script
   also checks that both give the same compiled model (every array of
   ``MjModel``).
c. pixel steps/s of ``make_env("ball_in_cup-catch", modality="pixels")``
   (64x64, action repeat 2) with ``fast_render=True`` vs ``False`` (dm_control's
   default quality: MSAA, shadows, reflections).

Rounds interleave through ``harness.py``; ``--json OUT`` also writes every round, the medians, the
per-round ratios and the load. Run (about 1-2 minutes on 2 CPU cores with the defaults; the quickest:
``--steps 50 --pixel-steps 4 --rebuilds 1 --repeats 2``)::

    OMP_NUM_THREADS=1 python benchmarks/bench_envs.py
    OMP_NUM_THREADS=1 python benchmarks/bench_envs.py --breakdown --profile

``--breakdown`` adds the cost of each standard transform (the pipeline built
up one transform at a time); ``--profile`` prints where ``make_env``'s step
time goes (cProfile, top functions by own time).
"""

from __future__ import annotations

import argparse
import cProfile
import io
import pstats
import statistics
import time
import xml.etree.ElementTree as ET
from collections.abc import Callable

import torchrl_dali.envs  # noqa: F401  (sets MUJOCO_GL before dm_control loads)

# isort: split
import harness
import numpy as np
import torch
from dm_control import suite
from dm_control.rl import control
from dm_control.suite import ball_in_cup
from torchrl.envs import (
    CatTensors,
    Compose,
    DoubleToFloat,
    ExcludeTransform,
    InitTracker,
    RewardSum,
    StepCounter,
    TransformedEnv,
)
from torchrl.envs.libs.dm_control import DMControlEnv, DMControlWrapper

from torchrl_dali.envs.contexts import ContextSet
from torchrl_dali.envs.factory import make_env
from torchrl_dali.envs.physics import ContextualPhysics
from torchrl_dali.envs.transforms import ContextTransform

GOAL_STATE_RATIO = 0.9
GOAL_CONTEXT_SPEEDUP = 100.0


# Measurement helpers -----------------------------------------------------------
def interleaved(
    cases: dict[str, Callable[[], None]], repeats: int, record: harness.Record, table: str, baseline: str
) -> dict[str, list[float]]:
    """Seconds of each call of each case, the cases run round-robin (``harness.interleaved_rounds``).

    The rounds, their medians and the per-round ratios to ``baseline`` go into ``record`` as ``table``.
    """
    rounds = harness.interleaved_rounds(cases, repeats, warmup=0)
    record.add_timing(table, rounds, baseline, per_round_ratio_wall=harness.per_round_ratios(rounds, baseline))
    return {name: clocks["wall"] for name, clocks in rounds.items()}


def median(values: list[float]) -> float:
    return statistics.median(values)


def paired(times: dict[str, list[float]], num: str, den: str, scale: float = 1.0) -> float:
    """Median over rounds of ``scale * times[num] / times[den]`` (``harness.per_round_ratios``).

    The cases of one round ran back to back, so a burst of load from other
    processes hits both sides of a pair: the ratio is steadier than the ratio
    of the two medians.
    """
    pair = {num: {"wall": times[num]}, den: {"wall": times[den]}}
    return scale * harness.per_round_ratios(pair, baseline=den)[num]


def iqr(values: list[float]) -> str:
    """Interquartile range of the repeats relative to their median (noise)."""
    q1, _, q3 = statistics.quantiles(values, n=4)
    return f"{100 * (q3 - q1) / median(values):.0f}%"


def print_table(title: str, headers: list[str], rows: list[list[str]]) -> None:
    widths = [max(len(str(r[i])) for r in [headers, *rows]) for i in range(len(headers))]
    line = "  ".join("-" * w for w in widths)
    print(f"\n{title}")
    print("  ".join(h.ljust(w) if i == 0 else h.rjust(w) for i, (h, w) in enumerate(zip(headers, widths, strict=True))))
    print(line)
    for row in rows:
        print(
            "  ".join(
                str(c).ljust(w) if i == 0 else str(c).rjust(w) for i, (c, w) in enumerate(zip(row, widths, strict=True))
            )
        )


def verdict(value: float, goal: float) -> str:
    return "met" if value >= goal else "NOT met"


# a. State-based step throughput ---------------------------------------------------
def raw_dm_control_loop(steps: int, seed: int) -> Callable[[], None]:
    env = suite.load("walker", "walk", task_kwargs={"random": seed})
    spec = env.action_spec()
    rng = np.random.default_rng(seed)
    env.reset()

    def run() -> None:
        for _ in range(steps):
            if env.step(rng.uniform(spec.minimum, spec.maximum)).last():
                env.reset()

    return run


def walker_pipeline(with_context: bool, upto: int | None = None, seed: int = 0) -> TransformedEnv:
    """``make_env("walker-walk", contexts="double", action_repeat=1)`` built by hand.

    ``upto`` keeps only the first ``upto`` standard transform groups (for the
    breakdown); the ContextTransform, when present, comes first as in make_env.
    """
    base = DMControlWrapper(suite.load("walker", "walk", task_kwargs={"random": seed}), frame_skip=1)
    state_keys = list(base.observation_spec.keys())
    standard = [
        [
            CatTensors(state_keys, out_key="observation", del_keys=False, sort=False),
            ExcludeTransform(*state_keys),
        ],
        [DoubleToFloat()],
        [InitTracker()],
        [StepCounter()],
        [RewardSum()],
    ]
    transforms = [ContextTransform(ContextSet.from_name("walker-walk", "double"))] if with_context else []
    for group in standard[:upto]:
        transforms += group
    return TransformedEnv(base, Compose(*transforms))


STANDARD_NAMES = ["+ CatTensors, ExcludeTransform", "+ DoubleToFloat", "+ InitTracker", "+ StepCounter", "+ RewardSum"]


def rollout_case(env, steps: int, seed: int) -> Callable[[], None]:
    env.set_seed(seed)
    env.rollout(10, break_when_any_done=False)  # warm-up: first reset, spec caches

    def run() -> None:
        env.rollout(steps, break_when_any_done=False)

    return run


def bench_state(args, record: harness.Record) -> None:
    torch.manual_seed(args.seed)
    make = make_env("walker-walk", contexts="double", action_repeat=1, seed=args.seed)
    by_hand = walker_pipeline(with_context=False, seed=args.seed)
    expected = {k for k in make.observation_spec.keys(True, True) if not (isinstance(k, tuple) and k[0] == "context")}
    got = set(by_hand.observation_spec.keys(True, True))
    if expected != got:
        raise RuntimeError(f"the by-hand pipeline drifted from make_env: {sorted(map(str, expected ^ got))}")

    cases = {
        "raw dm_control (suite.load)": raw_dm_control_loop(args.steps, args.seed),
        "DMControlEnv": rollout_case(DMControlEnv("walker", "walk"), args.steps, args.seed),
    }
    if args.breakdown:
        cases["+ TransformedEnv(Compose())"] = rollout_case(
            walker_pipeline(False, upto=0, seed=args.seed), args.steps, args.seed
        )
        for i, name in enumerate(STANDARD_NAMES[:-1], start=1):
            cases[name] = rollout_case(walker_pipeline(False, upto=i, seed=args.seed), args.steps, args.seed)
    cases["make_env minus ContextTransform"] = rollout_case(by_hand, args.steps, args.seed)
    cases["make_env(contexts='double')"] = rollout_case(make, args.steps, args.seed)

    times = interleaved(cases, args.repeats, record, "a. state steps", baseline="DMControlEnv")
    per_step = {name: median(t) / args.steps for name, t in times.items()}
    rows = []
    for name, t in per_step.items():
        rows.append(
            [name, f"{1 / t:,.0f}", f"{1e6 * t:.0f}", f"{paired(times, 'DMControlEnv', name):.2f}x", iqr(times[name])]
        )
    print_table(
        f"a. walker-walk, random actions, action repeat 1 ({args.steps} steps x {args.repeats} rounds, median)",
        ["environment", "steps/s", "us/step", "vs DMControlEnv", "IQR"],
        rows,
    )
    if args.breakdown:
        print(
            "(the '+ ...' rows are cumulative: each adds one transform group to the row above it; "
            "'make_env minus ContextTransform' adds RewardSum)"
        )
    std, make_name = "make_env minus ContextTransform", "make_env(contexts='double')"

    def cost(a: str, b: str) -> float:  # median paired difference, us/step
        return median([1e6 * (x - y) / args.steps for x, y in zip(times[a], times[b], strict=True)])

    ratio = paired(times, "DMControlEnv", make_name)
    print(
        f"cost per step: standard TorchRL transforms {cost(std, 'DMControlEnv'):.0f} us, "
        f"ContextTransform {cost(make_name, std):.0f} us"
    )
    print(
        f"make_env / DMControlEnv = {ratio:.2f}x (goal >= {GOAL_STATE_RATIO}x: {verdict(ratio, GOAL_STATE_RATIO)}); "
        f"make_env / same pipeline without ContextTransform = {paired(times, std, make_name):.2f}x"
    )

    if args.profile:
        profile_make_env(make, args.steps)


def profile_make_env(env, steps: int, top: int = 20) -> None:
    profiler = cProfile.Profile()
    profiler.enable()
    env.rollout(steps, break_when_any_done=False)
    profiler.disable()
    out = io.StringIO()
    stats = pstats.Stats(profiler, stream=out)
    stats.sort_stats("tottime").print_stats(top)
    print(f"\ncProfile of make_env rollout({steps}), top {top} functions by own time (profiler overhead included):")
    lines = out.getvalue().splitlines()
    start = next(i for i, line in enumerate(lines) if line.strip().startswith("ncalls"))
    for line in lines[start - 4 if start >= 4 else 0 :]:
        if line.strip():
            print(line.replace("/tmp/venv/lib/python3.11/site-packages/", ""))


# b. Cost of one context change ----------------------------------------------------------
def carl_rebuild(xml: bytes, assets: dict, context: dict[str, float], seed: int) -> control.Environment:
    """A new ball_in_cup-catch environment compiled from XML edited as CARL does.

    Gear: the actuator's own gear, else the default class's (CARL falls back to
    1 there, see docs/envs.md), times the strength.
    """
    root = ET.fromstring(xml)
    option = root.find("option")
    if option is None:
        option = ET.SubElement(root, "option")
    option.set("gravity", f"0 0 {-context['gravity']}")
    default_motor = root.find("default/motor")
    default_gear = default_motor.get("gear", "1") if default_motor is not None else "1"
    strength = context.get("actuator_strength", 1.0)
    for motor in root.iter("motor"):
        if motor.get("joint") is not None:  # an actuator, not the default class
            gear = [float(g) * strength for g in motor.get("gear", default_gear).split()]
            motor.set("gear", " ".join(map(str, gear)))
    length = context["string_length"]
    root.find("tendon/spatial[@name='string']").set("range", f"0 {length}")
    ball = root.find(".//body[@name='ball']")
    pos = [float(v) for v in ball.get("pos").split()]
    pos[2] += 0.3 - length
    ball.set("pos", " ".join(map(str, pos)))
    physics = ball_in_cup.Physics.from_xml_string(ET.tostring(root), assets)
    return control.Environment(physics, ball_in_cup.BallInCup(random=seed), time_limit=20, control_timestep=0.02)


def max_model_difference(a, b) -> tuple[float, str]:
    """Largest absolute difference over every numeric array of two MjModels."""
    worst, where = 0.0, ""
    for name in dir(a):
        if name.startswith("_"):
            continue
        x = getattr(a, name)
        if not isinstance(x, np.ndarray) or x.dtype.kind not in "fiu":
            continue
        y = getattr(b, name)
        if x.shape != y.shape:
            return float("inf"), name
        if x.size:
            d = float(np.max(np.abs(x.astype(np.float64) - y.astype(np.float64))))
            if d > worst:
                worst, where = d, name
    for name in ("gravity", "timestep"):
        d = float(np.max(np.abs(np.asarray(getattr(a.opt, name)) - np.asarray(getattr(b.opt, name)))))
        if d > worst:
            worst, where = d, f"opt.{name}"
    return worst, where


def bench_context_change(args, record: harness.Record) -> None:
    contexts = ContextSet.from_name("ball_in_cup-catch", "double", seed=args.seed)
    env = suite.load("ball_in_cup", "catch", task_kwargs={"random": args.seed})
    setter = ContextualPhysics(env, "ball_in_cup-catch")
    xml, assets = ball_in_cup.get_model_and_assets()
    n_apply, n_rebuild = 200, args.rebuilds
    state = {"i": 0}

    def apply() -> None:
        for _ in range(n_apply):
            setter.apply(contexts[state["i"] % len(contexts)])
            state["i"] += 1

    def rebuild() -> None:
        for _ in range(n_rebuild):
            carl_rebuild(xml, assets, contexts[state["i"] % len(contexts)], args.seed)
            state["i"] += 1

    def reset() -> None:
        for _ in range(n_apply // 10):
            env.reset()

    cases = {"apply": apply, "rebuild": rebuild, "reset": reset}
    times = interleaved(cases, args.repeats, record, "b. context change", baseline="apply")
    t_apply = median(times["apply"]) / n_apply
    t_rebuild = median(times["rebuild"]) / n_rebuild
    t_reset = median(times["reset"]) / (n_apply // 10)

    # Same physics either way: compare the compiled models of one context.
    check = contexts[3]
    setter.apply(check)
    diff, field = max_model_difference(env.physics.model.ptr, carl_rebuild(xml, assets, check, 0).physics.model.ptr)

    speedup = paired(times, "rebuild", "apply", n_apply / n_rebuild)
    shown = {k: round(v, 3) for k, v in check.items()}
    print_table(
        f"b. one context change, ball_in_cup-catch, gravity + string_length ({args.repeats} rounds, median)",
        ["method", "us/change", "vs in place", "IQR"],
        [
            ["in place: ContextualPhysics.apply", f"{1e6 * t_apply:,.1f}", "1x", iqr(times["apply"])],
            [
                "CARL: edit XML + from_xml_string + Environment",
                f"{1e6 * t_rebuild:,.0f}",
                f"{speedup:,.0f}x",
                iqr(times["rebuild"]),
            ],
            [
                "(for scale: env.reset(), needed either way)",
                f"{1e6 * t_reset:,.0f}",
                f"{paired(times, 'reset', 'apply', n_apply / (n_apply // 10)):,.1f}x",
                iqr(times["reset"]),
            ],
        ],
    )
    print(
        f"in place is {speedup:,.0f}x cheaper (goal >= {GOAL_CONTEXT_SPEEDUP:.0f}x: "
        f"{verdict(speedup, GOAL_CONTEXT_SPEEDUP)}); "
        f"same physics: in-place vs rebuilt model for {shown}, max |diff| over all MjModel arrays "
        f"{diff:.1e}" + (f" (in {field})" if field else "")
    )


# c. Pixel throughput ---------------------------------------------------------------------
def bench_pixels(args, record: harness.Record) -> None:
    torch.manual_seed(args.seed)
    cases = {}
    for fast in (True, False):
        env = make_env("ball_in_cup-catch", modality="pixels", fast_render=fast, image_size=64, seed=args.seed)
        cases[f"fast_render={fast}"] = rollout_case(env, args.pixel_steps, args.seed)
    times = interleaved(cases, args.repeats, record, "c. pixel steps", baseline="fast_render=False")
    per_step = {name: median(t) / args.pixel_steps for name, t in times.items()}
    print_table(
        f"c. pixels, ball_in_cup-catch, 64x64, action repeat 2, random actions "
        f"({args.pixel_steps} steps x {args.repeats} rounds, median)",
        ["make_env(modality='pixels')", "steps/s", "ms/step", "vs default quality", "IQR"],
        [
            [
                name,
                f"{1 / t:,.0f}",
                f"{1e3 * t:.2f}",
                f"{paired(times, 'fast_render=False', name):.1f}x",
                iqr(times[name]),
            ]
            for name, t in per_step.items()
        ],
    )
    ratio = paired(times, "fast_render=False", "fast_render=True")
    print(f"fast_render=True / fast_render=False = {ratio:.1f}x steps/s")


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=500, help="steps per state-based measurement")
    parser.add_argument("--pixel-steps", type=int, default=40, help="agent steps per pixel measurement")
    parser.add_argument("--rebuilds", type=int, default=5, help="XML rebuilds per context-change measurement")
    parser.add_argument("--repeats", type=int, default=15, help="rounds of measurements (medians reported)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument(
        "--only",
        nargs="+",
        choices=["state", "context", "pixels"],
        default=["state", "context", "pixels"],
        help="which tables to print",
    )
    parser.add_argument("--breakdown", action="store_true", help="cost of each standard TorchRL transform")
    parser.add_argument("--profile", action="store_true", help="cProfile of make_env's rollout")
    harness.add_json_argument(parser)
    args = parser.parse_args(argv)
    torch.set_num_threads(1)
    record = harness.Record("bench_envs.py", args)
    print(f"torchrl_dali environment benchmark (torch {torch.__version__}, threads {torch.get_num_threads()})")
    start = time.perf_counter()
    if "state" in args.only:
        bench_state(args, record)
    if "context" in args.only:
        bench_context_change(args, record)
    if "pixels" in args.only:
        bench_pixels(args, record)
    print(f"\ntotal {time.perf_counter() - start:.0f} s")
    record.write(args.json)


if __name__ == "__main__":
    main()
