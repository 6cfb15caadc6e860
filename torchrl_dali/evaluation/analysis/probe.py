"""Context identifiability: does the 8-d ``ĉ`` linearly encode the hidden physics?

The paper's central claim is that L_FD makes ``ĉ`` carry the context. This
module measures it: collect random-policy episodes under known contexts
(:func:`collect_random_episodes`), train the encoder and forward model with
L_FD alone (:func:`train_forward_dynamics`), then fit a closed-form ridge
probe from ``ĉ`` to the normalised ground truth on training contexts
(:func:`ridge_probe`) and score it on held-out contexts (:func:`r2_score`,
:func:`identifiability_scores`). Probe ``ĉ`` itself, not the encoder's
hidden features: the 256-d pooled features of an *untrained* encoder already
predict the context well, so only the 8-d output shows what L_FD taught.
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
from torchrl_dali.linear_probe import LinearProbe, r2_score, ridge_probe
from torchrl_dali.objectives.context_losses import ForwardDynamicsLoss

__all__ = [
    "LinearProbe",
    "ridge_probe",
    "r2_score",
    "collect_random_episodes",
    "episode_windows",
    "encode_episodes",
    "train_forward_dynamics",
    "identifiability_scores",
]


def collect_random_episodes(
    task: str,
    contexts: ContextSet,
    *,
    episodes_per_context: int = 1,
    max_steps: int | None = None,
    seed: int = 0,
    action_repeat: int = 2,
) -> TensorDict:
    """Uniform-random-action episodes, ``episodes_per_context`` under every context of the set.

    The episode runner's one stream (:func:`~torchrl_dali.envs.episodes.run_batched_trajectories`,
    ``seeding="stream"``): the episodes run one after the other in one env seeded once with ``seed``,
    the actions drawn from one generator seeded with ``seed``.

    Args:
        task: the task.
        contexts: the contexts (cycled in order: every context once, then again).
        episodes_per_context: episodes under each context.
        max_steps: steps per episode, at most the task's episode (``None``: the full episode).
        seed: seed of the env and the actions.
        action_repeat: physics control steps per agent step.

    Returns:
        A ``[E, max_steps]`` TensorDict (``E = len(contexts) * episodes_per_context``,
        contexts cycled in order) with ``"observation"``, ``"action"``,
        ``"is_init"``, ``("next", "observation")`` and ``"context_value"``
        (the raw ground truth in the set's feature order, ``[E, max_steps, n_features]``).

    Raises:
        ValueError: ``episodes_per_context`` or ``action_repeat`` < 1, or ``max_steps`` outside
            ``[1, the task's episode]``.

    Examples:
        >>> from torchrl_dali.envs import ContextSet
        >>> contexts = ContextSet("ball_in_cup-catch", [{"gravity": 3.0}, {"gravity": 15.0}])
        >>> data = collect_random_episodes("ball_in_cup-catch", contexts, episodes_per_context=2, max_steps=10)
        >>> data.batch_size, data["context_value"][:, 0, 0].tolist()
        (torch.Size([4, 10]), [3.0, 15.0, 3.0, 15.0])
    """
    from torchrl_dali.envs.episodes import EpisodeJob, episode_steps, run_batched_trajectories

    if isinstance(episodes_per_context, bool) or not isinstance(episodes_per_context, int) or episodes_per_context < 1:
        raise ValueError(f"episodes_per_context must be a positive integer, got {episodes_per_context!r}")
    if isinstance(action_repeat, bool) or not isinstance(action_repeat, int) or action_repeat < 1:
        raise ValueError(f"action_repeat must be a positive integer, got {action_repeat!r}")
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
    runs = run_batched_trajectories(
        "random",
        jobs,
        keys,
        task=task,
        action_repeat=action_repeat,
        max_episode_steps=max_steps,
        seed=seed,
        num_envs=1,
        seeding="stream",
    )
    for job, _, steps in runs:
        steps.rename_key_("next_observation", ("next", "observation"))
        episodes[order[job]] = steps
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
    """Trains ``g_φ`` and ``f^w_φ`` with L_FD alone on random windows of stored episodes.

    Each step draws ``batch_size`` (episode, step) pairs uniformly, encodes
    the window ending there and regresses the standardised delta
    ``o_{t+1} - o_t`` with :meth:`ForwardDynamicsLoss.transition_loss
    <torchrl_dali.objectives.context_losses.ForwardDynamicsLoss.transition_loss>`, the L_FD of
    the world-model loss (the moving statistics of the encoder's tokens and of
    the forward model are updated from each batch's newest tokens and
    transitions). Stops after ``steps`` or ``max_seconds``.

    The encoder may get its own learning rate: with Adam, a step moves every
    weight by about ``lr``, so a hidden layer's output moves in proportion to
    its width. At the paper's width (256) and the forward model's rate
    (3e-3) the encoder's ĉ changed ~4x faster than at width 64, L_FD
    plateaued and the probe stayed poor; ``encoder_lr = lr * 64 / 256``
    fixed it (``benchmarks/bench_identifiability.py``).

    Args:
        encoder: the context encoder ``g_φ``.
        forward_model: the :class:`~torchrl_dali.modules.forward_model.ForwardModel`.
        episodes: ``[E, T]`` episodes of :func:`collect_random_episodes`.
        window: the window length ``K``.
        steps: most gradient steps.
        batch_size: windows per step.
        lr: Adam learning rate of the forward model, and of the encoder unless
            ``encoder_lr`` is given (both ignored when ``optimizer`` is given).
        encoder_lr: Adam learning rate of the encoder (default ``lr``).
        lr_decay: ``"constant"``, or ``"cosine"``: every group's rate follows
            a half cosine from its initial value to 0 over the run, the
            progress being the larger of ``step / steps`` and
            ``elapsed / max_seconds`` (so a time-limited run anneals too).
        grad_clip: gradient-norm clip.
        seed: seed of the batch draws.
        max_seconds: wall-clock budget.
        callback: called as ``callback(step, loss)`` after every step.
        optimizer: an optimizer over both modules' parameters, to continue
            an earlier call's training (a fresh Adam otherwise).

    Returns:
        The loss of every step taken.
    """
    tokens = context_tokens(episodes["observation"], episodes["action"], episodes["is_init"])
    windows = sliding_windows(tokens, episodes["is_init"], window)  # [E, T, K, D]
    obs, act, next_obs = episodes["observation"], episodes["action"], episodes["next", "observation"]
    loss_fd = ForwardDynamicsLoss(encoder, forward_model, window)
    E, T = obs.shape[:2]
    if lr_decay not in ("constant", "cosine"):
        raise ValueError(f"unknown lr_decay {lr_decay!r}; allowed values are ['constant', 'cosine']")
    params = list(encoder.parameters()) + list(forward_model.parameters())
    if optimizer is None:
        groups = [
            {"params": list(encoder.parameters()), "lr": lr if encoder_lr is None else encoder_lr},
            {"params": list(forward_model.parameters()), "lr": lr},
        ]
        optim = torch.optim.Adam(groups)
    else:
        optim = optimizer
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
    """Fits the ridge probe ``ĉ -> normalised context`` on ``train_episodes`` and scores it elsewhere.

    The probe is fit per window; ``"episode"`` scores apply it to each
    episode's mean ``ĉ`` (equal to averaging the per-window predictions,
    the probe being linear).

    Args:
        encoder: the context encoder (its 8-d output is probed).
        task: the task, for :func:`~torchrl_dali.envs.normalize_context`.
        train_episodes: ``[E, T]`` episodes of :func:`collect_random_episodes` to fit on.
        eval_episodes: name -> episodes to score (e.g. ``"interpolate"``, ``"extrapolate"``).
        window: the window length ``K``.
        l2: ridge penalty.
        full_windows: use only windows ending at ``t >= K - 1`` (no padding).
        stride: use every ``stride``-th of those windows (cheaper).

    Returns:
        ``{name: {"window": R² [n_features], "episode": R² [n_features]}}``,
        ``"train"`` included.
    """

    first = window - 1 if full_windows else 0

    def features(episodes):
        windows = episode_windows(episodes, window)[:, first::stride]
        c = encode_episodes(encoder, windows)  # [E, T', C]
        y = normalize_context(task, episodes["context_value"][:, first::stride])  # [E, T', F]
        return c, y

    c_train, y_train = features(train_episodes)
    probe = ridge_probe(c_train.reshape(-1, c_train.shape[-1]), y_train.reshape(-1, y_train.shape[-1]), l2=l2)
    scores = {}
    for name, episodes in {"train": train_episodes, **eval_episodes}.items():
        c, y = (c_train, y_train) if name == "train" else features(episodes)
        per_window = r2_score(probe(c.reshape(-1, c.shape[-1])), y.reshape(-1, y.shape[-1]))
        per_episode = r2_score(probe(c.mean(1)), y[:, 0])
        scores[name] = {"window": per_window, "episode": per_episode}
    return scores
