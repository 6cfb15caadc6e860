"""Watch the context encoder while a run trains: a ridge probe from ``ĉ`` to the true context.

Every ``probe_every`` env steps (:attr:`~torchrl_dali.training.config.TrainConfig.probe_interval`),
:class:`ContextMonitor` takes the last whole episodes of the replay storage (by index: no random draw),
recomputes ``ĉ_t`` with the agent's encoder (no grad, the world model's view:
:meth:`~torchrl_dali.objectives.world_model_loss.DALIWorldModelLoss.context_embeddings`) and scores ridge
probes (:func:`~torchrl_dali.linear_probe.ridge_probe`) to the normalised true context, cross-fitted over
contexts (:func:`probe_scores`: each fold of contexts predicted by a probe fit on the others; one small
hold-out swings with its draw). It reports ``r2_<feature>`` (per step), ``r2_<feature>_episode`` (per
episode mean) and ``swap_ratio`` (L_FD with another context's ĉ over L_FD with the episode's own,
:func:`~torchrl_dali.objectives.context_diagnostics.context_swap_test`; 1.0: the forward model ignores the
context), since random window features alone already predict the context. Its folds are seeded from the
run's seed and env step: the training random streams, hence the trained weights, do not depend on it.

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
        folds: groups the distinct contexts are dealt into (more when a probe would be fit on fewer than
            ``min_contexts - 2`` contexts).
        seed: seed of the deal.
        l2: ridge penalty (on standardised features).
        min_contexts: fewer distinct contexts give no score (a probe fit on 2 extrapolates wildly).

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
    """The last whole episodes of a replay ``storage``, ``[E, episode_length]`` (``None``: none complete).

    ``written``: steps written so far (the run's env steps), in order, round-robin; with ``num_envs`` lockstep
    envs, episodes end on multiples of ``num_envs * episode_length`` and the envs' steps are grouped back by
    their ``"episode"`` ids. At most ``max_episodes`` (rounded up to whole rounds of ``num_envs``).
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
        agent: the run's :class:`~torchrl_dali.agent.Agent` (a DALI variant; else a ``ValueError``).
        task: the task (context factor names and normalisation).
        seed: the run's seed (with the env step, seeds the folds).
        max_episodes: the most recent episodes probed.
        folds: as in :func:`probe_scores`.
        chunk: episodes encoded at a time (bounds the memory of the encoder pass).
        swap: also report ``swap_ratio`` (its seconds so far: :attr:`swap_time`).
    """

    def __init__(self, agent, task: str, *, seed=0, max_episodes=16, folds=4, chunk=4, swap=True):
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
                part = from_storage(part.clone(recurse=False))  # a shallow copy: the stored uint8 pixels stay
                context = self.loss.context_embeddings(part, start=0)  # the window ending at each next observation
                parts.append(context.float().cpu())
                if rows:
                    inputs = self.loss._context_inputs(part)
                    row_parts.append(forward_dynamics_rows(self.loss.context, *inputs, context=context))
        finally:
            self.loss.train(was_training)
        return torch.cat(parts), contexts, (_cat_rows(row_parts) if rows else None)

    def replay_episodes(self, replay, env_steps: int, config, max_episodes: int | None = None):
        """The last ``max_episodes`` (default: the monitor's) whole episodes of a run's ``replay`` buffer."""
        length, n = config.episode_length, config.num_envs
        return recent_episodes(replay.storage, env_steps, episode_length=length, num_envs=n,
                               max_episodes=max_episodes or self.max_episodes)  # fmt: skip

    def probe_replay(self, replay, env_steps: int, config, device=None) -> dict[str, float]:
        """The scores of :meth:`replay_episodes` (random streams untouched)."""
        episodes = self.replay_episodes(replay, env_steps, config)
        with preserve_rng():
            return self(episodes, env_steps, device=device)


def _cat_rows(parts: list[FDRows]) -> FDRows:
    if len(parts) == 1:
        return parts[0]
    return FDRows(*(torch.cat([getattr(p, f.name) for p in parts]) for f in dataclasses.fields(FDRows)))


def progress_text(scores: dict[str, float]) -> str:
    """A short progress-line figure: the mean per-episode R² over factors (``""`` if none)."""
    values = [v for k, v in scores.items() if k.endswith("_episode")]
    return f"{np.mean(values):.2f}" if values else ""
