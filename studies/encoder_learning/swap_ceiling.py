"""The context-swap ratio of a forward model given the true context: the control for issue 26's goal 2.

    OMP_NUM_THREADS=1 python studies/encoder_learning/swap_ceiling.py --out docs/results/encoder_learning/swap_ceiling

On the encoder instrument's dataset (``EncoderDataSpec()``, the one every cpu-preset run is scored on) this trains
the cpu preset's forward model (128 wide, 2 layers; Adam, lr 1e-3, the context group's clip 1000, 512 transitions
per update) with L_FD on the fit split's random-action episodes. Its context input is the normalised true context,
all of it or part of it (the other factors zeroed), or nothing (``none``, all zeros: the swap ratio is 1 by
construction). Then the instrument's swap test scores it on the Interpolate and Extrapolate episodes, with each
episode's own true context and with other contexts'. ``--noise-r2 R`` adds arms (post hoc, not in the plan)
whose context carries Gaussian noise per episode, of the size that leaves a linear probe of it an R² of ``R``:
what a ĉ that reads the context as well as a trained encoder does would give. Writes ``ceiling.json`` (every arm,
seed and split) and prints the table.
"""

from __future__ import annotations

import argparse
import json
import statistics
from pathlib import Path

import torch
from torch import nn

from torchrl_dali.envs.contexts import feature_names, normalize_context
from torchrl_dali.evaluation.analysis.encoder_instrument import HELD_OUT, EncoderDataSpec, encoder_dataset
from torchrl_dali.modules.forward_model import ForwardModel
from torchrl_dali.objectives.context_diagnostics import FDRows, context_swap_test
from torchrl_dali.objectives.context_losses import ForwardDynamicsLoss


def true_context_rows(
    episodes, task: str, keep: tuple[str, ...], noise: torch.Tensor | None = None, seed: int = 0
) -> tuple[FDRows, torch.Tensor]:
    """L_FD's rows of ``[E, T]`` episodes with the normalised true context as ``ĉ`` (factors not in ``keep``
    zeroed; ``noise``: ``[F]`` standard deviations of a Gaussian draw per episode added first), and each episode's
    raw context ``[E, F]``."""
    raw = episodes["context_value"][:, 0].float()
    context = normalize_context(task, raw)
    if noise is not None:
        context = context + noise * torch.randn(context.shape, generator=torch.Generator().manual_seed(seed))
    context = context * torch.tensor([name in keep for name in feature_names(task)])
    nxt, T = episodes["next", "observation"].float(), episodes.shape[1]
    valid = torch.ones(episodes.shape[0], T - 1, dtype=torch.bool)  # random episodes hold no reset
    rows = FDRows(
        nxt[:, :-1], episodes["action"][:, 1:].float(), nxt[:, 1:], context[:, None].expand(-1, T - 1, -1), valid
    )
    return rows, raw


def train(rows: FDRows, *, updates: int, batch: int, lr: float, clip: float, hidden: int, seed: int) -> ForwardModel:
    """The forward model trained with L_FD on random batches of ``rows`` (its statistics move every update)."""
    torch.manual_seed(seed)
    fm = ForwardModel(rows.observation.shape[-1], rows.action.shape[-1], rows.context.shape[-1], hidden)
    loss_fd = ForwardDynamicsLoss(nn.Identity(), fm, window=1)  # transition_loss reads only the forward model
    optimizer = torch.optim.Adam(fm.parameters(), lr=lr)
    flat = [x.reshape(-1, x.shape[-1]) for x in (rows.observation, rows.action, rows.next_observation, rows.context)]
    g = torch.Generator().manual_seed(seed)
    for _ in range(updates):
        pick = torch.randint(flat[0].shape[0], (batch,), generator=g)
        loss = loss_fd.transition_loss(*(x[pick] for x in flat))["loss_forward_dynamics"]
        optimizer.zero_grad()
        loss.backward()
        nn.utils.clip_grad_norm_(fm.parameters(), clip)
        optimizer.step()
    return fm


def noise_for_r2(data, task: str, r2: float) -> torch.Tensor:
    """``[F]`` noise standard deviations that leave a linear probe of the noisy context an R² of ``r2`` on the
    fit split's contexts: ``var / (var + σ²) = r2``."""
    variance = normalize_context(task, data["fit"]["context_value"][:, 0].float()).var(0, unbiased=False)
    return (variance * (1 / r2 - 1)).sqrt()


def ceiling(data, task: str, arms: dict[str, tuple], seeds, **training) -> list[dict]:
    """Rows ``{"arm", "seed", "split", swap test's figures}`` of every arm (``name: (kept factors, noise or
    None)``) and seed; the noise draws differ per split and seed."""
    out = []
    for arm, (keep, noise) in arms.items():
        for seed in seeds:
            fit, _ = true_context_rows(data["fit"], task, keep, noise, seed=seed)
            fm = train(fit, seed=seed, **training)
            for offset, split in enumerate(HELD_OUT, 1):
                rows, raw = true_context_rows(data[split], task, keep, noise, seed=seed + 1000 * offset)
                with torch.no_grad():
                    out.append({"arm": arm, "seed": seed, "split": split, **context_swap_test(fm, rows, raw)})
    return out


def table(rows: list[dict]) -> str:
    lines = ["median over seeds of the swap ratio (other context's L_FD / own), and L_FD with the own context"]
    lines.append(f"{'arm':<20} {'interpolate':>11} {'extrapolate':>11} {'own L_FD int':>12} {'own L_FD ext':>12}")
    for arm in dict.fromkeys(r["arm"] for r in rows):
        cells = []
        for key in ("swap_ratio", "own_mean"):
            for split in HELD_OUT:
                cells.append(statistics.median(r[key] for r in rows if r["arm"] == arm and r["split"] == split))
        lines.append(f"{arm:<20} {cells[0]:>11.3f} {cells[1]:>11.3f} {cells[2]:>12.3f} {cells[3]:>12.3f}")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--out", type=Path, required=True)
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    parser.add_argument("--updates", type=int, default=6000, help="about a 30,000-step run's 6,250")
    parser.add_argument("--batch", type=int, default=512)
    parser.add_argument("--max-steps", type=int, default=None, help="shorter episodes (tests); default the spec's")
    parser.add_argument("--fit-contexts", type=int, default=None, help="(tests) default the spec's")
    parser.add_argument("--cache-dir", default=None)
    parser.add_argument("--noise-r2", type=float, nargs="*", default=[], help="noisy-context arms (post hoc)")
    args = parser.parse_args(argv)
    torch.set_num_threads(1)
    fields = {"max_steps": args.max_steps, "fit_contexts": args.fit_contexts}
    spec = EncoderDataSpec(**{k: v for k, v in fields.items() if v is not None})
    data = encoder_dataset(spec, cache_dir=args.cache_dir)
    names = feature_names(spec.task)
    arms = {"true context": (tuple(names), None), **{f"{name} only": ((name,), None) for name in names}}
    arms["none"] = ((), None)
    for r2 in args.noise_r2:
        if not 0 < r2 < 1:
            raise SystemExit(f"error: --noise-r2 values must lie in (0, 1), got {r2}")
        noise = noise_for_r2(data, spec.task, r2)
        arms[f"true, R² {r2:g}"] = (tuple(names), noise)
        arms[f"{names[-1]}, R² {r2:g}"] = ((names[-1],), noise)
    training = dict(updates=args.updates, batch=args.batch, lr=1e-3, clip=1000.0, hidden=128)
    rows = ceiling(data, spec.task, arms, args.seeds, **training)
    args.out.mkdir(parents=True, exist_ok=True)
    record = {"dataset": spec.key(), "training": training, "seeds": args.seeds, "noise_r2": args.noise_r2, "rows": rows}
    (args.out / "ceiling.json").write_text(json.dumps(record, indent=1) + "\n")
    print(f"dataset {spec.key()}; {training}")
    print(table(rows))


if __name__ == "__main__":
    main()
