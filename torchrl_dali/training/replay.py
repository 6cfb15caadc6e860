"""The replay buffer of sequences: TorchRL's ``TensorDictReplayBuffer`` + ``SliceSampler``.

- **What is stored**: only what the losses read (:func:`stored_keys`): the observation,
  the action, ``is_init``, the ground-truth context and, under ``"next"``, the next
  observation, reward, ``done`` / ``terminated`` / ``truncated`` and context. The
  policy's recurrent entries (``state``, ``belief``, the K-token ``context_window``)
  are dropped: the world-model loss restarts ``h`` and ``z`` at zero and rebuilds
  every window from the stored observations and actions. Pixels are stored as
  ``uint8`` (exact: the env's frames are ``k / 255``) and turned back into floats on
  sampling.
- **Slices** (:class:`~torchrl_dali.data.history_slices.HistorySliceSampler`, a TorchRL
  ``SliceSampler`` subclass): ``slice_len = T - history`` world-model steps
  (``T = agent.sample_length(L)``, ``history = agent.history``) with ``end_key=("next", "done")``
  and ``strict_length=True``, drawn exactly as TorchRL draws them: uniformly over every
  start of an episode, its first step included, never across an episode end (nor a
  truncation). Before them come the ``history`` steps (``K - 1`` for DALI, 0 otherwise)
  the context windows look back on; those before the episode start are zero-padded and
  ``False`` in ``("collector", "mask")`` (:func:`~torchrl_dali.data.history_slices.pad_history`),
  so the windows of a slice at an episode start are the zero-padded windows the policy
  acts with, and every variant sees the same distribution of world-model steps.
- **Several envs** (``interleaved=True``): a batch of ``N`` envs is stored env by env, so
  the steps of one episode are not contiguous in the storage and ``done`` flags alone
  would glue the end of one env's chunk to the start of another's. The loop then stores
  a run-wide unique ``"episode"`` id and the ``"step_count"`` of every step, and the
  sampler runs in TorchRL's ``fragmented`` mode (``traj_key="episode"``,
  ``step_key="step_count"``): a slice (history included) is consecutive steps of one
  episode of one env, wherever they lie in the storage (its packing is a function of the
  stored ids, so samples do not depend on the write history: a resumed run samples what
  the uninterrupted one does).
- **``init_key=None``**: TorchRL's default (``"is_init"``) marks every slice start as an
  episode start. The models here reset where ``is_init`` is set (the RSSM rollout also
  zeroes the action there) and zero-pad windows before an episode start: a mid-episode
  slice start marked ``is_init`` would cut the action of the first world-model step.
  The loss zeroes ``h`` and ``z`` at the first world-model step itself, and the window
  history lies *inside* the sample, so the stored, true episode starts are exactly what
  the models need.
- **Storage**: ``LazyTensorStorage`` (memory) or ``LazyMemmapStorage`` (files under the
  run directory, for long runs), both with ``output_layout="batch_time"`` samples ``[B, T]``.

>>> import torch
>>> from tensordict import TensorDict
>>> rb = make_replay_buffer(sample_length=4, batch_size=2, capacity=100)  # no history (Dreamer-DR)
>>> episode = TensorDict({"observation": torch.arange(10.0).unsqueeze(-1), "action": torch.zeros(10, 1),
...     "is_init": torch.arange(10).eq(0).unsqueeze(-1),
...     "next": {"observation": torch.arange(1.0, 11.0).unsqueeze(-1), "reward": torch.zeros(10, 1),
...              "done": torch.arange(10).eq(9).unsqueeze(-1), "terminated": torch.zeros(10, 1, dtype=torch.bool),
...              "truncated": torch.arange(10).eq(9).unsqueeze(-1)}}, [10])
>>> _ = rb.extend(torch.cat([episode, episode]))
>>> sample = rb.sample()
>>> sample.shape
torch.Size([2, 4])
>>> bool((sample["observation"].diff(dim=1) == 1).all())  # consecutive steps of one episode
True
>>> rb = make_replay_buffer(sample_length=4, history=2, batch_size=2, capacity=100)  # 2 steps of history
>>> _ = rb.extend(torch.cat([episode, episode]))
>>> sample = rb.sample()
>>> sample.shape, sample["collector", "mask"].shape  # steps before an episode start: zeros, mask False
(torch.Size([2, 4]), torch.Size([2, 4]))
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import torch
from tensordict import TensorDictBase
from tensordict.utils import NestedKey
from torchrl.data import LazyMemmapStorage, LazyTensorStorage, TensorDictReplayBuffer

from torchrl_dali.data.history_slices import HistoryReplayBuffer, HistorySliceSampler

__all__ = ["stored_keys", "make_replay_buffer", "to_storage", "from_storage", "PIXEL_KEYS"]

PIXEL_KEYS = ("pixels", ("next", "pixels"))


def stored_keys(
    obs_key: NestedKey = "observation", context_names: Sequence[str] = (), *, episode_keys: bool = False
) -> list[NestedKey]:
    """The entries a replay buffer keeps for the losses of every variant.

    The policy's recurrent entries (``state``, ``belief``, the ``context_window``) are left out: the losses
    rebuild them from the stored observations and actions.

    Args:
        obs_key: ``"observation"`` (featurized) or ``"pixels"``.
        context_names: the task's context features (:func:`~torchrl_dali.envs.feature_names`), stored for
            cRSSM and the probes.
        episode_keys: also the ``"episode"`` id and ``"step_count"`` that an ``interleaved`` buffer samples by.

    Examples:
        >>> from torchrl_dali.envs import feature_names
        >>> from torchrl_dali.training.replay import stored_keys
        >>> stored_keys("observation", feature_names("walker-walk"))  # doctest: +NORMALIZE_WHITESPACE
        ['observation', 'action', 'is_init', ('next', 'observation'), ('next', 'reward'), ('next', 'done'),
         ('next', 'terminated'), ('next', 'truncated'), ('context', 'gravity'), ('next', 'context', 'gravity'),
         ('context', 'actuator_strength'), ('next', 'context', 'actuator_strength')]
    """
    keys: list[NestedKey] = [
        obs_key,
        "action",
        "is_init",
        ("next", obs_key),
        ("next", "reward"),
        ("next", "done"),
        ("next", "terminated"),
        ("next", "truncated"),
    ]
    for name in context_names:
        keys += [("context", name), ("next", "context", name)]
    if episode_keys:
        keys += ["episode", "step_count"]
    return keys


def to_storage(batch: TensorDictBase, keys: Sequence[NestedKey]) -> TensorDictBase:
    """The stored view of collected steps: ``keys`` only, pixels as ``uint8`` (:func:`from_storage` undoes it).

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from torchrl_dali.training.replay import from_storage, to_storage
        >>> batch = TensorDict({"pixels": torch.full((2, 3, 4, 4), 51 / 255), "action": torch.zeros(2, 1),
        ...                     "belief": torch.zeros(2, 8)}, [2])
        >>> stored = to_storage(batch, ["pixels", "action"])
        >>> sorted(stored.keys()), stored["pixels"].dtype, int(stored["pixels"].max())
        (['action', 'pixels'], torch.uint8, 51)
        >>> torch.equal(from_storage(stored)["pixels"], batch["pixels"])  # exact: frames are k / 255
        True
    """
    data = batch.select(*keys)
    for key in PIXEL_KEYS:
        value = data.get(key, None)
        if value is not None and value.is_floating_point():
            data.set(key, value.mul(255).round_().to(torch.uint8))
    return data


def from_storage(sample: TensorDictBase) -> TensorDictBase:
    """Undoes :func:`to_storage`'s pixel encoding (``uint8 -> float32 / 255``), in place.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from torchrl_dali.training.replay import from_storage
        >>> sample = TensorDict({"pixels": torch.full((1, 3, 2, 2), 255, dtype=torch.uint8)}, [1])
        >>> from_storage(sample)["pixels"].dtype, float(sample["pixels"].max())
        (torch.float32, 1.0)
    """
    for key in PIXEL_KEYS:
        value = sample.get(key, None)
        if value is not None and value.dtype == torch.uint8:
            sample.set(key, value.float().div_(255))
    return sample


def make_replay_buffer(
    *,
    sample_length: int,
    batch_size: int,
    capacity: int,
    storage: str = "memory",
    scratch_dir: str | Path | None = None,
    interleaved: bool = False,
    history: int = 0,
) -> TensorDictReplayBuffer:
    """A sequence replay buffer whose ``sample()`` returns ``[batch_size, sample_length]`` slices.

    Args:
        sample_length: steps per sample (``agent.sample_length(L)``), history included.
        batch_size: slices per sample (``B``).
        capacity: steps the storage holds.
        storage: ``"memory"`` or ``"memmap"`` (then ``scratch_dir`` holds the files).
        scratch_dir: directory of the memory-mapped storage.
        interleaved: episodes are not contiguous in the storage (several envs): slice by the stored
            ``"episode"`` ids and ``"step_count"`` (``SliceSampler(fragmented=True)``) instead of ``done``.
        history: the leading steps of each sample that may lie before the episode start (zero-padded
            there, :class:`~torchrl_dali.data.history_slices.HistorySliceSampler`): ``agent.history``.

    Raises:
        ValueError: unknown storage, ``"memmap"`` without ``scratch_dir``, or a ``history`` that
            leaves no step of the ``sample_length``.

    Examples:
        The buffer of a tiny DALI agent (``K = 8``: 7 steps of window history before ``L = 16``), filled
        with two random 40-step episodes:

        >>> from torchrl_dali import make_agent, make_env
        >>> from torchrl_dali.testing import random_sequences
        >>> from torchrl_dali.training import make_replay_buffer
        >>> agent = make_agent("dali-s", make_env("walker-walk"), size="tiny", window=8)
        >>> rb = make_replay_buffer(sample_length=agent.sample_length(16), history=agent.history, batch_size=4,
        ...                         capacity=10_000)
        >>> _ = rb.extend(random_sequences(1, 80, boundary=40)[0])  # stored steps [80]
        >>> sample = rb.sample()
        >>> sample.shape  # [B, K - 1 + L]
        torch.Size([4, 23])
        >>> losses, _ = agent.world_model_loss(sample)
        >>> float(losses["loss_forward_dynamics"]) > 0
        True
    """
    if not isinstance(history, int) or isinstance(history, bool) or not 0 <= history < sample_length:
        raise ValueError(f"history must be an integer in [0, sample_length={sample_length}), got {history!r}")
    if storage == "memory":
        store = LazyTensorStorage(capacity)
    elif storage == "memmap":
        if scratch_dir is None:
            raise ValueError("storage='memmap' needs a scratch_dir for its files")
        store = LazyMemmapStorage(capacity, scratch_dir=str(scratch_dir), existsok=True)
    else:
        raise ValueError(f"unknown replay storage {storage!r}; allowed values are ['memory', 'memmap']")
    episodes = (
        {"traj_key": "episode", "step_key": "step_count", "fragmented": True}
        if interleaved
        else {"end_key": ("next", "done"), "traj_key": None}
    )
    slice_len = sample_length - history
    sampler = HistorySliceSampler(
        slice_len=slice_len, history=history, **episodes, strict_length=True, init_key=None, output_layout="batch_time"
    )
    return HistoryReplayBuffer(storage=store, sampler=sampler, batch_size=batch_size * slice_len)
