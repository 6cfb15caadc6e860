"""CPU cost of the RSSM posterior rollout alone: TorchRL's modules vs FusedRSSM's autograd loop vs its one-node rollout.

Usage::

    OMP_NUM_THREADS=1 python benchmarks/bench_rssm.py [--rounds 7] [--no-small] [--no-posterior] [--no-prior]

For each case (tiny 16 x 64 and 16 x 65, deep and none integration; small
16 x 64) it prints the best-of-rounds process CPU time of the forward and of
forward + backward (rounds interleave the three paths), the ratios against
TorchRL's modules and against the autograd loop, and ATen calls per step.

- ``torchrl``: TorchRL's RSSMRolloutV3 loop (``lean=False``);
- ``loop``: FusedRSSM with the per-step autograd loop (``step_fn=FusedRSSM.posterior_step``);
- ``fused``: FusedRSSM's default, the ``PosteriorRollout`` autograd Function.

Then the imagination prior (tiny, none and deep, 128 and 1024 start states,
horizon 15, the prior held out as in imagination: ``requires_grad=False``):
``FusedRSSM.prior_step_autograd`` (per-operator autograd) vs ``prior_step``
(the ``PriorStep`` Function), forward and forward + backward to the start
actions (``[H, N, act]`` leaves standing for the actor's samples), ratio
autograd / Function.
"""

from __future__ import annotations

import argparse
import time

import torch
from tensordict import TensorDict

from torchrl_dali.modules.fused_rssm import FusedRSSM
from torchrl_dali.modules.world_model import ContextWorldModel

OBS, ACT = 24, 6
PATHS = ("torchrl", "loop", "fused")
KEYS = [("next", "prior_logits"), ("next", "posterior_logits"), ("next", "belief"), ("next", "state"), "belief"]


def rollout_case(size, integration, batch, time_steps):
    """A world model and a ``[batch, time_steps]`` rollout input with an episode start in the middle."""
    torch.manual_seed(0)
    context_dim = 0 if integration == "none" else 8
    wm = ContextWorldModel((OBS,), ACT, size=size, integration=integration, context_dim=context_dim)
    s = wm.size
    td = TensorDict(
        {
            "state": torch.zeros(batch, time_steps, s.state_dim),
            "belief": torch.zeros(batch, time_steps, s.deter),
            "action": torch.rand(batch, time_steps, ACT) * 2 - 1,
            "is_init": torch.zeros(batch, time_steps, 1, dtype=torch.bool),
            "next": {
                "encoded_latents": torch.randn(batch, time_steps, wm.embed_dim + (8 if wm.shallow else 0)),
                "context_embedding": torch.randn(batch, time_steps, 8),
            },
        },
        [batch, time_steps],
    )
    td["is_init"][:, time_steps // 2] = True
    return wm, td


def _set_path(wm, path):
    wm.lean_rssm = path != "torchrl"
    wm.rollout._lean_step_fn = FusedRSSM.posterior_step if path == "loop" else None


def _run(wm, td, path, backward):
    _set_path(wm, path)
    out = wm.rollout(td)
    if backward:
        sum(out.get(key).square().mean() for key in KEYS).backward()


def _aten_calls(wm, td, path, backward):
    from torch.profiler import ProfilerActivity, profile

    with profile(activities=[ProfilerActivity.CPU]) as prof:
        _run(wm, td, path, backward)
    return sum(e.count for e in prof.key_averages() if e.key.startswith("aten::"))


def bench(size, integration, batch, time_steps, rounds):
    wm, td = rollout_case(size, integration, batch, time_steps)
    print(f"\n  {size} {integration:<5} {batch} x {time_steps}")
    header = f"{'path':<8} {'forward ms':>11} {'fwd+bwd ms':>11} {'vs torchrl':>11} {'vs loop':>8}"
    print(f"    {header} {'aten/step f, f+b':>18}")
    for backward in (False, True):
        for path in PATHS:
            _run(wm, td, path, backward)  # warm-up
    cpu = {(p, b): [] for p in PATHS for b in (False, True)}
    for _ in range(rounds):
        for backward in (False, True):
            for path in PATHS:
                c0 = time.process_time()
                _run(wm, td, path, backward)
                cpu[path, backward].append(time.process_time() - c0)
    best = {k: min(v) for k, v in cpu.items()}
    for path in PATHS:
        ops = [_aten_calls(wm, td, path, b) / time_steps for b in (False, True)]
        print(
            f"    {path:<8} {1000 * best[path, False]:11.1f} {1000 * best[path, True]:11.1f} "
            f"{best['torchrl', True] / best[path, True]:10.2f}x {best['loop', True] / best[path, True]:7.2f}x "
            f"{ops[0]:8.0f} {ops[1]:8.0f}"
        )
    _set_path(wm, "fused")


def _imagine(fused, shared, start, actions, method, backward):
    state, belief = start
    step = getattr(fused, method)
    states, beliefs = [], []
    for action in actions:
        _, state, belief = step(state, belief, action, shared=shared)
        states.append(state)
        beliefs.append(belief)
    if backward:
        (torch.stack(states).square().mean() + torch.stack(beliefs).square().mean()).backward()


def bench_prior(integration, starts, rounds, horizon=15):
    torch.manual_seed(0)
    context_dim = 0 if integration == "none" else 8
    wm = ContextWorldModel((OBS,), ACT, size="tiny", integration=integration, context_dim=context_dim)
    prior = wm.nets.prior
    for p in prior.parameters():
        p.requires_grad_(False)  # hold_out_net in imagination
    s = wm.size
    start = (torch.randn(starts, s.state_dim).softmax(-1), torch.randn(starts, s.deter))
    actions = (torch.rand(horizon, starts, ACT) * 2 - 1).requires_grad_()
    context = torch.randn(starts, context_dim) if context_dim else None
    fused = FusedRSSM(prior, with_action=True)
    shared = fused.shared(context)
    methods = ("prior_step_autograd", "prior_step")
    cpu = {(m, b): [] for m in methods for b in (False, True)}
    for m in methods:
        for b in (False, True):
            _imagine(fused, shared, start, actions, m, b)  # warm-up
    for _ in range(rounds):
        for b in (False, True):
            for m in methods:
                c0 = time.process_time()
                _imagine(fused, shared, start, actions, m, b)
                cpu[m, b].append(time.process_time() - c0)
    best = {k: 1000 * min(v) for k, v in cpu.items()}
    a, f = methods
    print(
        f"    {integration:<5} {starts:>5} {best[a, False]:10.1f} {best[f, False]:10.1f} "
        f"{best[a, False] / best[f, False]:7.2f}x {best[a, True]:11.1f} {best[f, True]:11.1f} "
        f"{best[a, True] / best[f, True]:7.2f}x"
    )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--rounds", type=int, default=7)
    parser.add_argument("--no-small", action="store_true", help="skip the small preset")
    parser.add_argument("--no-posterior", action="store_true", help="skip the posterior rollout")
    parser.add_argument("--no-prior", action="store_true", help="skip the imagination prior")
    args = parser.parse_args()
    torch.set_num_threads(1)
    if not args.no_posterior:
        print("RSSM posterior rollout alone: best-of-rounds process CPU time (ratios: forward + backward)")
        for integration in ("none", "deep"):
            for time_steps in (64, 65):
                bench("tiny", integration, 16, time_steps, args.rounds)
        if not args.no_small:
            bench("small", "none", 16, 64, max(2, args.rounds // 3))
    if not args.no_prior:
        print("\nImagination prior, tiny, horizon 15, prior held out: best-of-rounds process CPU time, ms")
        print(
            f"    {'integ':<5} {'starts':>5} {'fwd autogr':>10} {'fwd Func':>10} {'ratio':>8} "
            f"{'f+b autogr':>11} {'f+b Func':>11} {'ratio':>8}"
        )
        for integration in ("none", "deep"):
            for starts in (128, 1024):
                bench_prior(integration, starts, args.rounds)


if __name__ == "__main__":
    main()
