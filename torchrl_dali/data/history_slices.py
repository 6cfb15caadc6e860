"""Replay slices that start anywhere in an episode, with zero-padded window history before them.

A sample ``[B, H + L]`` holds ``L`` world-model steps drawn as TorchRL's ``SliceSampler(slice_len=L)``
draws them (step 0 included) and the ``H`` steps (``K - 1``) their context windows look back on, taken
from the same stored trajectory run; steps before its start are padding (``("collector", "mask")``
``False``), zeroed by :func:`pad_history` as the policy's windows are (Algorithms 1-4 pad with zeros).
docs/training.md, "Replay slices and the window history".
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
        **kwargs: :class:`~torchrl.data.SliceSampler` keywords; ``slice_len`` counts the world-model steps
            after the history; defaults ``output_layout="batch_time"`` and ``init_key=None`` (the stored
            episode starts).

    The buffer's ``batch_size`` counts slice steps (``B * slice_len``); a sample is ``[B, history + slice_len]``.
    Use it in a :class:`HistoryReplayBuffer` (which zeroes the padded steps).

    Raises:
        ValueError: a negative ``history``, ``num_slices`` (not ``slice_len``), ``strict_length=False`` or ``span``.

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
    """Zeroes the padded steps of a ``[B, T]`` sample (``("collector", "mask")`` ``False``) in place, and sets
    ``is_init`` at the first real step after them; the entries under ``skip`` (the sampler's metadata) are kept.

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
    """A :class:`~torchrl.data.TensorDictReplayBuffer` whose samples go through :func:`pad_history`
    (here, after :meth:`sample`: TorchRL writes the sampler's mask after the buffer's transforms).

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from torchrl.data import LazyTensorStorage
        >>> from torchrl_dali.data import HistoryReplayBuffer, HistorySliceSampler
        >>> rb = HistoryReplayBuffer(
        ...     storage=LazyTensorStorage(100),
        ...     sampler=HistorySliceSampler(slice_len=3, history=2, end_key=("next", "done"), traj_key=None),
        ...     batch_size=4 * 3)  # 4 slices of 3 world-model steps
        >>> steps = torch.arange(10.0).unsqueeze(-1)  # one 10-step episode
        >>> _ = rb.extend(TensorDict({"observation": steps + 1, "is_init": steps.eq(0),
        ...     "next": {"done": steps.eq(9)}}, [10]))
        >>> _ = torch.manual_seed(5)
        >>> sample = rb.sample()
        >>> sample.shape  # 2 steps of history + 3
        torch.Size([4, 5])
        >>> sample["observation"][..., 0]  # observation k + 1 at episode step k; zeros before the episode start
        tensor([[ 6.,  7.,  8.,  9., 10.],
                [ 0.,  0.,  1.,  2.,  3.],
                [ 0.,  1.,  2.,  3.,  4.],
                [ 4.,  5.,  6.,  7.,  8.]])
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
