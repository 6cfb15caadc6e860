"""Context identifiability of DALI's context encoder on ball_in_cup (the paper's central claim).

Uniform-random-action episodes (500 agent steps, action repeat 2) are
collected under training contexts that vary gravity and string length
jointly in their training ranges; context encoders (K = 64, ĉ in R^8) of
the paper's width (256 units) and a narrow one (64 units, what the test
uses) are trained, each with its forward model (2 x 128 SiLU), with L_FD
alone (Adam, batch 64 windows, standardised deltas); then a closed-form
ridge probe from the 8-d ĉ to the normalised ground truth
(``torchrl_dali.envs.normalize_context``) is fit on the training episodes'
windows and scored on

- held-out *interpolation* contexts (new pairs inside the training ranges),
- *extrapolation* contexts (both factors outside their training ranges),

per window (every ``--stride``-th full window, t >= K-1) and per episode
(ĉ averaged over those windows of the episode). The untrained encoder
(same initial weights, token statistics fit on the same data) is the
baseline. Progress lines probe every ``4 * stride``-th window.

Goal: R² >= 0.9 for gravity and for string length on the held-out
interpolation contexts, per episode.

Run (about 13-15 minutes: data ~1 min, training ``--minutes`` per width, probes)::

    OMP_NUM_THREADS=2 python benchmarks/bench_identifiability.py
    OMP_NUM_THREADS=1 python benchmarks/bench_identifiability.py --hidden 64 --minutes 2   # quick look

Exit status 0 when the goal is met for every width trained.
"""

from __future__ import annotations

import argparse
import copy
import time

import torch

from torchrl_dali.data.windows import context_tokens
from torchrl_dali.envs import ContextSet
from torchrl_dali.evaluation.probe import (
    collect_random_episodes,
    identifiability_scores,
    train_forward_dynamics,
)
from torchrl_dali.modules.context_encoder import ContextEncoder
from torchrl_dali.modules.forward_model import ForwardModel

TASK = "ball_in_cup-catch"
FEATURES = ("gravity", "string_length")
# Both factors outside their training ranges ([4.9, 14.7] and [0.15, 0.45]).
EXTRAPOLATION = [{"gravity": g, "string_length": s} for g in (2.45, 3.92, 15.68, 17.64) for s in (0.09, 0.54)]


def _row(name: str, scores: dict) -> str:
    w, e = scores["window"].tolist(), scores["episode"].tolist()
    return f"{name:<24} {w[0]:>9.3f} {w[1]:>9.3f}   {e[0]:>9.3f} {e[1]:>9.3f}"


def _table(title: str, rows: list[tuple[str, dict]]) -> None:
    print(f"\n{title}")
    print(f"{'R²':<24} {'per window':>19}   {'per episode':>19}")
    print(f"{'':<24} {'gravity':>9} {'string':>9}   {'gravity':>9} {'string':>9}")
    for name, scores in rows:
        print(_row(name, scores))


def train_and_probe(args, hidden: int, minutes: float, train, evals) -> bool:
    """Trains one encoder width for ``minutes`` and prints its tables; returns whether the goal is met."""
    K = args.window
    torch.manual_seed(args.seed)
    print(f"\n=== hidden={hidden}: training {minutes} min ===")
    token_dim = train["observation"].shape[-1] + train["action"].shape[-1]
    encoder = ContextEncoder(token_dim, context_dim=8, hidden=hidden, max_window=K)
    forward_model = ForwardModel(train["observation"].shape[-1], train["action"].shape[-1], context_dim=8)
    untrained = copy.deepcopy(encoder)  # same initial weights; token statistics from the same data
    untrained.update_statistics(context_tokens(train["observation"], train["action"], train["is_init"]))
    baseline = identifiability_scores(untrained, TASK, train, evals, window=K, stride=args.stride)

    optimizer = torch.optim.Adam(list(encoder.parameters()) + list(forward_model.parameters()), lr=args.lr)
    budget, trained_s, steps = 60.0 * minutes, 0.0, 0
    print(
        f"{'time':>6} {'steps':>6} {'steps/s':>7} {'L_FD':>7}   interpolate R² per window / per episode"
        f" (gravity string)"
    )
    while trained_s < budget - 1.0:
        chunk = min(args.eval_every, budget - trained_s)
        t0 = time.perf_counter()
        losses = train_forward_dynamics(
            encoder,
            forward_model,
            train,
            window=K,
            steps=10**9,
            batch_size=args.batch,
            max_seconds=chunk,
            seed=args.seed + steps,
            optimizer=optimizer,
        )
        trained_s += time.perf_counter() - t0
        steps += len(losses)
        s = identifiability_scores(
            encoder, TASK, train, {"interpolate": evals["interpolate"]}, window=K, stride=4 * args.stride
        )["interpolate"]
        recent = sum(losses[-100:]) / len(losses[-100:])
        print(
            f"{trained_s:>5.0f}s {steps:>6} {steps / trained_s:>7.1f} {recent:>7.3f}   "
            f"{s['window'][0]:.3f} {s['window'][1]:.3f} / {s['episode'][0]:.3f} {s['episode'][1]:.3f}",
            flush=True,
        )

    final = identifiability_scores(encoder, TASK, train, evals, window=K, stride=args.stride)
    _table(f"hidden={hidden}, untrained encoder (baseline)", [(n, baseline[n]) for n in ("train", *evals)])
    _table(
        f"hidden={hidden}, trained with L_FD only ({steps} steps, {trained_s / 60:.1f} min)",
        [(n, final[n]) for n in ("train", *evals)],
    )
    r2 = final["interpolate"]["episode"]
    ok = bool((r2 >= 0.9).all())
    print(
        f"goal (hidden={hidden}): interpolation R² per episode >= 0.9 for gravity and string length: "
        f"{'MET' if ok else 'NOT MET'} ({r2[0]:.3f}, {r2[1]:.3f})",
        flush=True,
    )
    return ok


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--hidden", type=int, nargs="+", default=[256, 64], help="encoder widths to train")
    parser.add_argument(
        "--minutes", type=float, nargs="+", default=[6.5, 3.5], help="training budget (wall clock) per width"
    )
    parser.add_argument("--window", type=int, default=64)
    parser.add_argument("--batch", type=int, default=64)
    parser.add_argument("--lr", type=float, default=3e-3)
    parser.add_argument("--train-contexts", type=int, default=20)
    parser.add_argument("--episodes-per-context", type=int, default=3)
    parser.add_argument("--eval-contexts", type=int, default=10)
    parser.add_argument("--eval-every", type=float, default=60.0, help="seconds between progress probes")
    parser.add_argument("--stride", type=int, default=2, help="probe every stride-th full window")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    if len(args.minutes) != len(args.hidden):
        parser.error(f"--minutes needs one value per --hidden value ({len(args.hidden)}), got {args.minutes}")
    print(
        f"threads={torch.get_num_threads()} hidden={args.hidden} minutes={args.minutes} K={args.window} "
        f"batch={args.batch} lr={args.lr}"
    )

    start = time.perf_counter()
    train_set = ContextSet.from_name(TASK, "double", num_contexts=args.train_contexts, seed=args.seed)
    interp_set = ContextSet.from_name(TASK, "double", num_contexts=args.eval_contexts, seed=args.seed + 1000)
    extrap_set = ContextSet(TASK, EXTRAPOLATION)
    assert set(extrap_set.regimes) == {"extrapolate"} and set(interp_set.regimes) == {"interpolate"}
    train = collect_random_episodes(TASK, train_set, episodes_per_context=args.episodes_per_context, seed=args.seed)
    evals = {
        "interpolate": collect_random_episodes(TASK, interp_set, episodes_per_context=2, seed=args.seed + 1),
        "extrapolate": collect_random_episodes(TASK, extrap_set, episodes_per_context=2, seed=args.seed + 2),
    }
    print(
        f"data: {train.shape[0]} training episodes ({len(train_set)} contexts), "
        f"{evals['interpolate'].shape[0]} interpolation ({len(interp_set)} contexts), "
        f"{evals['extrapolate'].shape[0]} extrapolation ({len(extrap_set)} contexts) episodes of "
        f"{train.shape[1]} steps, collected in {time.perf_counter() - start:.0f} s"
    )

    met = [train_and_probe(args, h, m, train, evals) for h, m in zip(args.hidden, args.minutes, strict=True)]
    print(
        f"\ntotal {(time.perf_counter() - start) / 60:.1f} min; goal met for hidden="
        f"{[h for h, ok in zip(args.hidden, met, strict=True) if ok]}"
    )
    return 0 if all(met) else 1


if __name__ == "__main__":
    raise SystemExit(main())
