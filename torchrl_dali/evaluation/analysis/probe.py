"""Context identifiability on random-policy data: L_FD training of an encoder and a ridge probe of its ``ĉ``.

Probe ``ĉ`` itself, not the encoder's hidden features: the 256-d pooled features of an *untrained* encoder
already predict the context well, so only the 8-d output shows what L_FD taught.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Mapping

import torch
from tensordict import TensorDict
from torch import Tensor, nn

from torchrl_dali.data.windows import context_tokens, sliding_windows
from torchrl_dali.envs import ContextSet, normalize_context
from torchrl_dali.linear_probe import r2_score, ridge_probe
from torchrl_dali.objectives.context_losses import ForwardDynamicsLoss

__all__ = [
    "collect_random_episodes",
    "episode_windows",
    "encode_episodes",
    "train_forward_dynamics",
    "identifiability_scores",
]


def _positive(name: str, value) -> None:
    if isinstance(value, bool) or not isinstance(value, int) or value < 1:
        raise ValueError(f"{name} must be a positive integer, got {value!r}")


def collect_random_episodes(
    task: str,
    contexts: ContextSet,
    *,
    episodes_per_context: int = 1,
    max_steps: int | None = None,
    seed: int = 0,
    action_repeat: int = 2,
) -> TensorDict:
    """Uniform-random-action episodes, ``episodes_per_context`` under every context of the set (cycled in order).

    The episode runner's one stream (:func:`~torchrl_dali.envs.episodes.run_batched_trajectories`,
    ``seeding="stream"``): one env seeded once with ``seed``, the actions from one generator seeded with ``seed``.

    Returns:
        A ``[E, max_steps]`` TensorDict (``max_steps`` default: the full episode) with ``"observation"``,
        ``"action"``, ``"is_init"``, ``("next", "observation")`` and ``"context_value"`` (the raw ground truth in
        the set's feature order).
    """
    from torchrl_dali.envs.episodes import EpisodeJob, episode_steps, run_batched_trajectories

    _positive("episodes_per_context", episodes_per_context)
    _positive("action_repeat", action_repeat)
    full = episode_steps(action_repeat, None)
    if max_steps is None:
        max_steps = full
    elif isinstance(max_steps, bool) or not isinstance(max_steps, int) or not 1 <= max_steps <= full:
        raise ValueError(
            f"max_steps must be None or an integer in [1, {full}] (the task's episode at action_repeat "
            f"{action_repeat}), got {max_steps!r}"
        )
    names = contexts.names
    keys = {
        "observation": "observation",
        "action": "action",
        "is_init": "is_init",
        "next_observation": ("next", "observation"),
        "context_value": lambda td: torch.cat([td["context", name] for name in names], dim=-1),
    }
    n = len(contexts)
    jobs = [EpisodeJob(k % n, contexts[k % n], k // n) for k in range(n * episodes_per_context)]
    order = {job: k for k, job in enumerate(jobs)}
    episodes: list = [None] * len(jobs)
    env = dict(task=task, action_repeat=action_repeat, max_episode_steps=max_steps, seed=seed)
    runs = run_batched_trajectories("random", jobs, keys, num_envs=1, seeding="stream", **env)
    for job, _, steps in runs:
        episodes[order[job]] = steps.rename_key_("next_observation", ("next", "observation"))
    return torch.stack(episodes)


def episode_windows(episodes: TensorDict, window: int) -> Tensor:
    """All windows of stored episodes, ``[E, T, K, D]`` (:func:`sliding_windows` on their tokens)."""
    tokens = context_tokens(episodes["observation"], episodes["action"], episodes["is_init"])
    return sliding_windows(tokens, episodes["is_init"], window)


@torch.no_grad()
def encode_episodes(encoder: nn.Module, windows: Tensor, chunk: int = 4096) -> Tensor:
    """``ĉ`` for every window ``[..., K, D]`` (no gradient, in chunks), ``[..., context_dim]``."""
    flat = windows.reshape(-1, *windows.shape[-2:])
    out = torch.cat([encoder(flat[i : i + chunk]) for i in range(0, len(flat), chunk)])
    return out.reshape(*windows.shape[:-2], -1)


def train_forward_dynamics(
    encoder: nn.Module,
    forward_model: nn.Module,
    episodes: TensorDict,
    *,
    window: int = 64,
    steps: int = 1000,
    batch_size: int = 64,
    lr: float = 1e-3,
    encoder_lr: float | None = None,
    lr_decay: str = "constant",
    grad_clip: float = 100.0,
    seed: int = 0,
    max_seconds: float | None = None,
    callback: Callable[[int, float], None] | None = None,
    optimizer: torch.optim.Optimizer | None = None,
) -> list[float]:
    """Trains ``g_φ`` and ``f^w_φ`` with L_FD alone on random windows of stored episodes; returns every loss.

    Each step draws ``batch_size`` (episode, step) pairs uniformly, encodes the window ending there and regresses
    the standardised delta ``o_{t+1} - o_t`` with the world-model loss's L_FD
    (:meth:`~torchrl_dali.objectives.context_losses.ForwardDynamicsLoss.transition_loss`, the moving statistics
    updated from each batch). Stops after ``steps`` or ``max_seconds``. The encoder may get its own rate: with
    Adam a hidden layer's output moves in proportion to its width, and at width 256 ``encoder_lr = lr * 64 / 256``
    fixed a plateau (``benchmarks/bench_identifiability.py``).

    Args:
        encoder, forward_model, episodes: the modules and ``[E, T]`` episodes of :func:`collect_random_episodes`.
        window, steps, batch_size: ``K``, most gradient steps, windows per step.
        lr, encoder_lr: Adam learning rates of the forward model and of the encoder (default ``lr``); ignored
            with ``optimizer`` (one over both modules, to continue an earlier call's training).
        lr_decay: ``"constant"``, or ``"cosine"``: every group's rate follows a half cosine to 0, the progress
            the larger of ``step / steps`` and ``elapsed / max_seconds``.
        grad_clip, seed, max_seconds: gradient-norm clip, seed of the batch draws, wall-clock budget.
        callback: called as ``callback(step, loss)`` after every step.
    """
    tokens = context_tokens(episodes["observation"], episodes["action"], episodes["is_init"])
    windows = sliding_windows(tokens, episodes["is_init"], window)  # [E, T, K, D]
    obs, act, next_obs = episodes["observation"], episodes["action"], episodes["next", "observation"]
    loss_fd = ForwardDynamicsLoss(encoder, forward_model, window)
    E, T = obs.shape[:2]
    if lr_decay not in ("constant", "cosine"):
        raise ValueError(f"unknown lr_decay {lr_decay!r}; allowed values are ['constant', 'cosine']")
    params = list(encoder.parameters()) + list(forward_model.parameters())
    optim = optimizer or torch.optim.Adam(
        [
            {"params": list(encoder.parameters()), "lr": lr if encoder_lr is None else encoder_lr},
            {"params": list(forward_model.parameters()), "lr": lr},
        ]
    )
    initial_lrs = [group["lr"] for group in optim.param_groups]
    generator = torch.Generator().manual_seed(seed)
    encoder.train()
    forward_model.train()
    losses: list[float] = []
    start = time.perf_counter()
    for step in range(steps):
        if lr_decay == "cosine":
            progress = step / steps
            if max_seconds is not None:
                progress = max(progress, (time.perf_counter() - start) / max_seconds)
            for group, initial in zip(optim.param_groups, initial_lrs, strict=True):
                group["lr"] = initial * 0.5 * (1.0 + math.cos(math.pi * min(progress, 1.0)))
        e = torch.randint(E, (batch_size,), generator=generator)
        t = torch.randint(T, (batch_size,), generator=generator)
        encoder.update_statistics(tokens[e, t])
        context = encoder(windows[e, t])
        loss = loss_fd.transition_loss(obs[e, t], act[e, t], next_obs[e, t], context, update_statistics=True)
        loss = loss["loss_forward_dynamics"]
        optim.zero_grad(set_to_none=True)
        loss.backward()
        nn.utils.clip_grad_norm_(params, grad_clip)
        optim.step()
        losses.append(float(loss.detach()))
        if callback is not None:
            callback(step, losses[-1])
        if max_seconds is not None and time.perf_counter() - start > max_seconds:
            break
    if lr_decay == "cosine":  # leave a passed-in optimizer as it was given
        for group, initial in zip(optim.param_groups, initial_lrs, strict=True):
            group["lr"] = initial
    encoder.eval()
    forward_model.eval()
    return losses


def identifiability_scores(
    encoder: nn.Module,
    task: str,
    train_episodes: TensorDict,
    eval_episodes: Mapping[str, TensorDict],
    *,
    window: int = 64,
    l2: float = 1e-3,
    full_windows: bool = True,
    stride: int = 1,
) -> dict[str, dict[str, Tensor]]:
    """Fits the ridge probe ``ĉ -> normalised context`` per window of ``train_episodes`` and scores it elsewhere.

    ``eval_episodes``: name -> episodes to score (e.g. ``"interpolate"``); ``full_windows``: only windows ending
    at ``t >= K - 1`` (no padding), every ``stride``-th. Returns ``{name: {"window": R² [n_features], "episode":
    R² [n_features]}}``, ``"train"`` included; ``"episode"`` applies the probe to each episode's mean ``ĉ``.
    """
    first = window - 1 if full_windows else 0

    def features(episodes):
        c = encode_episodes(encoder, episode_windows(episodes, window)[:, first::stride])  # [E, T', C]
        return c, normalize_context(task, episodes["context_value"][:, first::stride])  # [E, T', F]

    c_train, y_train = features(train_episodes)
    probe = ridge_probe(c_train.reshape(-1, c_train.shape[-1]), y_train.reshape(-1, y_train.shape[-1]), l2=l2)
    scores = {}
    for name, episodes in {"train": train_episodes, **eval_episodes}.items():
        c, y = (c_train, y_train) if name == "train" else features(episodes)
        per_window = r2_score(probe(c.reshape(-1, c.shape[-1])), y.reshape(-1, y.shape[-1]))
        scores[name] = {"window": per_window, "episode": r2_score(probe(c.mean(1)), y[:, 0])}
    return scores
