"""Watch the context encoder while a run trains: a ridge probe from ``ĉ`` to the true context.

Every ``probe_every`` env steps (:attr:`~torchrl_dali.training.config.TrainConfig.probe_interval`),
:class:`ContextMonitor` takes the last whole episodes of the replay storage (read by index: no
sampler, no random draw), recomputes ``ĉ_t`` for every step with the agent's encoder (no grad,
:meth:`~torchrl_dali.objectives.world_model_loss.DALIWorldModelLoss.context_embeddings`, the
world model's view: the window ending at each next observation), and fits the closed-form ridge
probe of :func:`~torchrl_dali.linear_probe.ridge_probe` (torch only) from ``ĉ`` to the
normalised ground-truth context, cross-fitted over contexts: the distinct contexts are dealt
into ``folds`` groups, and each group's episodes are predicted by a probe fit on the episodes
of the other groups only. The R² of these out-of-fold predictions, pooled over all episodes,
is what it reports:

- ``r2_<feature>``: per step (every step of every episode),
- ``r2_<feature>_episode``: per episode (each episode's mean ``ĉ`` through its fold's probe).

Scoring every context, not one held-out draw of a few, keeps the figure from swinging with
the draw: on 16 episodes a single 30 % hold-out scores 5 contexts, and when their true
values happen to lie close together the R² (relative to their own spread) falls far below
zero. The folds are dealt by a generator seeded from the run's seed and the env step, so the
monitor never touches the training random streams and the trained weights do not depend on
whether it runs. An R² where a factor does not vary among the episodes is NaN (not logged).

The R² alone cannot show learning (random features of a window already predict the context), so
the monitor also reports ``swap_ratio``: the run's forward model on the same episodes, L_FD with
another context's mean ``ĉ`` over L_FD with the episode's own
(:func:`~torchrl_dali.objectives.context_diagnostics.context_swap_test`; 1.0: the forward model
ignores the context).

>>> import torch
>>> g = torch.Generator().manual_seed(0)
>>> context = torch.rand(8, 1, 2, generator=g).expand(8, 50, 2)           # 8 episodes of 50 steps
>>> c_hat = context @ torch.randn(2, 4, generator=g) + 0.01 * torch.randn(8, 50, 4, generator=g)
>>> scores = probe_scores(c_hat, context, ["gravity", "string_length"], seed=0)
>>> scores["r2_gravity"] > 0.99, scores["r2_string_length_episode"] > 0.99
(True, True)
"""

from __future__ import annotations

import dataclasses
import math
import time
from collections.abc import Sequence

import numpy as np
import torch
from tensordict import TensorDictBase
from torch import Tensor

from torchrl_dali.envs.contexts import feature_names, normalize_context
from torchrl_dali.linear_probe import r2_or_nan, ridge_probe
from torchrl_dali.objectives.context_diagnostics import FDRows, context_swap_test, forward_dynamics_rows
from torchrl_dali.training.env_state import preserve_rng
from torchrl_dali.training.replay import from_storage

__all__ = ["ContextMonitor", "probe_scores", "recent_episodes", "progress_text", "MIN_CONTEXTS"]

#: The fewest distinct contexts (episodes) the monitor scores: each probe is then fit on at least 4.
MIN_CONTEXTS = 6


def probe_scores(
    features: Tensor,
    contexts: Tensor,
    names: Sequence[str],
    *,
    folds: int = 4,
    seed: int = 0,
    l2: float = 1e-3,
    min_contexts: int = MIN_CONTEXTS,
) -> dict[str, float]:
    """Out-of-fold R² of ridge probes ``features -> contexts``, cross-fitted over the episodes' contexts.

    Args:
        features: ``[E, T, D]`` per-step features of ``E`` episodes.
        contexts: ``[E, T, F]`` (normalised) context of each step (constant within an episode).
        names: the ``F`` factor names.
        folds: groups the distinct contexts are dealt into (more when a probe would otherwise be
            fit on fewer than ``min_contexts - 2`` contexts); each group is predicted by a probe fit
            on the others.
        seed: seed of the deal.
        l2: ridge penalty (on standardised features).
        min_contexts: fewer distinct contexts give no score (a probe fit on 2 contexts
            extrapolates wildly: R² of -40 was seen).

    Returns:
        ``{"r2_<name>": per-step R², "r2_<name>_episode": per-episode-mean R²}``, finite values only;
        empty with fewer than ``min_contexts`` distinct contexts.

    Raises:
        ValueError: shapes that do not fit, or ``folds`` below 2.
    """
    if features.dim() != 3 or contexts.dim() != 3 or features.shape[:2] != contexts.shape[:2]:
        raise ValueError(
            f"expected features [E, T, D] and contexts [E, T, F] with the same E and T, got "
            f"{tuple(features.shape)} and {tuple(contexts.shape)}"
        )
    if contexts.shape[-1] != len(names):
        raise ValueError(f"{len(names)} names {list(names)} for {contexts.shape[-1]} context factors")
    if folds < 2:
        raise ValueError(f"folds must be at least 2 (each fold is predicted by a probe fit on the others), got {folds}")
    episode_context = contexts[:, 0].double()
    distinct, inverse = torch.unique(episode_context.round(decimals=9), dim=0, return_inverse=True)
    n = len(distinct)
    if n < max(4, min_contexts):
        return {}
    keep = max(2, min_contexts - 2)  # the fewest contexts a probe is fit on
    k = min(folds, n)
    while k < n and n - math.ceil(n / k) < keep:  # more, smaller folds: every probe fit on >= keep contexts
        k += 1
    order = torch.randperm(n, generator=torch.Generator().manual_seed(seed))
    fold_of_context = torch.empty(n, dtype=torch.long)
    fold_of_context[order] = torch.arange(n) % k
    fold = fold_of_context[inverse]
    x, y = features.double(), contexts.double()
    step_prediction, episode_prediction = torch.empty_like(y), torch.empty_like(y[:, 0])
    for j in range(k):
        held = fold == j
        probe = ridge_probe(x[~held].flatten(0, 1), y[~held].flatten(0, 1), l2=l2)
        step_prediction[held] = probe(x[held].flatten(0, 1)).reshape(y[held].shape)
        episode_prediction[held] = probe(x[held].mean(1))
    per_step = r2_or_nan(step_prediction.flatten(0, 1), y.flatten(0, 1))
    per_episode = r2_or_nan(episode_prediction, y[:, 0])
    scores = {}
    for name, step_r2, episode_r2 in zip(names, per_step.tolist(), per_episode.tolist(), strict=True):
        if math.isfinite(step_r2):
            scores[f"r2_{name}"] = step_r2
        if math.isfinite(episode_r2):
            scores[f"r2_{name}_episode"] = episode_r2
    return scores


def recent_episodes(
    storage, written: int, *, episode_length: int, num_envs: int = 1, max_episodes: int = 16
) -> TensorDictBase | None:
    """The last whole episodes of a replay storage, ``[E, episode_length]`` (``None``: none complete).

    The loop writes every collected step, in order, to a round-robin storage; with ``num_envs``
    lockstep envs, episode boundaries fall on multiples of ``num_envs * episode_length`` written steps
    and the envs' steps are interleaved batch by batch (grouped back by their ``"episode"`` ids).

    Args:
        storage: the replay buffer's storage (``replay.storage``).
        written: steps written so far (the run's env steps).
        episode_length, num_envs: as in the run's config.
        max_episodes: at most this many episodes (rounded up to whole rounds of ``num_envs``).
    """
    round_steps = num_envs * episode_length
    complete = written - written % round_steps  # the last episode boundary
    available = len(storage) - (written - complete)  # stored steps up to it (a round-robin storage forgets)
    rounds = min(max(0, available) // round_steps, -(-max_episodes // num_envs))
    if rounds == 0:
        return None
    steps = torch.arange(complete - rounds * round_steps, complete) % storage.max_size
    data = storage[steps]
    if num_envs > 1:
        data = data[torch.argsort(data.get("episode").reshape(-1), stable=True)]
    return data.reshape(rounds * num_envs, episode_length)


class ContextMonitor:
    """The probe of ``ĉ`` on recent replay data of one run (see the module docstring).

    Args:
        agent: the run's :class:`~torchrl_dali.agent.Agent` (a DALI variant: an inferred context).
        task: the task (context factor names and normalisation).
        seed: the run's seed (with the env step, seeds the held-out draw).
        max_episodes: the most recent episodes probed.
        folds: groups their distinct contexts are dealt into (:func:`probe_scores`).
        chunk: episodes encoded at a time (bounds the memory of the no-grad encoder pass).
        swap: also report ``swap_ratio``.

    Attributes:
        swap_time: seconds spent in the swap test so far (its share of the loop:
            ``benchmarks/bench_context_monitor.py``).

    Raises:
        ValueError: the agent's variant does not infer its context.
    """

    def __init__(
        self,
        agent,
        task: str,
        *,
        seed: int = 0,
        max_episodes: int = 16,
        folds: int = 4,
        chunk: int = 4,
        swap: bool = True,
    ):
        if not getattr(agent.world_model_loss, "inferred", False):
            raise ValueError(
                f"the context monitor probes an inferred ĉ; variant {agent.variant.name!r} has none (set probe_every=0)"
            )
        self.loss = agent.world_model_loss
        self.task, self.seed = task, seed
        self.names = feature_names(task)
        self.max_episodes, self.folds, self.chunk, self.swap = max_episodes, folds, chunk, swap
        self.swap_time = 0.0

    @torch.no_grad()
    def __call__(self, episodes: TensorDictBase | None, env_step: int, device=None) -> dict[str, float]:
        """The R² scores (and ``swap_ratio``) of ``episodes`` (``[E, T]`` stored steps, :func:`recent_episodes`);
        ``{}``: too few."""
        if episodes is None or episodes.shape[0] < MIN_CONTEXTS:
            return {}
        features, contexts, rows = self._encode(episodes, device, rows=self.swap)
        seed = int(np.random.SeedSequence([self.seed, env_step]).generate_state(1)[0])
        scores = probe_scores(features, contexts, self.names, folds=self.folds, seed=seed)
        if rows is not None:
            start = time.perf_counter()
            episode_context = contexts[:, 0].to(rows.context.device)
            if len(torch.unique(episode_context, dim=0)) > 1:
                scores["swap_ratio"] = context_swap_test(self.loss.forward_model, rows, episode_context)["swap_ratio"]
            self.swap_time += time.perf_counter() - start
        return scores

    @torch.no_grad()
    def features(self, episodes: TensorDictBase, device=None) -> tuple[Tensor, Tensor]:
        """``(ĉ [E, T, d], normalised true context [E, T, F])`` of ``episodes``, what the probes are fit on."""
        features, contexts, _ = self._encode(episodes, device, rows=False)
        return features, contexts

    def _encode(self, episodes: TensorDictBase, device, rows: bool):
        """:meth:`features` and, with ``rows``, L_FD's rows of the same pass (on ``device``)."""
        contexts = torch.cat([episodes.get(("next", "context", n)).float() for n in self.names], -1)
        contexts = normalize_context(self.task, contexts)
        was_training = self.loss.training
        self.loss.eval()
        parts, row_parts = [], []
        try:
            for first in range(0, episodes.shape[0], self.chunk):
                part = episodes[first : first + self.chunk]
                if device is not None:
                    part = part.to(device)
                part = _float_pixels(part)
                context = self.loss.context_embeddings(part, start=0)  # the window ending at each next observation
                parts.append(context.float().cpu())
                if rows:
                    inputs = self.loss._context_inputs(part)
                    row_parts.append(forward_dynamics_rows(self.loss.context, *inputs, context=context))
        finally:
            self.loss.train(was_training)
        return torch.cat(parts), contexts, (_cat_rows(row_parts) if rows else None)

    def replay_episodes(self, replay, env_steps: int, config, max_episodes: int | None = None):
        """The last ``max_episodes`` (default: the monitor's) whole episodes of a run's ``replay`` buffer
        (:func:`recent_episodes`; ``config``: the run's :class:`~torchrl_dali.training.config.TrainConfig`)."""
        return recent_episodes(
            replay.storage,
            env_steps,
            episode_length=config.episode_length,
            num_envs=config.num_envs,
            max_episodes=max_episodes or self.max_episodes,
        )

    def probe_replay(self, replay, env_steps: int, config, device=None) -> dict[str, float]:
        """The scores of :meth:`replay_episodes` (random streams untouched)."""
        episodes = self.replay_episodes(replay, env_steps, config)
        with preserve_rng():
            return self(episodes, env_steps, device=device)


def _cat_rows(parts: list[FDRows]) -> FDRows:
    if len(parts) == 1:
        return parts[0]
    return FDRows(*(torch.cat([getattr(p, f.name) for p in parts]) for f in dataclasses.fields(FDRows)))


def _float_pixels(data: TensorDictBase) -> TensorDictBase:
    return from_storage(data.clone(recurse=False))  # a shallow copy: the stored uint8 pixels stay


def progress_text(scores: dict[str, float]) -> str:
    """A short progress-line figure: the mean per-episode R² over factors (``""`` if none)."""
    values = [v for k, v in scores.items() if k.endswith("_episode")]
    return f"{np.mean(values):.2f}" if values else ""
