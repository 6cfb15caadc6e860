"""Cost of behaviour learning (actor loss and value loss, forward + backward): reference vs lean paths.

At the ``tiny`` preset (widths 64) imagination is nearly all per-operator and
per-TensorDict overhead. For Dreamer-DR and DALI-D-χ (deep: the context feeds
prior, reward, continue, actor and critic), from 128 start states (the lean
``imagination_starts``) and from 1024 (every posterior state of a 16 x 64
sample), it times, in one process, interleaved, best of the rounds by process
CPU time:

- ``reference``: the TensorDict imagination (``DALIActorLoss.lean = False``:
  the actor module called on a TensorDict per step, the critic through
  ``hold_out_net``), TorchRL's prior module (``Imagination.lean = False``) and
  TorchRL's value-loss forward (``DALIValueLoss.lean = False``);
- ``lean actor``: the :class:`~torchrl_dali.modules.actor_critic.LeanActor` and
  :class:`~torchrl_dali.modules.actor_critic.LeanCritic` (plain tensors, same
  draws) in both losses, with TorchRL's prior module;
- ``lean``: that and the lean prior (``Imagination.lean``,
  :class:`~torchrl_dali.modules.fused_rssm.FusedRSSM`): the defaults;

each as actor loss forward + backward and value loss forward + backward, with
the ratio reference / configuration (higher is better).

Run with ``OMP_NUM_THREADS=1 python benchmarks/bench_behaviour.py`` (about a
minute; ``--rounds`` for more rounds, ``--starts 128`` for one size).
"""

from __future__ import annotations

import argparse
import time

import torch
from tensordict import TensorDict

#: name -> (DALIActorLoss.lean, Imagination.lean, DALIValueLoss.lean)
CONFIGS = {"reference": (False, False, False), "lean actor": (True, False, True), "lean": (True, True, True)}


def _start(agent, count: int, seed: int = 0) -> TensorDict:
    g = torch.Generator().manual_seed(seed)
    size = agent.size
    start = {
        "state": torch.randn(count, size.state_dim, generator=g),
        "belief": torch.randn(count, size.deter, generator=g),
    }
    if agent.variant.deep:
        start["context_embedding"] = torch.randn(count, agent.world_model.context_dim, generator=g)
    return TensorDict(start, [count])


def _timed(fn) -> tuple[object, float]:
    t0 = time.process_time()
    out = fn()
    return out, time.process_time() - t0


def behaviour_step(agent, start: TensorDict, config: str) -> dict[str, float]:
    """One actor loss and one value loss, forward + backward each, under ``config``: CPU seconds per part."""
    agent.actor_loss.lean, agent.actor_loss.imagination.lean, agent.value_loss.lean = CONFIGS[config]
    (losses, imagined), actor_fwd = _timed(lambda: agent.actor_loss(start))
    _, actor_bwd = _timed(lambda: losses["loss_actor"].backward())
    (value, _), value_fwd = _timed(lambda: agent.value_loss(imagined.detach()))
    _, value_bwd = _timed(lambda: value["loss_value"].backward())
    for p in agent.actor.parameters():
        p.grad = None
    for p in agent.value_loss.parameters():
        p.grad = None
    actor, value = actor_fwd + actor_bwd, value_fwd + value_bwd
    return {"actor": actor, "value": value, "total": actor + value}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--rounds", type=int, default=7)
    parser.add_argument("--starts", type=int, nargs="+", default=[128, 1024])
    parser.add_argument("--variants", nargs="+", default=["dreamer-dr", "dali-d-x"])
    args = parser.parse_args()

    from torchrl_dali.agent import make_agent
    from torchrl_dali.envs import make_env

    print(f"torch threads: {torch.get_num_threads()}; tiny preset, horizon 15; best of {args.rounds} rounds, CPU ms")
    print(
        f"{'variant':12s} {'starts':>6s} {'config':12s} {'actor f+b':>10s} {'value f+b':>10s} {'total':>8s} "
        f"{'ratio':>6s}"
    )
    for variant in args.variants:
        torch.manual_seed(0)
        agent = make_agent(variant, make_env("walker-walk"), size="tiny")
        for count in args.starts:
            start = _start(agent, count)
            for config in CONFIGS:  # warm-up
                behaviour_step(agent, start, config)
            best: dict[str, dict[str, float]] = {c: {} for c in CONFIGS}
            for _ in range(args.rounds):
                for config in CONFIGS:
                    for part, seconds in behaviour_step(agent, start, config).items():
                        best[config][part] = min(best[config].get(part, float("inf")), seconds)
            reference = best["reference"]["total"]
            for config, parts in best.items():
                print(
                    f"{variant:12s} {count:6d} {config:12s} {parts['actor'] * 1e3:10.1f} {parts['value'] * 1e3:10.1f} "
                    f"{parts['total'] * 1e3:8.1f} {reference / parts['total']:6.2f}x"
                )


if __name__ == "__main__":
    main()
