"""The former episode loops (one env per context, one episode at a time, a batch-1 policy), kept as references.

No evaluation or analysis runs them: :func:`~torchrl_dali.envs.episodes.run_batched_episodes`
(returns) and :func:`~torchrl_dali.envs.episodes.run_batched_trajectories` (per-step
entries, for the probe and the counterfactuals) are the one episode runner. They live beside the tests as the
oracles of ``tests/test_batched_episodes.py`` and ``tests/test_agent_rollouts_batched.py`` (the
batched runner with one env and ``min_rows=1`` must give their rows and tensors exactly) and as
the baselines ``benchmarks/bench_evaluation.py`` and ``benchmarks/bench_agent_rollouts.py`` time
the batched runner against (both put tests/ on ``sys.path`` to import this file);
:func:`reference_random_episodes`, the former ``collect_random_episodes`` loop, is the oracle of the
runner's one-stream seeding (``tests/test_episode_runner.py``).

>>> dict(reference_episodes("random", task="walker-walk", context={}, context_index=0, episodes=[0],
...                         max_episode_steps=5)).keys()
dict_keys([0])
"""

from __future__ import annotations

from collections.abc import Iterator, Mapping, Sequence

import torch

from torchrl_dali.envs import ContextSet, make_env
from torchrl_dali.envs.episodes import RANDOM, episode_seed, episode_steps

__all__ = ["reference_episodes", "reference_rollouts", "reference_random_episodes"]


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
    from torchrl.modules import RandomPolicy

    env = context_env(task, modality, context, action_repeat, max_episode_steps, seed, primer)
    if isinstance(policy, str):
        if policy != RANDOM:
            raise ValueError(f"unknown policy {policy!r}: pass a policy or {RANDOM!r}")
        policy = RandomPolicy(env.action_spec)
    steps = episode_steps(action_repeat, max_episode_steps) + 1  # (+1: the rollout ends on the done step)
    try:
        for episode in episodes:
            rollout = _seeded_rollout(env, policy, episode_seed(seed, context_index, episode), steps)
            yield episode, float(rollout["next", "reward"].sum())
    finally:
        env.close()


def reference_rollouts(run, contexts, *, episodes: int = 1, max_episode_steps: int | None = None, seed: int = 0):
    """The former ``collect_agent_rollouts`` loop: ``{name: [E, T, ...]}`` of a run's acting policy.

    Keys ``belief``, ``is_init``, ``observation``, ``returns`` (``[E]``), and ``context`` / ``tokens``
    where the policy has them (``ĉ_t``; the newest window token).
    """
    policy, config = run.agent.policy, run.config
    out: dict[str, list] = {"belief": [], "is_init": [], "observation": [], "returns": [], "context": [], "tokens": []}
    steps = episode_steps(config.action_repeat, max_episode_steps) + 1
    for index, context in enumerate(contexts):
        env = context_env(
            config.task, config.modality, context, config.action_repeat, max_episode_steps, seed, run.agent.primer()
        )
        try:
            for episode in range(episodes):
                td = _seeded_rollout(env, policy, episode_seed(seed, index, episode), steps)
                out["belief"].append(td["belief"])
                out["is_init"].append(td["is_init"])
                out["observation"].append(td[policy.obs_key])
                out["returns"].append(td["next", "reward"].sum())
                if policy.context is not None:
                    out["context"].append(td[policy.context_key])
                if policy.inferred:
                    out["tokens"].append(td["next", policy.window_key][:, -1])
        finally:
            env.close()
    return {name: torch.stack(values) for name, values in out.items() if values}


def reference_random_episodes(task, contexts, *, episodes_per_context=1, max_steps=500, seed=0, action_repeat=2):
    """The former ``collect_random_episodes`` loop: one env seeded once, ``env.rollout`` per episode, one generator."""
    from tensordict import TensorDict

    env = make_env(task, contexts=contexts, seed=seed, order="sequential", action_repeat=action_repeat)
    spec = env.action_spec
    low, high = spec.space.low, spec.space.high
    generator = torch.Generator().manual_seed(seed)

    def policy(td):
        td["action"] = low + (high - low) * torch.rand(low.shape, generator=generator)
        return td

    episodes = []
    for _ in range(len(contexts) * episodes_per_context):
        td = env.rollout(max_steps, policy=policy, break_when_any_done=False)
        value = torch.cat([td["context", name] for name in contexts.names], dim=-1)
        episodes.append(
            TensorDict(
                {
                    "observation": td["observation"],
                    "action": td["action"],
                    "is_init": td["is_init"],
                    ("next", "observation"): td["next", "observation"],
                    "context_value": value,
                },
                batch_size=td.batch_size,
            )
        )
    env.close()
    return torch.stack(episodes)


def _seeded_rollout(env, policy, seed: int, steps: int):
    """One deterministic episode: ``env.set_seed(seed)``, ``torch.manual_seed(seed)``, ``env.rollout``."""
    from torchrl.envs.utils import ExplorationType, set_exploration_type

    env.set_seed(seed)
    with torch.random.fork_rng(devices=[]), torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
        torch.manual_seed(seed)
        return env.rollout(steps, policy, break_when_any_done=True, auto_cast_to_device=True)


def context_env(task, modality, context, action_repeat, max_episode_steps, seed, primer=None):
    """A ``make_env`` env of one context (seeded; with the recurrent policy's ``primer`` appended)."""
    env = make_env(
        task,
        modality=modality,
        contexts=ContextSet(task, [context]),
        seed=seed,
        action_repeat=action_repeat,
        max_episode_steps=max_episode_steps,
    )
    if primer is not None:
        env.append_transform(primer)
    return env
