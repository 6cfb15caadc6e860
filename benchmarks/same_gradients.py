"""Whether two checkouts give the same gradients: every parameter's gradient of one update's losses, saved and compared.

    # in checkout A, then in checkout B (same machine, one thread):
    OMP_NUM_THREADS=1 python benchmarks/same_gradients.py save A.pt --set posterior_context_gradient=true
    OMP_NUM_THREADS=1 python benchmarks/same_gradients.py save B.pt --set posterior_context_gradient=true
    python benchmarks/same_gradients.py compare A.pt B.pt

``save`` builds a tiny DALI-S-χ (walker-walk, K = 6) with the ``--set`` overrides of ``make_agent``,
seeds everything, computes the sum of every ``loss_*`` term of ``agent.losses`` on a fixed random
sample (an episode boundary inside), backpropagates it, and saves each parameter group's gradients,
for the segment-end targets and for ``cross_targets="all"``. ``compare`` prints, per setting, whether
every gradient is bit for bit equal, and the largest difference; exit 1 if any differs.
"""

from __future__ import annotations

import argparse
import sys

import torch

K, L, B, OBS, ACT = 6, 8, 3, 24, 6
SETTINGS = {"end": {}, "all": {"cross_targets": "all"}}


def gradients(overrides: dict) -> dict[str, dict[str, torch.Tensor]]:
    from torchrl_dali.agent import make_agent
    from torchrl_dali.envs import make_env
    from torchrl_dali.testing import random_sequences

    env = make_env("walker-walk")
    out = {}
    for name, setting in SETTINGS.items():
        torch.manual_seed(0)
        agent = make_agent("dali-s-x", env, size="tiny", window=K, horizon=4, **setting, **overrides)
        torch.manual_seed(1)
        time = max(agent.sample_length(L), 2 * K - 1)
        losses = agent.losses(random_sequences(B, time, obs_dim=OBS, action_dim=ACT, boundary=5, context=False))
        sum(value for key, value in losses.items() if key.startswith("loss_")).backward()
        out[name] = {
            f"{group}.{i}": p.grad.clone() if p.grad is not None else torch.zeros_like(p)
            for group, params in agent.param_groups.items()
            for i, p in enumerate(params)
        }
    return out


def parse_value(text: str):
    lowered = text.lower()
    if lowered in ("true", "false"):
        return lowered == "true"
    for kind in (int, float):
        try:
            return kind(text)
        except ValueError:
            pass
    return text


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    commands = parser.add_subparsers(dest="command", required=True)
    save = commands.add_parser("save")
    save.add_argument("path")
    save.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="a make_agent override")
    compare = commands.add_parser("compare")
    compare.add_argument("a")
    compare.add_argument("b")
    args = parser.parse_args()
    if args.command == "save":
        overrides = dict(item.split("=", 1) for item in args.set)
        torch.save(gradients({key: parse_value(value) for key, value in overrides.items()}), args.path)
        print(f"wrote {args.path}")
        return 0
    a, b = torch.load(args.a), torch.load(args.b)
    same = True
    for name in a:
        if a[name].keys() != b[name].keys():
            print(f"{name}: different parameters")
            same = False
            continue
        equal = all(torch.equal(a[name][k], b[name][k]) for k in a[name])
        largest = max(float((a[name][k] - b[name][k]).abs().max()) for k in a[name])
        print(f"{name}: {len(a[name])} gradients, bit for bit equal: {equal}, largest difference {largest:.3g}")
        same &= equal
    return 0 if same else 1


if __name__ == "__main__":
    sys.exit(main())
