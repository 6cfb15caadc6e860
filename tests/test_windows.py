"""Context windows: tokens, sliding windows over stored sequences, the online push."""

import pytest
import torch

from torchrl_dali.data.windows import context_tokens, online_token, push_token, sliding_windows


def _is_init(T, starts, batch=()):
    is_init = torch.zeros(*batch, T, 1, dtype=torch.bool)
    for s in starts:
        is_init[..., s, 0] = True
    return is_init


def _reference_windows(tokens, is_init, K):
    """Loop reference for one sequence [T, D]."""
    T, D = tokens.shape
    out = torch.zeros(T, K, D)
    for t in range(T):
        start = max([s for s in range(t + 1) if is_init[s, 0]], default=0)
        for j in range(K):
            tau = t - K + 1 + j
            if tau >= start:
                out[t, j] = tokens[tau]
    return out


def test_context_tokens_pair_observation_with_previous_action():
    T = 6
    obs = torch.arange(T, dtype=torch.float32)[:, None].repeat(1, 2)
    act = 100 + torch.arange(T, dtype=torch.float32)[:, None]
    is_init = _is_init(T, [3])
    tok = context_tokens(obs, act, is_init)
    assert tok.shape == (T, 3)
    assert torch.equal(tok[:, :2], obs)
    # a_{t-1}; zero at t == 0 (sequence start) and at the episode start t == 3
    assert tok[:, 2].tolist() == [0.0, 100.0, 101.0, 0.0, 103.0, 104.0]


def test_context_tokens_batched_and_shape_errors():
    obs, act = torch.randn(3, 5, 4), torch.randn(3, 5, 2)
    is_init = _is_init(5, [0], batch=(3,))
    assert context_tokens(obs, act, is_init).shape == (3, 5, 6)
    with pytest.raises(ValueError, match=r"is_init must have shape \(3, 5, 1\)"):
        context_tokens(obs, act, is_init.squeeze(-1))
    with pytest.raises(ValueError, match="leading"):
        context_tokens(obs, act[:, :4], is_init)


def test_sliding_windows_contents_at_boundaries():
    T, K = 7, 3
    tokens = torch.arange(1, T + 1, dtype=torch.float32)[:, None]
    is_init = _is_init(T, [0, 4])
    w = sliding_windows(tokens, is_init, K)[..., 0]
    expected = [
        [0, 0, 1],
        [0, 1, 2],
        [1, 2, 3],
        [2, 3, 4],
        [0, 0, 5],  # episode starts at t=4: earlier tokens are gone
        [0, 5, 6],
        [5, 6, 7],
    ]
    assert w.tolist() == expected


def test_sliding_windows_sequence_start_mid_episode_pads_with_zeros():
    tokens = torch.arange(1, 5, dtype=torch.float32)[:, None]
    w, mask = sliding_windows(tokens, _is_init(4, []), 3, return_mask=True)
    assert w[..., 0].tolist() == [[0, 0, 1], [0, 1, 2], [1, 2, 3], [2, 3, 4]]
    assert mask.tolist() == [[False, False, True], [False, True, True], [True] * 3, [True] * 3]


@pytest.mark.parametrize("K", [1, 4, 16])
def test_sliding_windows_match_loop_reference(K):
    torch.manual_seed(0)
    B, T, D = 3, 20, 5
    tokens = torch.randn(B, T, D)
    is_init = torch.rand(B, T, 1) < 0.15
    w = sliding_windows(tokens, is_init, K)
    assert w.shape == (B, T, K, D)
    for b in range(B):
        assert torch.equal(w[b], _reference_windows(tokens[b], is_init[b], K))


def test_sliding_windows_bad_window():
    with pytest.raises(ValueError, match="window must be a positive integer, got 0"):
        sliding_windows(torch.randn(4, 2), _is_init(4, []), 0)


def test_push_token_reproduces_sliding_windows():
    torch.manual_seed(1)
    B, T, K = 4, 40, 8
    obs, act = torch.randn(B, T, 3), torch.randn(B, T, 2)
    is_init = torch.zeros(B, T, 1, dtype=torch.bool)
    is_init[0, 0] = True  # boundary at t = 0
    is_init[1, 5] = True  # boundaries inside the sequence
    is_init[1, 9] = True  # ... closer together than K
    is_init[2, 20] = True
    is_init[2, 21] = True  # a one-step episode
    # row 3: no boundary at all (the sequence starts mid-episode)
    expected = sliding_windows(context_tokens(obs, act, is_init), is_init, K)

    window = torch.zeros(B, K, 5)
    prev_action = torch.full((B, 2), 7.0)  # garbage before the first step: must be ignored
    first = torch.ones(B, 1, dtype=torch.bool)  # acting starts a new window at t = 0
    for t in range(T):
        init_t = is_init[:, t] | first if t == 0 else is_init[:, t]
        token = online_token(obs[:, t], prev_action, init_t)
        window = push_token(window, token, init_t)
        assert torch.equal(window, expected[:, t]), f"mismatch at t={t}"
        prev_action = act[:, t]


def test_push_token_resets_only_flagged_rows():
    window = torch.ones(2, 3, 1)
    out = push_token(window, torch.full((2, 1), 5.0), torch.tensor([[True], [False]]))
    assert out[..., 0].tolist() == [[0, 0, 5], [1, 1, 5]]
    with pytest.raises(ValueError, match="same leading dimensions"):
        push_token(window, torch.ones(3, 1), torch.zeros(3, 1, dtype=torch.bool))
