"""Replay slices that start anywhere in an episode, with zero-padded window history before them.

DALI's losses read a replay sample ``[B, H + L]``: ``L`` world-model steps and,
before them, the ``H`` steps (``K - 1`` by default) that the context windows of
those steps look back on. A plain :class:`~torchrl.data.SliceSampler` of
``H + L`` steps never starts before an episode's first step, so the first ``H``
steps of every episode would never be world-model targets and the zero-padded
windows the policy acts with at steps ``0 .. K - 2`` would never be trained.
Algorithms 1-4 pad inside the sampled sequence instead ("if t < K: pad with zeros").

- :class:`HistorySliceSampler` samples the ``L``-step slices exactly as
  TorchRL's ``SliceSampler(slice_len=L)`` does (same trajectories, same uniform
  start over every valid position, step 0 included, same random draws: every
  variant sees the same distribution of world-model steps), then prepends the
  ``H`` storage positions before each slice's first step in the same stored
  trajectory run (contiguous storage, or TorchRL's ``fragmented`` index of
  several envs). Positions before the run's first step are padding: they read
  the slice's first step and are flagged ``False`` in TorchRL's
  ``("collector", "mask")``.
- :func:`pad_history` (applied by :class:`HistoryReplayBuffer` to every sample)
  zeroes the padded steps and sets ``is_init`` on the first real step after
  padding. That step is an episode start whenever the episode's first step is
  still stored (then its stored ``is_init`` is already set), so nothing
  changes there; it only marks the oldest remaining step of an episode whose
  beginning was overwritten in a full circular storage. A zero token is
  the context encoder's padding token, so the windows over a padded slice are
  exactly the windows the policy acts with (zeros before ``is_init``), and a
  sample that touches no episode start is returned unchanged.

Samples stay a function of the stored data and the sampler's random state, so a
resumed run samples what the uninterrupted one does.

>>> import torch
>>> from tensordict import TensorDict
>>> from torchrl.data import LazyTensorStorage
>>> rb = HistoryReplayBuffer(
...     storage=LazyTensorStorage(100),
...     sampler=HistorySliceSampler(slice_len=3, history=2, end_key=("next", "done"), traj_key=None),
...     batch_size=4 * 3)
>>> steps = torch.arange(10.0).unsqueeze(-1)
>>> _ = rb.extend(TensorDict({"observation": steps + 1, "is_init": steps.eq(0),
...     "next": {"done": steps.eq(9)}}, [10]))
>>> _ = torch.manual_seed(5)
>>> sample = rb.sample()
>>> sample.shape  # 2 steps of history + 3 slice steps
torch.Size([4, 5])
>>> sample["observation"][..., 0]  # observation k + 1 at episode step k; zeros before the episode start
tensor([[ 6.,  7.,  8.,  9., 10.],
        [ 0.,  0.,  1.,  2.,  3.],
        [ 0.,  1.,  2.,  3.,  4.],
        [ 4.,  5.,  6.,  7.,  8.]])
>>> sample["collector", "mask"][1:3]
tensor([[False, False,  True,  True,  True],
        [False,  True,  True,  True,  True]])
>>> sample["is_init"][..., 0].int()  # the stored episode start only
tensor([[0, 0, 0, 0, 0],
        [0, 0, 1, 0, 0],
        [0, 1, 0, 0, 0],
        [0, 0, 0, 0, 0]], dtype=torch.int32)
"""

from __future__ import annotations

import torch
from tensordict import TensorDictBase
from torchrl.data import SliceSampler, TensorDictReplayBuffer

__all__ = ["HistorySliceSampler", "HistoryReplayBuffer", "pad_history", "MASK_KEY"]

#: TorchRL's key of the real (``True``) vs padded (``False``) steps of a sample.
MASK_KEY = ("collector", "mask")


class HistorySliceSampler(SliceSampler):
    """TorchRL's :class:`~torchrl.data.SliceSampler` of ``slice_len`` steps, plus ``history`` steps before each slice.

    Args:
        history: steps prepended to every slice (``0``: exactly TorchRL's sampler).
        **kwargs: :class:`~torchrl.data.SliceSampler` keywords; ``slice_len`` is the number of
            steps *after* the history (the world-model steps), ``strict_length`` must stay ``True``
            and ``span`` unset. Two defaults differ from TorchRL's: ``output_layout="batch_time"`` and
            ``init_key=None`` (keep the stored episode starts: the models reset wherever ``is_init`` is set).

    The replay buffer's ``batch_size`` counts slice steps only (``B * slice_len``); a sample is
    ``[B, history + slice_len]``, with ``("collector", "mask")`` ``False`` on padded history steps.
    Use it inside a :class:`HistoryReplayBuffer` (which zeroes those steps).

    Raises:
        ValueError: a negative ``history``, ``num_slices`` instead of ``slice_len``,
            ``strict_length=False`` or ``span``.

    Examples:
        >>> from torchrl_dali.data import HistorySliceSampler
        >>> sampler = HistorySliceSampler(slice_len=16, history=15, end_key=("next", "done"), traj_key=None)
        >>> sampler.slice_len, sampler.history  # a sample is [B, 15 + 16]
        (16, 15)
        >>> HistorySliceSampler(slice_len=16, history=-1)
        Traceback (most recent call last):
        ...
        ValueError: history must be a non-negative integer, got -1
    """

    def __init__(self, *, history: int = 0, **kwargs):
        if not isinstance(history, int) or isinstance(history, bool) or history < 0:
            raise ValueError(f"history must be a non-negative integer, got {history!r}")
        if kwargs.get("slice_len") is None:
            raise ValueError("HistorySliceSampler needs slice_len (the steps after the history), not num_slices")
        if not kwargs.get("strict_length", True) or kwargs.get("span"):
            raise ValueError("HistorySliceSampler pads the history itself: keep strict_length=True and no span")
        kwargs.setdefault("output_layout", "batch_time")
        kwargs.setdefault("init_key", None)
        super().__init__(**kwargs)
        self.history = history
        self._slice_starts = None  # (first storage position of each sampled trajectory, storage length)
        self._inverse = (None, None)  # (the fragmented index's packed slots, slot -> packed position)

    def _get_index(self, lengths, start_idx, stop_idx, seq_length, num_slices, storage_length, traj_idx=None, **kw):
        # Contiguous storage: remember where each sampled trajectory starts, to place the slices in it.
        self._slice_starts = (start_idx[traj_idx, 0], storage_length)
        return super()._get_index(lengths, start_idx, stop_idx, seq_length, num_slices, storage_length, traj_idx, **kw)

    def _history_slots(self, first: torch.Tensor, storage) -> tuple[torch.Tensor, torch.Tensor]:
        """Storage slots of the ``history`` steps before each ``first`` slot, and whether each is real."""
        H = self.history
        back = torch.arange(H, 0, -1, device=first.device)  # H .. 1 steps back
        if self.fragmented:
            ordered, run_offsets, _ = self._fragmented_index.runs()
            if self._inverse[0] is not ordered:
                inverse = torch.full((int(ordered.max()) + 1,), -1, dtype=torch.long, device=ordered.device)
                inverse[ordered] = torch.arange(ordered.numel(), device=ordered.device)
                self._inverse = (ordered, inverse)
            packed = self._inverse[1][first]
            run_start = run_offsets[torch.searchsorted(run_offsets, packed, right=True) - 1]
            position = packed - run_start  # steps of the run before the slice
            slots = ordered[(packed[:, None] - back).clamp_min(0)]
        else:
            traj_start, storage_length = self._slice_starts
            position = (first - traj_start) % storage_length
            slots = (first[:, None] - back) % storage_length
        valid = back <= position[:, None]
        return torch.where(valid, slots, first[:, None]), valid

    def _finalize_index(self, *, index, num_slices, seq_length, target_seq_length, mask_flat, storage):
        if self.history:
            if not isinstance(seq_length, int) or target_seq_length is not None or index.shape[-1] != 1:
                raise RuntimeError("HistorySliceSampler supports 1-d storages and fixed-length slices only")
            slices = index.reshape(num_slices, seq_length)
            slots, valid = self._history_slots(slices[:, 0].long(), storage)
            index = torch.cat([slots.to(index.dtype), slices], 1).reshape(-1, 1)
            real = torch.ones_like(slices, dtype=torch.bool)
            mask_flat = torch.cat([valid, real], 1).reshape(-1)
            seq_length = seq_length + self.history
        return super()._finalize_index(
            index=index,
            num_slices=num_slices,
            seq_length=seq_length,
            target_seq_length=target_seq_length,
            mask_flat=mask_flat,
            storage=storage,
        )


def pad_history(sample: TensorDictBase, *, is_init_key="is_init", skip=("index", "collector")) -> TensorDictBase:
    """Zeroes the padded steps of a ``[B, T]`` sample (``("collector", "mask")`` ``False``), in place.

    It also sets ``is_init`` at the first real step after padding. The entries under ``skip``
    (the sampler's metadata) are kept. A sample without a mask, or with no padding, is returned
    unchanged.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> td = TensorDict({"observation": torch.ones(1, 3, 1), "is_init": torch.zeros(1, 3, 1, dtype=torch.bool),
        ...     "collector": {"mask": torch.tensor([[False, True, True]])}}, [1, 3])
        >>> pad_history(td)["observation"][0, :, 0], td["is_init"][0, :, 0]
        (tensor([0., 1., 1.]), tensor([False,  True, False]))
    """
    mask = sample.get(MASK_KEY, None)
    if mask is None or bool(mask.all()):
        return sample
    mask = mask.reshape(sample.shape)
    padded = ~mask
    after_padding = torch.zeros_like(mask)
    after_padding[..., 1:] = mask[..., 1:] & padded[..., :-1]
    where = padded.nonzero(as_tuple=True)  # (row, step) pairs: much faster than a boolean mask on pixels
    skipped = set(skip)
    for key in list(sample.keys(True, True)):
        if (key if isinstance(key, str) else key[0]) in skipped:
            continue
        sample.get(key)[where] = 0  # the sample's own copy of the storage rows: only the padded steps are written
    is_init = sample.get(is_init_key, None)
    if is_init is not None:
        is_init[after_padding] = True
    return sample


class HistoryReplayBuffer(TensorDictReplayBuffer):
    """A :class:`~torchrl.data.TensorDictReplayBuffer` whose samples go through :func:`pad_history`.

    TorchRL writes the sampler's mask into a sample after the buffer's transforms, so the
    padding happens here, right after :meth:`sample`.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from torchrl.data import LazyTensorStorage
        >>> from torchrl_dali.data import HistoryReplayBuffer, HistorySliceSampler
        >>> rb = HistoryReplayBuffer(
        ...     storage=LazyTensorStorage(100),
        ...     sampler=HistorySliceSampler(slice_len=3, history=2, end_key=("next", "done"), traj_key=None),
        ...     batch_size=2 * 3)  # 2 slices of 3 world-model steps
        >>> steps = torch.arange(10.0).unsqueeze(-1)  # one 10-step episode
        >>> _ = rb.extend(TensorDict({"observation": steps + 1, "is_init": steps.eq(0),
        ...     "next": {"done": steps.eq(9)}}, [10]))
        >>> sample = rb.sample()
        >>> sample.shape  # 2 steps of history + 3
        torch.Size([2, 5])
        >>> padded = ~sample["collector", "mask"]  # history steps before the episode start
        >>> bool(sample["observation"][padded].eq(0).all())
        True
    """

    def sample(self, *args, **kwargs):
        result = super().sample(*args, **kwargs)
        data = result[0] if isinstance(result, tuple) else result
        locked = data.is_locked
        if locked:
            data.unlock_()
        pad_history(data)
        if locked:
            data.lock_()
        return result
