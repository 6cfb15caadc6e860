"""Context windows of observation-action tokens (training and acting)."""

from torchrl_dali.data.windows import context_tokens, online_token, push_token, sliding_windows, window_index

__all__ = ["context_tokens", "online_token", "push_token", "sliding_windows", "window_index"]
