"""The former episode loop (one env per context, one episode at a time, a batch-1 policy), kept as a reference.

No evaluation runs it: :func:`~torchrl_dali.evaluation.episodes.run_batched_episodes` is the one
episode runner. It stays as the oracle of ``tests/test_batched_episodes.py`` (the batched
runner with one env and ``min_rows=1`` must give its rows exactly) and as the baseline
``benchmarks/bench_evaluation.py`` times the batched runner against.

>>> dict(reference_episodes("random", task="walker-walk", context={}, context_index=0, episodes=[0],
...                         max_episode_steps=5)).keys()
dict_keys([0])
"""

from __future__ import annotations

from collections.abc import Iterator, Mapping, Sequence

import torch

from torchrl_dali.evaluation.episodes import RANDOM, context_env, episode_seed, episode_steps

__all__ = ["reference_episodes"]


def reference_episodes(
    policy,
    *,
    task: str,
    context: Mapping[str, float],
    context_index: int,
    episodes: Sequence[int],
    modality: str = "featurized",
    action_repeat: int = 2,
    max_episode_steps: int | None = None,
    seed: int = 0,
    primer=None,
) -> Iterator[tuple[int, float]]:
    """Yields ``(episode, return)``: ``env.set_seed(s)``, ``torch.manual_seed(s)``, ``env.rollout`` per episode."""
    from torchrl.envs.utils import ExplorationType, set_exploration_type
    from torchrl.modules import RandomPolicy

    env = context_env(task, modality, context, action_repeat, max_episode_steps, seed, primer)
    if isinstance(policy, str):
        if policy != RANDOM:
            raise ValueError(f"unknown policy {policy!r}: pass a policy or {RANDOM!r}")
        policy = RandomPolicy(env.action_spec)
    steps = episode_steps(action_repeat, max_episode_steps) + 1  # (+1: the rollout ends on the done step)
    try:
        for episode in episodes:
            s = episode_seed(seed, context_index, episode)
            env.set_seed(s)
            with (
                torch.random.fork_rng(devices=[]),
                torch.no_grad(),
                set_exploration_type(ExplorationType.DETERMINISTIC),
            ):
                torch.manual_seed(s)
                rollout = env.rollout(steps, policy, break_when_any_done=True)
            yield episode, float(rollout["next", "reward"].sum())
    finally:
        env.close()
