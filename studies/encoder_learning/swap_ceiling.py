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

``--replay RUN_DIR ...`` (``swap_ceiling_policy/PLAN.md``): the same arms on each run's own replay instead, the
policy episodes its L_FD trained on (:func:`replay_episodes`); every fifth distinct context is held out
(:func:`split_by_context`, ``--hold-every``), and the table has one column, ``policy``, per run.
"""

from __future__ import annotations

import argparse
import json
import statistics
from pathlib import Path

import torch
from tensordict import TensorDict
from torch import nn

from torchrl_dali.envs.contexts import feature_names, normalize_context
from torchrl_dali.evaluation.analysis.encoder_instrument import HELD_OUT, EncoderDataSpec, encoder_dataset
from torchrl_dali.modules.forward_model import ForwardModel
from torchrl_dali.objectives.context_diagnostics import FDRows, context_swap_test
from torchrl_dali.objectives.context_losses import ForwardDynamicsLoss
from torchrl_dali.training.checkpoint import CheckpointManager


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


def replay_episodes(run_dir: str | Path, task: str) -> TensorDict:
    """The complete episodes of a run's checkpointed replay, ``[E, T]`` with ``action``, ``("next",
    "observation")`` and ``context_value`` (``[E, T, F]``, the factors of :func:`feature_names`), as
    :func:`encoder_dataset` holds them. A cut-off last episode is dropped; episodes of unequal length are an
    error."""
    manager = CheckpointManager(Path(run_dir) / "checkpoints")
    steps = torch.cat(list(manager.replay_chunks(manager.load())))
    starts = steps["is_init"].reshape(-1).nonzero().reshape(-1).tolist()
    bounds = [(a, b) for a, b in zip(starts, [*starts[1:], len(steps)], strict=True) if steps["next", "done"][b - 1]]
    lengths = {b - a for a, b in bounds}
    if len(lengths) != 1:
        raise ValueError(f"{run_dir}: the replay's complete episodes have lengths {sorted(lengths)}; expected one")
    context = torch.cat([steps["context", name] for name in feature_names(task)], -1)
    pick = lambda x: torch.stack([x[a:b] for a, b in bounds])  # noqa: E731
    return TensorDict(
        {"action": pick(steps["action"]), "next": {"observation": pick(steps["next", "observation"])},
         "context_value": pick(context)},
        [len(bounds), lengths.pop()],
    )  # fmt: skip


def split_by_context(episodes: TensorDict, every: int = 5) -> dict[str, TensorDict]:
    """``{"fit", "policy"}``: the episodes whose context is, or is not, every ``every``-th distinct context in
    order of first appearance."""
    first = episodes["context_value"][:, 0]
    distinct = list(dict.fromkeys(tuple(row.tolist()) for row in first))
    held = {c for i, c in enumerate(distinct) if i % every == every - 1}
    test = torch.tensor([tuple(row.tolist()) in held for row in first])
    if not test.any() or test.all():
        raise ValueError(f"{len(distinct)} distinct contexts leave no fit or no test episode with every={every}")
    return {"fit": episodes[~test], "policy": episodes[test]}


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


def planned_arms(task: str) -> dict[str, tuple]:
    """The plan's arms: the whole true context, each factor alone, and nothing (``name: (kept factors, None)``)."""
    names = feature_names(task)
    return {"true context": (names, None), **{f"{name} only": ((name,), None) for name in names}, "none": ((), None)}


def ceiling(data, task: str, arms: dict[str, tuple], seeds, splits=HELD_OUT, **training) -> list[dict]:
    """Rows ``{"arm", "seed", "split", swap test's figures}`` of every arm (``name: (kept factors, noise or
    None)``) and seed, trained on ``data["fit"]`` and scored on each of ``splits``; the noise draws differ per
    split and seed."""
    out = []
    for arm, (keep, noise) in arms.items():
        for seed in seeds:
            fit, _ = true_context_rows(data["fit"], task, keep, noise, seed=seed)
            fm = train(fit, seed=seed, **training)
            for offset, split in enumerate(splits, 1):
                rows, raw = true_context_rows(data[split], task, keep, noise, seed=seed + 1000 * offset)
                with torch.no_grad():
                    out.append({"arm": arm, "seed": seed, "split": split, **context_swap_test(fm, rows, raw)})
    return out


def table(rows: list[dict], splits=HELD_OUT) -> str:
    lines = ["median over seeds of the swap ratio (other context's L_FD / own), and L_FD with the own context"]
    heads = [*splits, *(f"own L_FD {split[:3]}" for split in splits)]
    lines.append(f"{'arm':<20} " + " ".join(f"{h:>12}" for h in heads))
    for arm in dict.fromkeys(r["arm"] for r in rows):
        cells = []
        for key in ("swap_ratio", "own_mean"):
            for split in splits:
                cells.append(statistics.median(r[key] for r in rows if r["arm"] == arm and r["split"] == split))
        lines.append(f"{arm:<20} " + " ".join(f"{c:>12.3f}" for c in cells))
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
    parser.add_argument("--replay", nargs="+", default=[], metavar="RUN_DIR", help="each run's own replay instead")
    parser.add_argument("--hold-every", type=int, default=5, help="--replay: hold out every n-th distinct context")
    args = parser.parse_args(argv)
    bad = [r2 for r2 in args.noise_r2 if not 0 < r2 < 1]
    if bad:  # (before any episode is collected)
        raise SystemExit(f"error: --noise-r2 values must lie in (0, 1), got {bad[0]}")
    torch.set_num_threads(1)
    training = dict(updates=args.updates, batch=args.batch, lr=1e-3, clip=1000.0, hidden=128)
    if args.replay:
        return main_replay(args, training)
    fields = {"max_steps": args.max_steps, "fit_contexts": args.fit_contexts}
    spec = EncoderDataSpec(**{k: v for k, v in fields.items() if v is not None})
    data = encoder_dataset(spec, cache_dir=args.cache_dir)
    names = feature_names(spec.task)
    arms = planned_arms(spec.task)
    for r2 in args.noise_r2:
        noise = noise_for_r2(data, spec.task, r2)
        arms[f"true, R² {r2:g}"] = (tuple(names), noise)
        arms[f"{names[-1]}, R² {r2:g}"] = ((names[-1],), noise)
    rows = ceiling(data, spec.task, arms, args.seeds, **training)
    args.out.mkdir(parents=True, exist_ok=True)
    record = {"dataset": spec.key(), "training": training, "seeds": args.seeds, "noise_r2": args.noise_r2, "rows": rows}
    (args.out / "ceiling.json").write_text(json.dumps(record, indent=1) + "\n")
    print(f"dataset {spec.key()}; {training}")
    print(table(rows))


def main_replay(args, training: dict) -> None:
    """``--replay``: the planned arms (no noise) on each run's replay, one table per run."""
    if args.noise_r2 or args.max_steps or args.fit_contexts:
        raise SystemExit("error: --replay takes none of --noise-r2, --max-steps, --fit-contexts")
    record = {"training": training, "seeds": args.seeds, "runs": {}}
    for run in args.replay:
        task = json.loads((Path(run) / "config.json").read_text())["task"]
        data = split_by_context(replay_episodes(run, task), every=args.hold_every)
        rows = ceiling(data, task, planned_arms(task), args.seeds, splits=("policy",), **training)
        record["runs"][str(run)] = {"episodes": {k: v.shape[0] for k, v in data.items()}, "rows": rows}
        print(f"{run}: {record['runs'][str(run)]['episodes']} episodes of {data['fit'].shape[1]} steps; {training}")
        print(table(rows, splits=("policy",)))
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "ceiling.json").write_text(json.dumps(record, indent=1) + "\n")


if __name__ == "__main__":
    main()
