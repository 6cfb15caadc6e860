"""Lean stack vs TorchRL's code: one DALI update per option, interleaved, one thread (issue 27, step 1).

For each preset (``cpu``: the ``cpu`` training preset, tiny model, 16 x 32, K = 32, 128 imagination starts;
``small``: the paper preset, DreamerV3 *small*, 16 x 64, K = 64; ``test``: the test preset, seconds) it builds
one agent per option exactly as training does (``make_config`` + ``build_agent``, same seed: same initial
weights), walker-walk sizes (observation 24, action 6), and times the full update (forward, backward,
gradient clipping, Adam step, slow critic) on one fixed synthetic replay sample:

- ``lean``: today's default (``lean=True``: FusedRSSM posterior rollout and imagined prior, MLPHeads and the
  lean model terms, LeanActor / LeanCritic) -- the baseline of every ratio;
- ``torchrl``: ``lean=False``, eager: TorchRL's ``RSSMRolloutV3`` loop (``_DreamerV3BlockGRU`` per step),
  ``DreamerV3ModelLoss.forward``, the TensorDict actor / critic paths;
- ``torchrl+compile``: ``torchrl`` with ``Agent.compile("update")`` (``torch.compile`` of forward + backward);
- ``torchrl+scan``: ``torchrl`` with TorchRL 0.15's ``RSSMRolloutV3.compile_rollout("scan")`` (the
  higher-order scan, compiled) on the posterior rollout; only where our rollout keeps TorchRL's tensor path
  (not ``ContextRSSMRolloutV3``: deep integration, ``shallow_input="recurrence"``). ``DreamerV3BlockGRU``'s
  ``recurrent_backend="scan" | "triton"`` does not apply: see :data:`NOT_APPLICABLE`;
- ``torchrl+stepper``: TorchRL's ``DreamerV3OptimizationStepper(compile_train_step=True)`` (its compiled
  forward + backward, which also switches the rollout to the unrolled scan) around ``Agent.losses``, through
  :class:`AgentLossAdapter` (the stepper's loss interface) and :class:`ClippingOptimizer` (our per-group
  gradient clipping before Adam);
- ``torchrl+<piece>``: ``torchrl`` with one lean piece switched back on (``fused-rollout``: FusedRSSM posterior
  rollout; ``lean-heads``: MLPHeads + lean model terms; ``fused-imagination``: FusedRSSM imagined prior;
  ``lean-actor-critic``: LeanActor / LeanCritic): what each piece pays on its own, ``pays`` =
  ``median(torchrl) / median(option)``.

Before timing, each option computes its losses and gradients once on the same sample from the same random
state (compiled options: that first call compiles, its time is reported apart, ``compile_s``), and the largest
difference from lean's is reported (``loss_diff``, ``grad_diff``; ``same`` when both are within ``1e-3``
relative to the largest magnitude of the reference tensor). Compiled options run with
``torch._inductor.config.fallback_random = True`` so that their random draws equal eager's (else the
straight-through samples differ and no comparison is possible). Then the options run in interleaved rounds
(ABC ABC ...), after one untimed update each; the table gives median wall and process-CPU seconds and the
ratios to ``lean`` from the same run. The ``uptime`` load before and after is recorded.

Run (from the repository root). The eager ``cpu`` options take ~15 minutes on a 2-core CPU at load 15. Each compile
takes longer: the scan compiled in 29 minutes cold and 10 minutes with TorchInductor's cache, at ~5 % of a core.
The whole-update compiles had not finished after an hour there. Run::

    OMP_NUM_THREADS=1 nice -n 10 python benchmarks/bench_lean_stack.py --presets cpu,small --json lean_stack.json

``--options`` picks options (default: all of them for ``cpu`` and ``test``, the five a-e for ``small``),
``--rounds`` overrides the per-preset rounds (``cpu`` 15, ``small`` 3, ``test`` 2), ``--compile-timeout``
bounds each compile (seconds; an option that exceeds it is reported as failed).
"""

from __future__ import annotations

import argparse
import contextlib
import datetime
import os
import signal
import sys
import time
import traceback
from collections.abc import Callable
from dataclasses import dataclass, field

import torch
from tensordict import TensorDict
from torch import nn

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import harness  # noqa: E402
from bench_update import _env, synthetic_sample  # noqa: E402

#: Preset name -> (make_config preset, default rounds).
PRESETS = {"cpu": ("cpu", 15), "small": ("paper", 3), "test": ("test", 2)}
#: The lean pieces and the flags that switch each on (``Agent.lean`` sets all of them).
PIECES = {
    "fused-rollout": ("world_model.lean_rssm",),
    "lean-heads": ("world_model_loss.lean",),
    "fused-imagination": ("actor_loss.imagination.lean",),
    "lean-actor-critic": ("actor_loss.lean", "value_loss.lean"),
}
MAIN_OPTIONS = ("lean", "torchrl", "torchrl+compile", "torchrl+scan", "torchrl+stepper")
OPTIONS = MAIN_OPTIONS + tuple(f"torchrl+{piece}" for piece in PIECES)
COMPILED = ("torchrl+compile", "torchrl+scan", "torchrl+stepper")
#: Same losses and gradients: largest difference within this fraction of the reference tensor's largest magnitude.
SAME_RTOL = 1e-3
#: What each option runs on TorchRL's code (the rest is this package's).
TORCHRL_CODE = {
    "lean": "TorchRL's module classes hold the parameters, but none of their forwards runs (FusedRSSM rollout and "
    "imagined prior, MLPHeads, lean model terms, LeanActor/LeanCritic); TorchRL's code that runs: symlog/symexp, "
    "two_hot_encode, DreamerV3ActorLoss's lambda_target/return scaling (TD-lambda estimator), SoftUpdate",
    "torchrl": "RSSMRolloutV3's tensor loop (RSSMPriorV3 with _DreamerV3BlockGRU, RSSMPosteriorV3, per step), "
    "DreamerV3ModelLoss.forward over the TensorDictSequential world model (DreamerV3MLP heads, SymExpTwoHot), "
    "the prior module per imagination step (our loop, not DreamerEnv), the TensorDict actor/critic modules, "
    "DreamerV3ValueLoss.forward, lambda_target/return scaling, SoftUpdate; DALIActorLoss.forward is ours (a "
    "copy of DreamerV3ActorLoss.forward with our imagination); the context losses are ours on every path",
    "torchrl+compile": "as torchrl, forward + backward under torch.compile (Agent.compile('update'))",
    "torchrl+scan": "as torchrl, the posterior rollout as RSSMRolloutV3._scan (higher-order scan, compiled)",
    "torchrl+stepper": "as torchrl, stepped by DreamerV3OptimizationStepper (its compiled forward + backward, "
    "RSSMRolloutV3's scan unrolled by 8)",
}
#: TorchRL 0.15 recurrent backends that have no place in this update, and why.
NOT_APPLICABLE = {
    'DreamerV3BlockGRU(recurrent_backend="scan")': "a batch-major sequence GRU over an input sequence known in "
    "advance; the RSSM's GRU input at step t holds z_(t-1), sampled from the posterior of step t-1, so the "
    "posterior rollout cannot be written as one such call; RSSMPriorV3(recurrent_model='block_gru') builds the "
    "per-step _DreamerV3BlockGRU (three input projections), not DreamerV3BlockGRU (one input projection), and "
    "takes no recurrent_backend",
    'DreamerV3BlockGRU(recurrent_backend="triton")': "as scan, and Triton kernels need a CUDA GPU (this benchmark "
    "is the CPU update)",
}


class AgentLossAdapter(nn.Module):
    """The interface ``DreamerV3OptimizationStepper`` reads from its ``DreamerV3Loss``, around ``Agent.losses``.

    The stepper selects ``in_keys`` from the sample, reshapes ``tensor_keys.is_init`` and the value loss's
    ``done`` / ``terminated``, walks ``modules()`` (RSSMRolloutV3 -> scan) and ``buffers()`` (restored after
    warm-up), and writes the output's ``replay_context`` back into the sample (for its replay-value term; our
    losses have none, so it is an empty TensorDict of the sample's shape).
    """

    def __init__(self, agent, sample):
        super().__init__()
        self.agent = agent
        self.parts = agent.modules()  # registers every module, parameter and buffer
        self.value_loss = agent.value_loss
        self.in_keys = list(sample.keys(True, True))
        self.tensor_keys = type("Keys", (), {"is_init": "is_init", "replay_context": "replay_context"})()

    def forward(self, sample):
        losses = self.agent.losses(sample)
        losses.set("replay_context", TensorDict({}, sample.batch_size, device=sample.device))
        return losses


class ClippingOptimizer:
    """The agent's Adam with :meth:`Agent.clip_gradients` before each step (the stepper only calls ``step``)."""

    def __init__(self, agent, optimizer):
        self.agent, self.optimizer = agent, optimizer

    @property
    def param_groups(self):
        return self.optimizer.param_groups

    def zero_grad(self, set_to_none: bool = True) -> None:
        self.optimizer.zero_grad(set_to_none=set_to_none)

    def step(self) -> None:
        self.agent.clip_gradients()
        self.optimizer.step()


@dataclass
class Option:
    """One built option: ``first`` computes losses + gradients (compiling where it compiles), ``update`` trains."""

    name: str
    agent: object
    first: Callable[[], TensorDict]
    update: Callable[[], object]
    notes: list[str] = field(default_factory=list)


def _set_flag(agent, dotted: str, value: bool) -> None:
    *path, attr = dotted.split(".")
    obj = agent
    for part in path:
        obj = getattr(obj, part)
    setattr(obj, attr, value)


def build_config(preset: str, variant: str):
    from torchrl_dali.training.config import make_config

    return make_config(variant, "walker-walk", preset=PRESETS[preset][0])


def build_option(name: str, config, sample) -> Option:
    """The agent of ``name`` (seed 0: the same initial weights for every option) and its two calls."""
    from torchrl.trainers.algorithms import DreamerV3OptimizationStepper

    from torchrl_dali.training.loop import build_agent

    torch.manual_seed(0)
    agent = build_agent(config, _env(), compile=False)
    agent.lean = name == "lean"
    optimizer = agent.optimizer()
    notes = []
    if name.startswith("torchrl+") and name[len("torchrl+") :] in PIECES:
        for flag in PIECES[name[len("torchrl+") :]]:
            _set_flag(agent, flag, True)
    if name == "torchrl+compile":
        agent.compile("update")
    elif name == "torchrl+scan":
        agent.world_model.rollout.compile_rollout("scan")  # raises for ContextRSSMRolloutV3
    if name == "torchrl+stepper":
        stepper = DreamerV3OptimizationStepper(
            AgentLossAdapter(agent, sample),
            ClippingOptimizer(agent, optimizer),
            agent.target_updater,
            compile_train_step=True,
            cudagraph=False,
            warmup_steps=1,
        )

        def first():
            stepper.warmup(sample)  # compiles; restores buffers and the random state, no optimizer step
            return stepper._train_step(stepper._prepare_sample(sample))

        return Option(name, agent, first, lambda: stepper.step(None, sample), notes)

    def first():
        optimizer.zero_grad(set_to_none=True)
        return (agent._forward_backward_fn or agent.forward_backward)(sample)

    return Option(name, agent, first, lambda: agent.update(sample, optimizer), notes)


def gradients(agent) -> dict[str, torch.Tensor]:
    return {f"{group}/{i}": p.grad for group, ps in agent.param_groups.items() for i, p in enumerate(ps)}


def loss_values(losses) -> dict[str, torch.Tensor]:
    return {key: value.detach() for key, value in losses.items() if isinstance(key, str) and key.startswith("loss_")}


@contextlib.contextmanager
def time_limit(seconds: float):
    """Raises ``TimeoutError`` in the main thread after ``seconds`` (``0``: no limit)."""
    if not seconds:
        yield
        return

    def expire(signum, frame):
        raise TimeoutError(f"exceeded the {seconds:.0f} s limit")

    previous = signal.signal(signal.SIGALRM, expire)
    signal.setitimer(signal.ITIMER_REAL, seconds)
    try:
        yield
    finally:
        signal.setitimer(signal.ITIMER_REAL, 0)
        signal.signal(signal.SIGALRM, previous)


def run_preset(preset: str, variant: str, options: list[str], rounds: int, compile_timeout: float, log) -> dict:
    config = build_config(preset, variant)
    from torchrl_dali.training.loop import build_agent

    torch.manual_seed(0)
    length = build_agent(config, _env(), compile=False).sample_length(config.sequence_length)
    sample = synthetic_sample(config.batch_size, length)
    result = {
        "config": {
            "variant": variant,
            "make_config_preset": PRESETS[preset][0],
            "batch": config.batch_size,
            "sequence_length": config.sequence_length,
            "sample_length": length,
            "window": config.window,
            "deter": config.model.deter,
            "imagination_starts": config.agent.imagination_starts,
            "rounds": rounds,
        },
        "options": {},
    }
    built, reference = {}, None
    for name in options:
        row = {"torchrl_code": TORCHRL_CODE.get(name, "as torchrl, with one lean piece: " + name[8:])}
        result["options"][name] = row
        try:
            option = build_option(name, config, sample)
            torch.manual_seed(1)
            t0 = time.perf_counter()
            with time_limit(compile_timeout if name in COMPILED else 0):
                losses = option.first()
            row["first_call_s"] = time.perf_counter() - t0
            if name in COMPILED:
                row["compile_s"] = row["first_call_s"]
            values = {"losses": loss_values(losses), "grads": gradients(option.agent)}
        except Exception as error:  # an option that cannot run is a finding, reported with its error
            row["status"] = "error"
            row["error"] = f"{type(error).__name__}: {error}"[:2000]
            row["traceback"] = traceback.format_exc()[-3000:]
            log(f"  {name}: {row['error'][:300]}")
            continue
        row["status"] = "ok"
        if name == "lean":
            reference = values
        if reference is not None:
            loss_diff = harness.max_abs_difference(reference["losses"], values["losses"])
            grad_diff = harness.max_abs_difference(reference["grads"], values["grads"])
            row.update(
                loss_diff=loss_diff["abs"],
                loss_rel=loss_diff["rel"],
                grad_diff=grad_diff["abs"],
                grad_rel=grad_diff["rel"],
                missing=loss_diff["missing"] + grad_diff["missing"],
                same=loss_diff["rel"] <= SAME_RTOL and grad_diff["rel"] <= SAME_RTOL and not grad_diff["missing"],
            )
        built[name] = option
        log(f"  {name}: first call {row['first_call_s']:.1f} s")
    if "lean" not in built:
        raise RuntimeError(f"preset {preset}: the lean baseline did not run: {result['options']['lean'].get('error')}")
    times = harness.interleaved_rounds({name: option.update for name, option in built.items()}, rounds, warmup=1)
    summary = harness.summarize(times, baseline="lean")
    for name, stats in summary.items():
        row = result["options"][name]
        row.update(stats, wall=times[name]["wall"], cpu=times[name]["cpu"])
    if "torchrl" in summary:
        for name, stats in summary.items():
            result["options"][name]["pays_cpu"] = summary["torchrl"]["median_cpu"] / stats["median_cpu"]
            result["options"][name]["pays_wall"] = summary["torchrl"]["median_wall"] / stats["median_wall"]
    result["decision"] = decide(result["options"])
    return result


def decide(rows: dict, clock: str = "cpu") -> dict:
    """The README's rule on one preset: the best TorchRL-based option (b-e) that computes lean's values."""
    candidates = {
        name: row[f"ratio_{clock}"]
        for name, row in rows.items()
        if name in MAIN_OPTIONS[1:] and row.get("status") == "ok" and row.get("same") and f"ratio_{clock}" in row
    }
    if not candidates:
        return {"best": None, "ratio": None, "retire_lean": None, "clock": clock}
    best = min(candidates, key=candidates.get)
    pieces = {
        name[8:]: row.get(f"pays_{clock}")
        for name, row in rows.items()
        if name[8:] in PIECES and row.get("status") == "ok"
    }
    return {
        "best": best,
        "ratio": candidates[best],
        "retire_lean": candidates[best] <= 1.25,
        "clock": clock,
        "pieces_paying_1.25x": sorted(p for p, pays in pieces.items() if pays is not None and pays >= 1.25),
    }


COLUMNS = [
    ("name", "option", ""),
    ("status", "status", ""),
    ("compile_s", "compile s", ".1f"),
    ("median_wall", "wall s", ".3f"),
    ("ratio_wall", "x lean", ".2f"),
    ("median_cpu", "cpu s", ".3f"),
    ("ratio_cpu", "x lean", ".2f"),
    ("pays_cpu", "pays (cpu)", ".2f"),
    ("loss_diff", "loss diff", ".1e"),
    ("grad_diff", "grad diff", ".1e"),
    ("grad_rel", "grad rel", ".1e"),
    ("same", "same", ""),
]


def main(argv: list[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--presets", default="cpu,small", help="comma-separated: cpu, small, test (default cpu,small)")
    parser.add_argument("--options", default=None, help=f"comma-separated subset of {', '.join(OPTIONS)}")
    parser.add_argument("--rounds", type=int, default=None, help="timed rounds (default per preset: cpu 15, small 3)")
    parser.add_argument("--variant", default="dali-s-x")
    parser.add_argument("--compile-timeout", type=float, default=3600.0, help="seconds per compile (0: no limit)")
    parser.add_argument("--json", default=None, metavar="PATH", help="write the results as JSON")
    parser.add_argument(
        "--report", nargs="+", metavar="JSON", help="print one table from saved runs (each ratio from its own run)"
    )
    args = parser.parse_args(argv)
    if args.report:
        print(combined_report(args.report))
        return {}
    presets = [p for p in args.presets.split(",") if p]
    unknown = sorted(set(presets) - set(PRESETS))
    if unknown or not presets:
        parser.error(f"unknown presets {unknown or args.presets!r}; allowed presets are {sorted(PRESETS)}")
    chosen = None if args.options is None else [o for o in args.options.split(",") if o]
    if chosen is not None:
        bad = sorted(set(chosen) - set(OPTIONS))
        if bad or not chosen:
            parser.error(f"unknown options {bad or args.options!r}; allowed options are {list(OPTIONS)}")
        if "lean" not in chosen:
            chosen = ["lean", *chosen]  # the baseline of every ratio
    if args.rounds is not None and args.rounds < 1:
        parser.error(f"--rounds must be >= 1, got {args.rounds}")
    torch.set_num_threads(1)
    torch._inductor.config.fallback_random = True

    def log(message):
        print(message, file=sys.stderr, flush=True)

    import torchrl

    payload = {
        "meta": {
            "command": " ".join([os.path.basename(sys.argv[0]), *(argv if argv is not None else sys.argv[1:])]),
            "date_utc": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
            "torch": torch.__version__,
            "torchrl": torchrl.__version__,
            "threads": torch.get_num_threads(),
            "OMP_NUM_THREADS": os.environ.get("OMP_NUM_THREADS"),
            "fallback_random": True,
            "same_rtol": SAME_RTOL,
            "not_applicable": NOT_APPLICABLE,
            "load_before": harness.load_average(),
        },
        "presets": {},
    }
    for preset in presets:
        options = chosen or list(MAIN_OPTIONS if preset == "small" else OPTIONS)
        rounds = args.rounds or PRESETS[preset][1]
        log(f"== preset {preset}: {len(options)} options, {rounds} rounds")
        t0 = time.perf_counter()
        payload["presets"][preset] = run_preset(preset, args.variant, options, rounds, args.compile_timeout, log)
        payload["presets"][preset]["seconds"] = time.perf_counter() - t0
        if args.json:  # after each preset: a later preset's failure keeps the earlier ones
            harness.write_json(args.json, payload)
    payload["meta"]["load_after"] = harness.load_average()
    if args.json:
        harness.write_json(args.json, payload)
    print_report(payload)
    return payload


def print_report(payload: dict) -> None:
    meta = payload["meta"]
    print(
        f"torch {meta['torch']}, torchrl {meta['torchrl']}, threads {meta['threads']}, "
        f"OMP_NUM_THREADS={meta['OMP_NUM_THREADS']}, inductor fallback_random={meta['fallback_random']}"
    )
    print(f"load before: {meta['load_before']['uptime']}")
    for preset, result in payload["presets"].items():
        c = result["config"]
        print(
            f"\n== {preset} preset ({c['variant']}, {c['batch']} x {c['sequence_length']} world-model steps, sample "
            f"{c['sample_length']}, K = {c['window']}, deter {c['deter']}, imagination starts "
            f"{c['imagination_starts'] or 'all'}; median of {c['rounds']} interleaved rounds, one update each) =="
        )
        rows = [{"name": name, **row} for name, row in result["options"].items()]
        print(harness.format_table(rows, COLUMNS))
        for row in rows:
            if row.get("status") == "error":
                print(f"  {row['name']} failed: {row['error'][:500]}")
        d = result["decision"]
        if d["best"] is not None:
            verdict = "retire the lean stack" if d["retire_lean"] else "keep only pieces paying >= 1.25x"
            print(
                f"  rule ({d['clock']} time): best TorchRL-based option with lean's values: {d['best']} at "
                f"{d['ratio']:.2f}x lean -> {verdict}; pieces paying >= 1.25x alone: "
                f"{d['pieces_paying_1.25x'] or 'none'}"
            )
    print(f"\nload after: {meta.get('load_after', {}).get('uptime')}")
    print("not applicable: " + "; ".join(f"{k}: {v}" for k, v in meta["not_applicable"].items()))


def combined_report(paths: list[str]) -> str:
    """One table over saved runs: each option's ratio to the lean baseline timed in its own run."""
    import json

    rows = []
    for path in paths:
        payload = json.loads(open(path).read())
        load = (
            payload["meta"]["load_before"]["loadavg"][0],
            payload["meta"].get("load_after", {}).get("loadavg", [None])[0],
        )
        for preset, result in payload["presets"].items():
            lean = result["options"]["lean"]
            for name, row in result["options"].items():
                rows.append(
                    {
                        "run": os.path.basename(path),
                        "preset": preset,
                        "name": name,
                        **row,
                        "lean_cpu": lean.get("median_cpu"),
                        "load": f"{load[0]:.1f}/{load[1]:.1f}" if load[1] is not None else f"{load[0]:.1f}/-",
                        "rounds": result["config"]["rounds"],
                    }
                )
    columns = [
        ("run", "run", ""),
        ("preset", "preset", ""),
        ("rounds", "rounds", ""),
        ("load", "load before/after", ""),
        *COLUMNS[:6],
        ("lean_cpu", "lean cpu s (same run)", ".3f"),
        *COLUMNS[6:],
    ]
    return harness.format_table(rows, columns)


if __name__ == "__main__":
    main()
