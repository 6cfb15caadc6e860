"""Cost of one full update (world model + context + actor + value, optimizer steps included).

Prints, for featurized walker-walk sizes (observation 24, action 6):

1. parameter counts of the seven variants at the ``small`` preset (paper: 15.73M
   Dreamer-DR vs 16.45M DALI-S, Appendix C);
2. ``small`` preset, batch 16 x sequence 64 (K = 64): time and peak memory of
   one update for Dreamer-DR with TorchRL's own DreamerV3 losses
   (``DreamerV3ModelLoss``, ``DreamerV3ActorLoss`` imagining through
   ``DreamerEnv``, ``DreamerV3ValueLoss``), Dreamer-DR through this package's
   losses and each DALI variant, with ratios (goal: DALI-S-χ <= 1.15x Dreamer-DR).
   The configurations run interleaved (the machine is shared: each round sees
   the same load), best of the timed rounds. Memory (CPU: no allocator peak
   counter): the activations autograd saves for the backward of one update
   (unique storages, parameters excluded), and parameters + gradients + Adam moments;
3. ``tiny`` preset: updates per second at batch 16 x sequence 64 and 16 x 16
   (by wall clock and by process CPU time) and the ratio to TorchRL's recipe
   (goal: >= 5x), for the default settings (every variant imagines from all
   ``B x L`` posterior states, as DreamerV3) and for the opt-in *cheap* settings
   (``imagination_starts``: a random subset of 128 start states; ``history=K-2``
   for the -x variants, see :data:`CHEAP_STARTS`); every configuration runs TorchRL's
   modules (the lean stack, the default before issue 27, is retired);
   then the time split of one DALI-S-χ update, default and cheap, and the
   heaviest operators;
4. optionally (``--compile SECONDS``, ``--compile-scopes``), ``Agent.compile("steps")``
   (one world-model rollout step and one imagination step compiled) and
   ``Agent.compile("update")`` (the whole forward + backward), each in a
   subprocess bounded to ``SECONDS``: the compiling update's time and the
   speed-up (CPU time), default and cheap.

Run with ``OMP_NUM_THREADS=1 python benchmarks/bench_update.py`` (about 5
minutes on a 2-core CPU, longer when it is shared; ``--repeats 1`` or
``--quick``, which skips the small-preset timings, for less). ``--phases VARIANT ... [--cheap]``: only the
time split and operator profile of one tiny update of each variant (seconds).
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import time

import torch
from tensordict import TensorDict

OBS, ACT = 24, 6
SMALL_CONFIGS = ["torchrl-dreamer", "dreamer-dr", "dali-s", "dali-s-x", "dali-d", "dali-d-x"]
PAPER_PARAMS = {"dreamer-dr": 15.73e6, "dali-s": 16.45e6}


def synthetic_sample(batch: int, time_steps: int, seed: int = 0) -> TensorDict:
    """Random featurized walker sequences with one episode boundary in the middle."""
    g = torch.Generator().manual_seed(seed)
    obs = torch.randn(batch, time_steps + 1, OBS, generator=g)
    next_obs = obs[:, 1:].clone()
    is_init = torch.zeros(batch, time_steps, 1, dtype=torch.bool)
    done = torch.zeros(batch, time_steps, 1, dtype=torch.bool)
    mid = time_steps // 2
    is_init[:, mid] = True
    done[:, mid - 1] = True
    context = {
        "gravity": torch.full((batch, time_steps, 1), 9.81),
        "actuator_strength": torch.ones(batch, time_steps, 1),
    }
    return TensorDict(
        {
            "observation": obs[:, :-1],
            "action": torch.rand(batch, time_steps, ACT, generator=g) * 2 - 1,
            "is_init": is_init,
            "context": context,
            "next": {
                "observation": next_obs,
                "reward": torch.rand(batch, time_steps, 1, generator=g),
                "done": done,
                "terminated": torch.zeros(batch, time_steps, 1, dtype=torch.bool),
                "context": dict(context),
            },
        },
        [batch, time_steps],
    )


def _env():
    from torchrl_dali.envs import make_env

    return make_env("walker-walk")


class Update:
    """One full update of a configuration (``torchrl-dreamer`` or a variant name)."""

    def __init__(
        self,
        config: str,
        size: str,
        window: int = 64,
        overrides: dict | None = None,
        device: str | None = None,
    ):
        from torchrl.objectives import DreamerV3ModelLoss

        from torchrl_dali.agent import make_agent, make_torchrl_actor_loss

        variant = "dreamer-dr" if config == "torchrl-dreamer" else config
        self.agent = make_agent(variant, _env(), size=size, window=window, device=device, **(overrides or {}))
        self.optimizer = self.agent.optimizer()
        self.torchrl = config == "torchrl-dreamer"
        if self.torchrl:
            agent = self.agent
            self.model_loss = DreamerV3ModelLoss(
                agent.world_model,
                kl_mode="separate",
                lambda_dynamic=agent.config.lambda_dynamic,
                lambda_representation=agent.config.lambda_representation,
                unimix=agent.config.unimix,
                free_bits=agent.config.free_bits,
                lambda_continue=1.0,
                num_reward_bins=agent.size.num_bins,
            )
            self.model_loss.set_keys(pixels="observation", reco_pixels=agent.world_model.reco_key)
            self.actor_loss = make_torchrl_actor_loss(agent)

    def sample_length(self, sequence_length: int) -> int:
        return sequence_length if self.torchrl else self.agent.sample_length(sequence_length)

    def losses(self, sample):
        if not self.torchrl:
            return self.agent.losses(sample)
        sample = sample.copy()
        size = self.agent.size
        sample.set("state", torch.zeros(*sample.shape, size.state_dim, device=sample.device))
        sample.set("belief", torch.zeros(*sample.shape, size.deter, device=sample.device))
        model, out = self.model_loss(sample)
        start = TensorDict(
            {
                "state": out["next", "state"].detach().reshape(-1, size.state_dim),
                "belief": out["next", "belief"].detach().reshape(-1, size.deter),
            },
            [out.numel()],
        )
        actor, imagined = self.actor_loss(start)
        value, _ = self.agent.value_loss(imagined.detach())
        return model.apply(lambda v: v.reshape(())).update(actor).update(value)

    def __call__(self, sample):
        if not self.torchrl:  # Agent.update: what training runs (and Agent.compile("update") compiles)
            return self.agent.update(sample, self.optimizer)
        losses = self.losses(sample)
        total = sum(v for k, v in losses.items() if k.startswith("loss_"))
        self.optimizer.zero_grad(set_to_none=True)
        total.backward()
        self.agent.clip_gradients()
        self.optimizer.step()
        self.agent.target_updater.step()
        return losses


def saved_activation_mb(update: Update, sample) -> float:
    """Memory autograd holds for the backward of one update: unique saved storages, parameters excluded."""
    params = {p.untyped_storage().data_ptr() for ps in update.agent.param_groups.values() for p in ps}
    storages: dict[int, int] = {}

    def pack(tensor):
        storage = tensor.untyped_storage()
        if storage.data_ptr() not in params:
            storages[storage.data_ptr()] = storage.nbytes()
        return tensor

    with torch.autograd.graph.saved_tensors_hooks(pack, lambda tensor: tensor):
        losses = update.losses(sample)
    total = sum(v for k, v in losses.items() if k.startswith("loss_"))
    total.backward()
    update.optimizer.zero_grad(set_to_none=True)
    return sum(storages.values()) / 2**20


def state_mb(update: Update) -> float:
    """Parameters, gradients and Adam's two moments."""
    params = [p for ps in update.agent.param_groups.values() for p in ps]
    return 4 * sum(p.numel() * p.element_size() for p in params) / 2**20


def _spawn(args: list[str], timeout: float | None = None) -> dict | None:
    cmd = [sys.executable, os.path.abspath(__file__), *args]
    try:
        out = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout, check=True).stdout
    except subprocess.TimeoutExpired:
        return None
    except subprocess.CalledProcessError as error:
        raise RuntimeError(f"worker {args} failed:\n{error.stderr[-3000:]}") from None
    return json.loads(out.strip().splitlines()[-1])


def parameter_counts() -> None:
    from torchrl_dali.agent import make_agent
    from torchrl_dali.modules.variants import VARIANTS

    print("== parameters, small preset, featurized walker (obs 24, action 6) ==")
    print(
        f"{'variant':<11} {'total':>9} {'world model':>12} {'context':>9} {'actor':>9} {'critic':>9}"
        f" {'+slow critic':>13} {'paper':>7}"
    )
    env = _env()
    for name in VARIANTS:
        agent = make_agent(name, env, size="small")
        n = {k: sum(p.numel() for p in ps) for k, ps in agent.param_groups.items()}
        total = sum(n.values())
        paper = PAPER_PARAMS.get(name)
        print(
            f"{name:<11} {total / 1e6:8.2f}M {n['world_model'] / 1e6:11.2f}M {n['context'] / 1e6:8.2f}M "
            f"{n['actor'] / 1e6:8.2f}M {n['critic'] / 1e6:8.2f}M {(total + n['critic']) / 1e6:12.2f}M "
            f"{(f'{paper / 1e6:.2f}M' if paper else ''):>7}"
        )


def small_timings(repeats: int) -> None:
    print("\n== one update, small preset, batch 16 x sequence 64, K = 64 (eager, 1 thread) ==")
    print("   (configurations interleaved, best of the timed rounds after a warm-up forward + backward)")
    updates, samples = {}, {}
    for config in SMALL_CONFIGS:
        torch.manual_seed(0)
        updates[config] = Update(config, "small")
        samples[config] = synthetic_sample(16, updates[config].sample_length(64))
    memory = {
        config: (saved_activation_mb(updates[config], samples[config]), state_mb(updates[config]))
        for config in SMALL_CONFIGS
    }
    times = {config: [] for config in SMALL_CONFIGS}  # the memory pass above was the warm-up
    for _ in range(repeats):
        for config in SMALL_CONFIGS:
            t0 = time.perf_counter()
            updates[config](samples[config])
            times[config].append(time.perf_counter() - t0)
    best = {config: min(times[config]) for config in SMALL_CONFIGS}
    print(
        f"{'config':<16} {'T':>4} {'s/update':>9} {'x torchrl':>10} {'x dreamer-dr':>13} "
        f"{'activations MB':>15} {'x':>5} {'params+grads+Adam MB':>21}"
    )
    for config in SMALL_CONFIGS:
        activations, state = memory[config]
        print(
            f"{config:<16} {samples[config].shape[-1]:>4} {best[config]:9.2f} "
            f"{best[config] / best['torchrl-dreamer']:10.2f} {best[config] / best['dreamer-dr']:13.2f} "
            f"{activations:15.0f} {activations / memory['dreamer-dr'][0]:5.2f} {state:21.0f}"
        )
    print(
        "   every timed round (s): "
        + "; ".join(f"{c} " + " ".join(f"{t:.1f}" for t in times[c]) for c in SMALL_CONFIGS)
    )
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    print(f"   peak resident memory of this process so far: {peak:.0f} MB")


#: The cheap settings (opt-in, they change what an update computes; see ``AgentConfig``): imagination
#: from a random subset of the posterior states instead of all ``B x L`` (DreamerV3), and for
#: lambda_cross > 0 ``history = K - 2``, with which the world-model pass starts exactly ``K`` steps before
#: the context segment's end, so that L_cross reuses its posterior sample instead of a second K-step unroll
#: (the same replay slice of 2K - 1 steps, one more world-model step; the window of the first world-model
#: step then starts at the slice's first token, whose previous action is unknown and zero, so that one ĉ
#: can differ from the one the policy computed online).
CHEAP_STARTS = 128


def cheap_overrides(config: str, window: int = 64) -> dict:
    overrides = {"imagination_starts": CHEAP_STARTS}
    if config.endswith("-x"):
        overrides["history"] = window - 2
    return overrides


def _rounds(entries: dict, repeats: int) -> dict:
    """Interleaved timed rounds after one warm-up each: best wall-clock and best process-CPU seconds."""
    for update, sample in entries.values():
        update(sample)
    wall = {name: [] for name in entries}
    cpu = {name: [] for name in entries}
    for _ in range(repeats):
        for name, (update, sample) in entries.items():
            w0, c0 = time.perf_counter(), time.process_time()
            update(sample)
            cpu[name].append(time.process_time() - c0)
            wall[name].append(time.perf_counter() - w0)
    return {name: (min(wall[name]), min(cpu[name])) for name in entries}


#: (row, configuration, cheap settings).
TINY_CONFIGS = [
    ("torchrl-dreamer", "torchrl-dreamer", False),
    ("dreamer-dr", "dreamer-dr", False),
    ("dali-s", "dali-s", False),
    ("dali-s-x", "dali-s-x", False),
    ("dali-d-x", "dali-d-x", False),
    ("dreamer-dr cheap", "dreamer-dr", True),
    ("dali-s-x cheap", "dali-s-x", True),
    ("dali-d-x cheap", "dali-d-x", True),
]


def tiny_timings(repeats: int) -> None:
    print("\n== tiny preset (about 0.2M parameters), eager, 1 thread, K = 64 ==")
    print(
        f"   cheap: imagination_starts={CHEAP_STARTS} (of B x L), and history=K-2 for the -x variants "
        "(L_cross reuses the world-model pass)"
    )
    print(
        "   configurations interleaved, best of the timed rounds; upd/s by wall clock and by this process's "
        "CPU time\n   (the CPU-time rate is what an otherwise idle core would give; on a shared machine it is "
        "the steadier one)"
    )
    for length in (64, 16):
        entries = {}
        for name, config, cheap in TINY_CONFIGS:
            torch.manual_seed(0)
            update = Update(config, "tiny", overrides=cheap_overrides(config) if cheap else None)
            entries[name] = (update, synthetic_sample(16, update.sample_length(length)))
        best = _rounds(entries, repeats)
        base_wall, base_cpu = best["torchrl-dreamer"]
        print(f"  batch 16 x {length}:")
        print(
            f"    {'config':<28} {'T':>4} {'WM steps':>8} {'upd/s wall':>10} {'x torchrl':>9} "
            f"{'upd/s CPU':>10} {'x torchrl':>9}"
        )
        for name, (update, sample) in entries.items():
            wall, cpu = best[name]
            steps = sample.shape[-1] - (0 if update.torchrl else update.agent.world_model_loss.history)
            print(
                f"    {name:<28} {sample.shape[-1]:>4} {steps:>8} {1 / wall:10.2f} {base_wall / wall:9.2f} "
                f"{1 / cpu:10.2f} {base_cpu / cpu:9.2f}",
                flush=True,
            )
    print(
        "   (with lambda_cross > 0 the context segment needs 2K - 1 = 127 steps: the -x variants run 64+ "
        "world-model steps at 16 x 16 too)"
    )
    isolated_timings()
    phases("dali-s-x")
    phases("dali-s-x", cheap=True)


def phases(config: str, cheap: bool = False) -> None:
    """Where the time of one tiny update goes (batch 16 x 64)."""
    from torch.profiler import ProfilerActivity, profile

    torch.manual_seed(0)
    update = Update(config, "tiny", overrides=cheap_overrides(config) if cheap else None)
    agent = update.agent
    sample = synthetic_sample(16, update.sample_length(64))
    update(sample)
    clock = {}

    def timed(name, fn):
        t0 = time.process_time()
        out = fn()
        clock[name] = clock.get(name, 0.0) + time.process_time() - t0
        return out

    for _ in range(2):
        losses, out = timed("world model + context: forward", lambda: agent.world_model_loss(sample))
        total = sum(v for k, v in losses.items() if k.startswith("loss_")).sum()
        timed("world model + context: backward", total.backward)
        start = timed("imagination starts", lambda out=out: agent.actor_loss.start_states(out))
        actor, imagined = timed("actor: imagination + loss", lambda start=start: agent.actor_loss(start))
        timed("actor: backward", actor["loss_actor"].backward)
        value, _ = timed("value: loss", lambda imagined=imagined: agent.value_loss(imagined.detach()))
        timed("value: backward", value["loss_value"].backward)
        timed(
            "optimizer + slow critic",
            lambda: (agent.clip_gradients(), update.optimizer.step(), agent.target_updater.step()),
        )
    whole = sum(clock.values())
    label = f"{config}{' cheap' if cheap else ''}"
    print(f"\n  time split of one {label} update (tiny, 16 x 64, CPU time): {whole / 2:.3f} s")
    for name, seconds in clock.items():
        print(f"    {name:<34} {seconds / 2:6.3f} s  {100 * seconds / whole:5.1f}%")
    with profile(activities=[ProfilerActivity.CPU]) as prof:
        update(sample)
    events = prof.key_averages()
    calls = sum(e.count for e in events if e.key.startswith("aten::"))
    table = events.table(sort_by="self_cpu_time_total", row_limit=12)
    print(f"  heaviest operators of one {label} update ({calls} aten calls; torch.profiler, self CPU time):")
    print("\n".join("    " + line for line in table.splitlines()))


def compile_worker(config: str, length: int, scope: str, cheap: bool = False, repeats: int = 3) -> dict:
    torch.manual_seed(0)
    # TorchRL's recipe (eager) runs in this process too, interleaved: a same-process ratio.
    baseline = Update("torchrl-dreamer", "tiny")
    baseline_entry = (baseline, synthetic_sample(16, baseline.sample_length(length)))
    update = Update(config, "tiny", overrides=cheap_overrides(config) if cheap else None)
    sample = synthetic_sample(16, update.sample_length(length))
    eager = _rounds({"eager": (update, sample), "torchrl": baseline_entry}, repeats)
    if scope == "none":  # eager only (isolated_timings)
        return {"config": config, "eager": eager["eager"], "torchrl": eager["torchrl"][1]}
    update.agent.compile(scope)
    t0 = time.perf_counter()
    update.agent.update(sample, update.optimizer)
    compile_seconds = time.perf_counter() - t0
    compiled = _rounds({"compiled": (update, sample), "torchrl": baseline_entry}, 3)
    torchrl = min(eager["torchrl"][1], compiled["torchrl"][1])
    return {
        "config": config,
        "eager": eager["eager"],
        "compiled": compiled["compiled"],
        "torchrl": torchrl,
        "compile_seconds": compile_seconds,
    }


def isolated_timings() -> None:
    """Each configuration in its own process, only TorchRL's recipe beside it (interleaved, best of 5 rounds).

    The main tiny table keeps eleven configurations alive in one process, whose memory and caches
    the overhead-bound cheap updates feel more than TorchRL's recipe; one agent per process is what a run sees.
    """
    print("\n  one configuration per process beside TorchRL's recipe (tiny, 16 x 64, CPU time, best of 5):")
    for config, cheap in (("dreamer-dr", True), ("dali-s-x", True), ("dali-d-x", True), ("dali-s-x", False)):
        args = ["--compile-worker", config, "--scope", "none", "--length", "64"] + (["--cheap"] if cheap else [])
        row = _spawn(args)
        eager, torchrl = row["eager"][1], row["torchrl"]
        label = f"{config}{' cheap' if cheap else ''}"
        print(
            f"    {label:<16} {eager * 1000:6.1f} ms ({1 / eager:5.2f} upd/s)   "
            f"torchrl-dreamer {torchrl * 1000:6.1f} ms   x torchrl {torchrl / eager:5.2f}",
            flush=True,
        )


def compile_timings(budget: float, scopes: tuple[str, ...] = ("steps", "update")) -> None:
    print(f"\n== torch.compile (tiny, batch 16 x 64), each run bounded to {budget:.0f} s; CPU seconds/update ==")
    for scope in scopes:
        for config, cheap in (("dreamer-dr", False), ("dali-s-x", False), ("dreamer-dr", True), ("dali-s-x", True)):
            label = f"{config}{' cheap' if cheap else ''}"
            t0 = time.perf_counter()
            args = ["--compile-worker", config, "--scope", scope, "--length", "64"] + (["--cheap"] if cheap else [])
            row = _spawn(args, timeout=budget)
            if row is None:
                print(f"  {scope:<6} {label:<15} did not finish compiling within {time.perf_counter() - t0:.0f} s")
                continue
            eager, compiled, torchrl = row["eager"][1], row["compiled"][1], row["torchrl"]
            print(
                f"  {scope:<6} {label:<15} first (compiling) update {row['compile_seconds']:6.1f} s   eager "
                f"{eager:.3f} s   compiled {compiled:.3f} s   speed-up {eager / compiled:.2f}x   "
                f"x torchrl-dreamer (eager, same process, {torchrl:.3f} s): {torchrl / eager:.2f} eager, "
                f"{torchrl / compiled:.2f} compiled",
                flush=True,
            )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--quick", action="store_true", help="skip the small-preset timings")
    parser.add_argument("--repeats", type=int, default=2, help="timed small-preset updates after the warm-up")
    parser.add_argument(
        "--compile",
        type=float,
        default=0.0,
        metavar="SECONDS",
        help="also time torch.compile, bounding each configuration to SECONDS (0: skip)",
    )
    parser.add_argument(
        "--compile-scopes",
        default="steps,update",
        help="comma-separated Agent.compile scopes that --compile times (default: steps,update)",
    )
    parser.add_argument("--compile-worker", help=argparse.SUPPRESS)
    parser.add_argument("--scope", default="steps", help=argparse.SUPPRESS)
    parser.add_argument("--length", type=int, default=64, help=argparse.SUPPRESS)
    parser.add_argument("--cheap", action="store_true", help="--phases: cheap settings (128 starts)")
    parser.add_argument(
        "--phases", nargs="+", metavar="VARIANT", help="only the time split and profile of one tiny update of each"
    )
    args = parser.parse_args()
    if args.phases:
        for variant in args.phases:
            phases(variant, cheap=args.cheap)
        return
    if args.compile_worker:
        repeats = 5 if args.scope == "none" else 3
        print(json.dumps(compile_worker(args.compile_worker, args.length, args.scope, args.cheap, repeats)))
        return
    print(
        f"torch {torch.__version__}, threads {torch.get_num_threads()}, "
        f"OMP_NUM_THREADS={os.environ.get('OMP_NUM_THREADS')}"
    )
    t0 = time.perf_counter()
    parameter_counts()
    if not args.quick:
        small_timings(args.repeats)
    tiny_timings(repeats=3)
    scopes = tuple(scope for scope in args.compile_scopes.split(",") if scope)
    if not scopes or set(scopes) - {"steps", "update"}:
        parser.error(f"--compile-scopes takes 'steps' and/or 'update', got {args.compile_scopes!r}")
    if args.compile:
        compile_timings(args.compile, scopes)
    else:
        print("\n(torch.compile skipped: pass --compile SECONDS)")
    print(f"\ntotal {time.perf_counter() - t0:.0f} s")


if __name__ == "__main__":
    main()
