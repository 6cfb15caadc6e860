"""The replay buffer of sequences: TorchRL's ``TensorDictReplayBuffer`` + ``SliceSampler``.

Only what the losses read is stored (:func:`stored_keys`; the policy's recurrent entries are rebuilt by the
losses), pixels as exact ``uint8`` (:func:`to_storage`). A sample is ``history`` steps of context-window
history (``K - 1`` for DALI, zero-padded before an episode start and ``False`` in ``("collector", "mask")``)
then ``T - history`` world-model steps drawn as TorchRL's ``SliceSampler`` draws them: uniformly over every
start in an episode, never across an episode end
(:class:`~torchrl_dali.data.history_slices.HistorySliceSampler`, ``init_key=None``: only the stored, true
episode starts are ``is_init``). With several envs (``interleaved``) the steps of an episode are not contiguous
in the storage: slices follow the stored ``"episode"`` ids and ``"step_count"`` (``fragmented`` mode). See
docs/training.md, "Replay slices and the window history".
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
    """The entries a replay buffer keeps for the losses of every variant (not the policy's recurrent ones).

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
    keys: list[NestedKey] = [obs_key, "action", "is_init"]
    keys += [("next", key) for key in (obs_key, "reward", "done", "terminated", "truncated")]
    keys += [key for name in context_names for key in (("context", name), ("next", "context", name))]
    return keys + (["episode", "step_count"] if episode_keys else [])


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
