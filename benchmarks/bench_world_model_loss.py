"""Cost of the world-model terms (``DALIWorldModelLoss`` step 2): lean vs TorchRL's ``DreamerV3ModelLoss.forward``.

Step 2 runs the ``ContextWorldModel`` (encoder, posterior rollout, decoder,
reward and continue heads) and TorchRL's loss terms (KL, reconstruction,
two-hot reward, continue). :meth:`DALIWorldModelLoss.model_loss` runs it either
lean (the default: the MLPs as :class:`~torchrl_dali.modules.lean_mlp.MLPHeads`
nodes, the terms from :mod:`torchrl_dali.objectives.lean_model_terms`) or
through TorchRL's forward (``loss.lean = False``); both use the same rollout.
For each configuration this prints the process CPU time of step 2, forward and
forward + backward, best of interleaved rounds (the machine is shared: each
round sees the same load), for both paths and their ratio, and the time of the
rollout alone (``world_model.latent_model``: encoder + rollout, reference
modules) so that ``step 2 - rollout`` is the part this lean path changes.

Configurations (featurized walker sizes, observation 24, action 6):
``dali-s-x`` tiny with the lean settings of ``bench_update.py`` (batch 16,
sample 127 = history 62 + 65 world-model steps), ``dreamer-dr`` tiny (16 x 64),
and, to show no slowdown, ``dreamer-dr`` small (16 x 64; skip with ``--quick``).

Run with ``OMP_NUM_THREADS=1 python benchmarks/bench_world_model_loss.py`` (about a minute).
"""

from __future__ import annotations

import argparse
import os
import sys
import time

import torch

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from bench_update import _env, lean_overrides, synthetic_sample  # noqa: E402

from torchrl_dali.agent import make_agent  # noqa: E402


def step2_sample(agent, sample):
    """The sample step 2 gives TorchRL's forward: the world-model steps, zero initial state, the context set."""
    loss, wm = agent.world_model_loss, agent.world_model
    sample = sample[..., loss.history :].copy()
    sample.set("state", torch.zeros(*sample.shape, wm.size.state_dim))
    sample.set("belief", torch.zeros(*sample.shape, wm.size.deter))
    if wm.integration != "none":
        sample.set(("next", wm.context_key), torch.randn(*sample.shape, wm.context_dim))
    return sample


def _total(losses):
    return sum(value.sum() for key, value in losses.items() if key.startswith("loss_"))


def timers(agent, sample):
    loss = agent.world_model_loss
    params = list(agent.world_model.parameters())

    def step2(lean, backward):
        def run():
            loss.lean = lean
            losses, _ = loss.model_loss(sample)
            if backward:
                torch.autograd.grad(_total(losses), params, allow_unused=True)

        return run

    def rollout(backward):
        def run():
            out = agent.world_model.latent_model(sample.copy())
            if backward:
                keys = [("next", "posterior_logits"), ("next", "prior_logits"), ("next", "state"), ("next", "belief")]
                total = sum(out.get(key).sum() for key in keys)
                torch.autograd.grad(total, params, allow_unused=True)

        return run

    return {
        "fwd lean": step2(True, False),
        "fwd torchrl": step2(False, False),
        "fwd+bwd lean": step2(True, True),
        "fwd+bwd torchrl": step2(False, True),
        "rollout fwd": rollout(False),
        "rollout fwd+bwd": rollout(True),
    }


def measure(fns: dict, rounds: int) -> dict:
    best = dict.fromkeys(fns, float("inf"))
    for fn in fns.values():  # warm-up
        fn()
    for _ in range(rounds):
        for name, fn in fns.items():
            start = time.process_time()
            fn()
            best[name] = min(best[name], time.process_time() - start)
    return best


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--rounds", type=int, default=10)
    parser.add_argument("--quick", action="store_true", help="skip the small preset")
    args = parser.parse_args()
    torch.manual_seed(0)
    configs = [("dali-s-x lean", "dali-s-x", "tiny", True), ("dreamer-dr", "dreamer-dr", "tiny", False)]
    if not args.quick:
        configs.append(("dreamer-dr", "dreamer-dr", "small", False))
    print(f"torch {torch.__version__}, threads {torch.get_num_threads()}; CPU ms, best of {args.rounds} rounds")
    header = f"{'config':>16} {'size':>5} {'shape':>10} | {'pass':>8} {'lean':>8} {'torchrl':>8} {'ratio':>6}"
    print(header + f" | {'rollout':>8} {'outside rollout: lean / torchrl':>32}")
    for label, variant, size, lean_settings in configs:
        overrides = lean_overrides(variant) if lean_settings else {}
        agent = make_agent(variant, _env(), size=size, window=64, **overrides)
        full = synthetic_sample(16, agent.sample_length(64))
        sample = step2_sample(agent, full)
        rounds = args.rounds if size == "tiny" else max(2, args.rounds // 4)
        best = measure(timers(agent, sample), rounds)
        shape = f"{sample.shape[0]}x{sample.shape[1]}"
        for kind in ("fwd", "fwd+bwd"):
            lean, ref, roll = (best[f"{kind} lean"], best[f"{kind} torchrl"], best[f"rollout {kind}"])
            print(
                f"{label:>16} {size:>5} {shape:>10} | {kind:>8} {lean * 1e3:8.2f} {ref * 1e3:8.2f} {ref / lean:5.2f}x"
                f" | {roll * 1e3:8.2f} {(lean - roll) * 1e3:15.2f} / {(ref - roll) * 1e3:.2f}"
            )


if __name__ == "__main__":
    main()
