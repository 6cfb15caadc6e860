"""Helpers for tests and benchmarks: synthetic replay samples that need no MuJoCo.

>>> sample = random_sequences(2, 10, boundary=4)
>>> sample.shape, bool(sample["is_init"][:, 4].all()), bool(sample["next", "done"][:, 3].all())
(torch.Size([2, 10]), True, True)
"""

from __future__ import annotations

import torch
from tensordict import TensorDict

__all__ = ["random_sequences"]


def random_sequences(
    batch: int,
    time: int,
    *,
    obs_dim: int = 24,
    action_dim: int = 6,
    boundary: int | None = None,
    context: bool = True,
    seed: int = 0,
) -> TensorDict:
    """Random featurized walker-like sequences ``[batch, time]`` (walker-walk's 24 / 6 dims by default).

    Args:
        boundary: the step at which a new episode starts (``is_init``; the step before it is ``done``);
            ``None``: the middle.
        context: also the ground-truth ``("context", ...)`` entries (gravity 7, actuator strength 0.8).
        seed: the generator seed of the observations, actions and rewards.
    """
    g = torch.Generator().manual_seed(seed)
    boundary = time // 2 if boundary is None else boundary
    obs = torch.randn(batch, time + 1, obs_dim, generator=g)
    is_init = torch.zeros(batch, time, 1, dtype=torch.bool)
    done = torch.zeros(batch, time, 1, dtype=torch.bool)
    is_init[:, boundary], done[:, boundary - 1] = True, True
    data = {
        "observation": obs[:, :-1],
        "action": torch.rand(batch, time, action_dim, generator=g) * 2 - 1,
        "is_init": is_init,
        "next": {
            "observation": obs[:, 1:],
            "reward": torch.rand(batch, time, 1, generator=g),
            "done": done,
            "terminated": torch.zeros(batch, time, 1, dtype=torch.bool),
        },
    }
    if context:
        values = {"gravity": torch.full((batch, time, 1), 7.0), "actuator_strength": torch.full((batch, time, 1), 0.8)}
        data["context"], data["next"]["context"] = values, dict(values)
    return TensorDict(data, [batch, time])
