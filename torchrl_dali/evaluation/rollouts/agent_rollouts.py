"""What a trained agent computes along evaluation episodes: ``ĉ_t``, ``h_t``, tokens and observations per step.

:meth:`AgentRollouts.reencode` recomputes ``ĉ_t`` from the stored tokens with any window ``K' <= K``; ``K' = K``
gives back the policy's own ``ĉ_t``.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import torch
from torch import Tensor

from torchrl_dali.envs import ContextSet
from torchrl_dali.envs.contexts import normalize_context

__all__ = ["AgentRollouts", "collect_agent_rollouts"]


@dataclass
class AgentRollouts:
    """Per-step tensors of ``E`` episodes of ``T`` steps (episode ``e`` ran ``contexts[e]``).

    Attributes:
        task, variant: what ran.
        contexts: ``[E, F]`` raw ground-truth contexts; regime: ``E`` labels; context_index: ``E`` indices.
        context_embedding: ``[E, T, d]`` ``ĉ_t`` (``None``: no context, Dreamer-DR).
        belief: ``[E, T, deter]`` ``h_t``; is_init: ``[E, T, 1]``; returns: ``[E]``.
        tokens: ``[E, T, token_dim]`` the newest window token (``None`` unless DALI).
        observation, action: ``[E, T, *obs]``, ``[E, T, a]`` (``None`` if not kept).
        encoder, window: the context encoder (for :meth:`reencode`) and its trained ``K``.
    """

    task: str
    variant: str
    contexts: Tensor
    regime: list[str]
    context_index: list[int]
    context_embedding: Tensor | None
    belief: Tensor
    tokens: Tensor | None
    is_init: Tensor
    observation: Tensor | None
    returns: Tensor
    encoder: object = None
    window: int | None = None
    action: Tensor | None = None

    @property
    def num_episodes(self) -> int:
        return self.belief.shape[0]

    @property
    def num_steps(self) -> int:
        return self.belief.shape[1]

    @torch.no_grad()
    def reencode(self, window: int) -> Tensor:
        """``ĉ_t`` ``[E, T, d]`` from the stored tokens with a ``window``-token history (``K' <= K``)."""
        from torchrl_dali.data.windows import sliding_windows

        if self.encoder is None or self.tokens is None:
            raise ValueError(f"variant {self.variant!r} infers no context: there are no tokens to re-encode")
        if not isinstance(window, int) or not 1 <= window <= self.window:
            raise ValueError(f"window must be an integer in [1, {self.window}] (the trained K), got {window!r}")
        windows = sliding_windows(self.tokens, self.is_init, window)
        return self.encoder(windows)

    def flat(self, values: Tensor) -> Tensor:
        """``[E, T, D]`` -> ``[E * T, D]``."""
        return values.reshape(-1, values.shape[-1])

    def row_labels(self) -> dict[str, object]:
        """Per-row (``E * T``) ``contexts``, ``episode``, ``step`` and ``regime`` for the probe."""
        e, t = self.num_episodes, self.num_steps
        return {
            "contexts": self.contexts.repeat_interleave(t, 0),
            "episode": torch.arange(e).repeat_interleave(t),
            "step": torch.arange(t).repeat(e),
            "regime": [r for r in self.regime for _ in range(t)],
        }

    def normalized_contexts(self) -> Tensor:
        return normalize_context(self.task, self.contexts.double())


@torch.no_grad()
def collect_agent_rollouts(
    run,
    contexts: ContextSet,
    *,
    episodes: int = 1,
    max_episode_steps: int | str | None = "run",
    seed: int = 0,
    keep_observations: bool = True,
    context_indices: Sequence[int] | None = None,
    num_envs: int | None = None,
    min_rows: int | None = None,
) -> AgentRollouts:
    """Runs a trained agent's acting policy through the evaluation's batched runner
    (:func:`~torchrl_dali.envs.episodes.run_batched_trajectories`: its seeds and numerics) and keeps what it
    computes.

    Args:
        run: a :class:`~torchrl_dali.evaluation.rollouts.runs.LoadedRun`.
        contexts: the contexts (each run ``episodes`` times).
        episodes: episodes per context.
        max_episode_steps: ``"run"`` (the run's training setting), ``None`` (full episodes) or a number.
        seed: the evaluation seed (episodes are seeded as in ``evaluate_runs``).
        keep_observations: keep ``o_t`` and ``a_t`` (needed for counterfactual start states; large for pixels).
        context_indices: the contexts' indices for seeding (default: positions in ``contexts``).
        num_envs, min_rows: envs stepped together and the fewest rows a policy call acts on (default: the
            evaluation's; ``1, 1`` replays a one-env ``env.rollout`` loop exactly).

    Examples:
        >>> import torch
        >>> from torchrl_dali.envs import ContextSet
        >>> from torchrl_dali.evaluation import load_run
        >>> from torchrl_dali.evaluation.rollouts.agent_rollouts import collect_agent_rollouts
        >>> from torchrl_dali.testing import trained_run
        >>> contexts = ContextSet("ball_in_cup-catch", [{"gravity": 4.9}, {"gravity": 14.7}])
        >>> rollouts = collect_agent_rollouts(load_run(trained_run()), contexts, episodes=2, max_episode_steps=20)
        >>> rollouts.context_index, rollouts.observation.shape
        ([0, 0, 1, 1], torch.Size([4, 20, 8]))
        >>> bool(torch.allclose(rollouts.reencode(4), rollouts.context_embedding, atol=1e-5))  # ĉ from the tokens
        True
    """
    from torchrl_dali.envs.episodes import DEFAULT_NUM_ENVS, MIN_ROWS, EpisodeJob, run_batched_trajectories

    if isinstance(episodes, bool) or not isinstance(episodes, int) or episodes < 1:
        raise ValueError(f"episodes must be a positive integer, got {episodes!r}")
    config, agent = run.config, run.agent
    task = config.task
    if max_episode_steps == "run":
        max_episode_steps = config.max_episode_steps
    policy = agent.policy
    indices = list(context_indices) if context_indices is not None else list(range(len(contexts)))
    if len(indices) != len(contexts):
        raise ValueError(f"context_indices has {len(indices)} entries for {len(contexts)} contexts")
    has_context = policy.context is not None
    keys = {"belief": "belief", "is_init": "is_init"}
    if has_context:
        keys["context"] = policy.context_key
    if policy.inferred:  # the newest token of the step's window (not the whole window: K times the memory)
        window_key = ("next", policy.window_key)
        keys["tokens"] = lambda td: td.get(window_key)[:, -1]
    if keep_observations:
        keys["observation"], keys["action"] = policy.obs_key, "action"
    pairs = zip(indices, contexts, strict=True)
    jobs = [EpisodeJob(index, dict(context), e) for index, context in pairs for e in range(episodes)]
    order = {(job.context_index, job.episode): k for k, job in enumerate(jobs)}
    found: list = [None] * len(jobs)
    env = dict(
        task=task, modality=config.modality, action_repeat=config.action_repeat, max_episode_steps=max_episode_steps
    )
    batching = dict(
        seed=seed, primer=agent.primer(), num_envs=num_envs or DEFAULT_NUM_ENVS, min_rows=min_rows or MIN_ROWS
    )
    for job, value, steps in run_batched_trajectories(policy, jobs, keys, **env, **batching):
        found[order[job.context_index, job.episode]] = (value, steps)
    lengths = {steps.batch_size[0] for _, steps in found}
    if len(lengths) > 1:
        raise ValueError(f"episodes of different lengths {sorted(lengths)}: cannot stack them")
    stacked = {name: torch.stack([steps.get(name) for _, steps in found]) for name in keys}
    context_module = policy.context if policy.inferred else None
    regimes = contexts.regimes
    return AgentRollouts(
        task=task,
        variant=config.variant,
        contexts=torch.tensor([[job.context[n] for n in contexts.names] for job in jobs], dtype=torch.float64),
        regime=[regimes[k // episodes] for k in range(len(jobs))],
        context_index=[job.context_index for job in jobs],
        context_embedding=stacked.get("context"),
        belief=stacked["belief"],
        tokens=stacked.get("tokens"),
        is_init=stacked["is_init"],
        observation=stacked.get("observation"),
        returns=torch.tensor([value for value, _ in found], dtype=torch.float32),
        encoder=context_module.encoder if context_module is not None else None,
        window=context_module.window if context_module is not None else None,
        action=stacked.get("action"),
    )
