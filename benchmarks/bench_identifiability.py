"""Context identifiability of DALI's context encoder on ball_in_cup (the paper's central claim).

Uniform-random-action episodes (500 agent steps, action repeat 2) are
collected under training contexts that vary gravity and string length
jointly in their training ranges; a context encoder (K = 64, ĉ in R^8) of
the paper's width (256 units; ``--hidden 64`` is what the test uses) is
trained with its forward model (2 x 128 SiLU) with L_FD alone (Adam, batch
64 windows, standardised deltas); then a closed-form ridge probe from the
8-d ĉ to the normalised ground truth
(``torchrl_dali.envs.normalize_context``) is fit on the training episodes'
windows and scored on

- held-out *interpolation* contexts (new pairs inside the training ranges),
- *extrapolation* contexts (both factors outside their training ranges),

per window (every ``--stride``-th full window, t >= K-1) and per episode
(ĉ averaged over those windows of the episode). The untrained encoder
(same initial weights, token statistics fit on the same data) is the
baseline. Progress lines probe every ``4 * stride``-th window and show the
spread of ĉ within and between episodes (a ĉ that carries the context
varies little within an episode).

Recipe: the forward model learns at ``--lr`` (3e-3), the encoder at
``lr * 64 / hidden`` (7.5e-4 at width 256), both annealed to 0 by a half
cosine over the run (``--steps`` or ``--minutes``, whichever ends first).
With Adam a step moves every weight by about the learning rate, so a
hidden layer's output moves in proportion to its width: at 3e-3 the
256-unit encoder's ĉ moved ~4x faster per step than the 64-unit one's
(where 3e-3 had been tuned), L_FD plateaued (0.45 from step 400 to 800)
and the probe stayed poor (0.73 / 0.74 after 3,272 steps). The paper gives
no learning rate for the encoder (α_g).

Goal: R² >= 0.9 for gravity and for string length on the held-out
interpolation contexts, per episode.

Run (about 14 minutes: data ~1 min, training at most ``--minutes`` per width, probes)::

    OMP_NUM_THREADS=2 python benchmarks/bench_identifiability.py
    OMP_NUM_THREADS=1 python benchmarks/bench_identifiability.py --hidden 64 --steps 2000   # quick look

Exit status 0 when the goal is met for every width trained.
"""

from __future__ import annotations

import argparse
import copy
import time

import torch

from torchrl_dali.data.windows import context_tokens
from torchrl_dali.envs import ContextSet
from torchrl_dali.evaluation.analysis.probe import (
    collect_random_episodes,
    encode_episodes,
    episode_windows,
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
    """Trains one encoder width (``args.steps`` or ``minutes``), prints its tables; returns whether the goal is met."""
    K = args.window
    torch.manual_seed(args.seed)
    encoder_lr = args.encoder_lr if args.encoder_lr is not None else args.lr * 64 / hidden
    print(
        f"\n=== hidden={hidden}: training at most {args.steps} steps or {minutes} min, lr {args.lr} "
        f"(forward model) / {encoder_lr:.2e} (encoder), {args.lr_decay} decay ==="
    )
    token_dim = train["observation"].shape[-1] + train["action"].shape[-1]
    encoder = ContextEncoder(token_dim, context_dim=8, hidden=hidden, max_window=K)
    forward_model = ForwardModel(train["observation"].shape[-1], train["action"].shape[-1], context_dim=8)
    untrained = copy.deepcopy(encoder)  # same initial weights; token statistics from the same data
    untrained.update_statistics(context_tokens(train["observation"], train["action"], train["is_init"]))
    baseline = identifiability_scores(untrained, TASK, train, evals, window=K, stride=args.stride)

    print(
        f"{'time':>6} {'steps':>6} {'steps/s':>7} {'L_FD':>7}   interpolate R² per window / per episode"
        f" (gravity string)   ĉ std within / between episodes"
    )
    recent: list[float] = []
    t0 = time.perf_counter()

    def progress(step: int, loss: float) -> None:  # its time counts in the budget
        recent.append(loss)
        if (step + 1) % args.probe_every:
            return
        elapsed = time.perf_counter() - t0
        s = identifiability_scores(
            encoder, TASK, train, {"interpolate": evals["interpolate"]}, window=K, stride=4 * args.stride
        )["interpolate"]
        c = encode_episodes(encoder, episode_windows(evals["interpolate"], K)[:, K - 1 :: 4 * args.stride])
        print(
            f"{elapsed:>5.0f}s {step + 1:>6} {(step + 1) / elapsed:>7.1f} {sum(recent) / len(recent):>7.3f}   "
            f"{s['window'][0]:.3f} {s['window'][1]:.3f} / {s['episode'][0]:.3f} {s['episode'][1]:.3f}"
            f"   {c.std(1).mean():.3f} / {c.mean(1).std(0).mean():.3f}",
            flush=True,
        )
        recent.clear()

    losses = train_forward_dynamics(
        encoder,
        forward_model,
        train,
        window=K,
        steps=args.steps,
        batch_size=args.batch,
        lr=args.lr,
        encoder_lr=encoder_lr,
        lr_decay=args.lr_decay,
        max_seconds=60.0 * minutes,
        seed=args.seed,
        callback=progress,
    )
    trained_s, steps = time.perf_counter() - t0, len(losses)

    final = identifiability_scores(encoder, TASK, train, evals, window=K, stride=args.stride)
    _table(f"hidden={hidden}, untrained encoder (baseline)", [(n, baseline[n]) for n in ("train", *evals)])
    _table(
        f"hidden={hidden}, trained with L_FD only ({steps} steps, {trained_s / 60:.1f} min, "
        f"{steps / trained_s:.1f} steps/s)",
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
    parser.add_argument("--hidden", type=int, nargs="+", default=[256], help="encoder widths to train")
    parser.add_argument(
        "--minutes", type=float, nargs="+", default=[12.0], help="training budget (wall clock) per width"
    )
    parser.add_argument("--steps", type=int, default=4000, help="most gradient steps per width")
    parser.add_argument("--window", type=int, default=64)
    parser.add_argument("--batch", type=int, default=64)
    parser.add_argument("--lr", type=float, default=3e-3, help="Adam learning rate of the forward model")
    parser.add_argument(
        "--encoder-lr", type=float, default=None, help="Adam learning rate of the encoder (default lr * 64 / hidden)"
    )
    parser.add_argument("--lr-decay", choices=("constant", "cosine"), default="cosine")
    parser.add_argument("--train-contexts", type=int, default=20)
    parser.add_argument("--episodes-per-context", type=int, default=3)
    parser.add_argument("--eval-contexts", type=int, default=10)
    parser.add_argument("--probe-every", type=int, default=500, help="steps between progress probes")
    parser.add_argument("--stride", type=int, default=2, help="probe every stride-th full window")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    for name in ("steps", "probe_every"):
        if getattr(args, name) < 1:
            parser.error(f"--{name.replace('_', '-')} must be a positive integer, got {getattr(args, name)}")
    if len(args.minutes) != len(args.hidden):
        parser.error(f"--minutes needs one value per --hidden value ({len(args.hidden)}), got {args.minutes}")
    print(
        f"threads={torch.get_num_threads()} hidden={args.hidden} steps={args.steps} minutes={args.minutes} "
        f"K={args.window} batch={args.batch} lr={args.lr} encoder_lr={args.encoder_lr} lr_decay={args.lr_decay}"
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
