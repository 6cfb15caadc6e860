"""Zero-shot evaluation: a policy's deterministic returns for N episodes in each of a few contexts.

Episodes run through ``evaluate_runs``' batched runner, each seeded by ``episode_seed(seed, context, episode)``,
so a return depends on neither the batch nor the caller's random stream.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field

import numpy as np

from torchrl_dali.envs import ContextSet
from torchrl_dali.envs.contexts import REGIMES, regime
from torchrl_dali.envs.episodes import DEFAULT_NUM_ENVS, EpisodeJob, run_batched_episodes

__all__ = ["ContextResult", "select_contexts", "evaluate", "summarize", "format_summary"]


@dataclass
class ContextResult:
    """The undiscounted ``returns`` (one per episode) under one full ``context`` of a ``regime``."""

    context: dict[str, float]
    regime: str
    returns: list[float] = field(default_factory=list)

    @property
    def mean(self) -> float:
        return float(np.mean(self.returns)) if self.returns else float("nan")


def select_contexts(
    task: str, per_regime: int = 2, regimes: Sequence[str] = ("interpolate", "extrapolate")
) -> ContextSet:
    """``per_regime`` contexts of each regime of the task's evaluation grid, spread evenly over its list.

    Examples:
        >>> from torchrl_dali.evaluation import select_contexts
        >>> contexts = select_contexts("walker-walk", per_regime=2)
        >>> len(contexts), contexts.regimes
        (4, ('interpolate', 'interpolate', 'extrapolate', 'extrapolate'))
    """
    if per_regime < 1:
        raise ValueError(f"per_regime must be >= 1, got {per_regime}")
    grid = ContextSet.evaluation_grid(task)
    chosen = []
    for name in regimes:
        if name not in REGIMES:
            raise ValueError(f"unknown regime {name!r}; allowed regimes are {list(REGIMES)}")
        members = [c for c, r in zip(grid, grid.regimes, strict=True) if r == name]
        picks = np.unique(np.linspace(0, len(members) - 1, min(per_regime, len(members))).round().astype(int))
        chosen += [members[i] for i in picks]
    return ContextSet(task, chosen)


def evaluate(
    policy,
    task: str,
    contexts: ContextSet | Iterable[Mapping[str, float]] | str,
    *,
    episodes: int = 1,
    modality: str = "featurized",
    action_repeat: int = 2,
    max_episode_steps: int | None = None,
    seed: int = 0,
    primer=None,
    deterministic: bool = True,
    num_envs: int = DEFAULT_NUM_ENVS,
) -> list[ContextResult]:
    """Returns of ``policy`` over ``episodes`` episodes per context.

    Args:
        policy: an :class:`~torchrl_dali.agent.Agent`, a TorchRL policy (with the ``primer`` of a recurrent one),
            or ``"random"`` (uniform actions).
        task, contexts: the task and a :class:`ContextSet`, a list of (partial) contexts or a set name.
        episodes: episodes per context.
        modality, action_repeat, max_episode_steps: the env, as in training (``None``: the full episode).
        seed: the evaluation seed (episode ``e`` of the ``i``-th context: ``episode_seed(seed, i, e)``).
        deterministic: act with the actor's mode (``False``: sample; the returns then depend on ``num_envs``).
        num_envs: envs stepped together.

    Examples:
        >>> from torchrl_dali.evaluation import evaluate, select_contexts
        >>> contexts = select_contexts("walker-walk", per_regime=1)
        >>> results = evaluate("random", "walker-walk", contexts, max_episode_steps=10)
        >>> [(r.regime, len(r.returns)) for r in results]
        [('interpolate', 1), ('extrapolate', 1)]
        >>> all(r.mean >= 0 for r in results)  # dm_control rewards lie in [0, 1] per step
        True
    """
    if episodes < 1:
        raise ValueError(f"episodes must be >= 1, got {episodes}")
    if not isinstance(contexts, ContextSet):
        contexts = ContextSet.from_name(task, contexts) if isinstance(contexts, str) else ContextSet(task, contexts)
    if hasattr(policy, "policy") and hasattr(policy, "primer"):  # an Agent
        policy, primer = policy.policy, policy.primer()
    if isinstance(policy, str) and policy != "random":
        raise ValueError(f"unknown policy {policy!r}: pass a policy, an Agent or 'random'")
    jobs = [EpisodeJob(i, dict(c), e) for i, c in enumerate(contexts) for e in range(episodes)]
    env = dict(task=task, modality=modality, action_repeat=action_repeat, max_episode_steps=max_episode_steps)
    returns = dict(
        run_batched_episodes(
            policy, jobs, seed=seed, primer=primer, num_envs=num_envs, deterministic=deterministic, **env
        )
    )
    results = [ContextResult(dict(c), regime(task, c)) for c in contexts]
    for job in jobs:
        results[job.context_index].returns.append(returns[job])
    return results


def summarize(results: Sequence[ContextResult]) -> dict[str, dict[str, float]]:
    """Per regime: ``{"mean": mean of the per-context means, "contexts": n, "episodes": m}``."""
    summary = {}
    for name in REGIMES:
        members = [r for r in results if r.regime == name]
        if members:
            summary[name] = {
                "mean": float(np.mean([r.mean for r in members])),
                "contexts": len(members),
                "episodes": sum(len(r.returns) for r in members),
            }
    return summary


def format_summary(
    results: Sequence[ContextResult], title: str = "zero-shot returns", baseline: Sequence[ContextResult] | None = None
) -> str:
    """A small text table: one line per context, then one per regime.

    ``baseline``: the uniform random policy's results on the same contexts (in the same order), printed beside
    each mean (a return means little without it: on ``walker-walk`` the random policy scores about 48).

    Examples:
        >>> a = [ContextResult({"gravity": 9.81}, "interpolate", [20.0, 30.0])]
        >>> b = [ContextResult({"gravity": 9.81}, "interpolate", [50.0, 40.0])]
        >>> print(format_summary(a, "returns", baseline=b))
        returns (random: the uniform random policy on the same contexts and episodes)
          interpolate  gravity=9.81                             return     25.0  random     45.0  (2 episodes)
          interpolate  mean over 1 contexts:     25.0  random:     45.0
    """
    if baseline is not None:
        if [r.context for r in baseline] != [r.context for r in results]:
            raise ValueError("the baseline must be evaluated on the same contexts, in the same order, as the results")
        title += " (random: the uniform random policy on the same contexts and episodes)"
    lines = [title]
    for i, r in enumerate(results):
        context = ", ".join(f"{k}={v:g}" for k, v in r.context.items())
        random = "" if baseline is None else f"  random {baseline[i].mean:8.1f}"
        lines.append(f"  {r.regime:<12} {context:<40} return {r.mean:8.1f}{random}  ({len(r.returns)} episodes)")
    random_means = {} if baseline is None else summarize(baseline)
    for name, s in summarize(results).items():
        random = f"  random: {random_means[name]['mean']:8.1f}" if name in random_means else ""
        lines.append(f"  {name:<12} mean over {s['contexts']} contexts: {s['mean']:8.1f}{random}")
    return "\n".join(lines)
