"""Context windows of observation-action tokens (training and acting), and replay slices with window history."""

from torchrl_dali.data.history_slices import HistoryReplayBuffer, HistorySliceSampler, pad_history
from torchrl_dali.data.windows import context_tokens, online_token, push_token, sliding_windows, window_index

__all__ = [
    "HistoryReplayBuffer",
    "HistorySliceSampler",
    "context_tokens",
    "online_token",
    "pad_history",
    "push_token",
    "sliding_windows",
    "window_index",
]
