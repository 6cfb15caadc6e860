"""The window-free context path (window_index + ContextEncoder.encode_sequence) equals the encoder on built windows."""

import pytest
import torch
from torch import nn

from torchrl_dali.data.windows import context_tokens, sliding_windows, window_index
from torchrl_dali.modules.context_encoder import ContextEncoder
from torchrl_dali.modules.context_source import InferredContext

OBS, ACT = 4, 2
D = OBS + ACT
D_WALKER = 24 + 6  # featurized walker tokens (make_env("walker-walk"))

#: name -> (T, episode starts); K is the parameter of each test.
CASES = {
    "mid": (12, [5]),
    "first": (12, [0]),
    "several": (12, [0, 3, 4, 9, 11]),
    "none": (12, []),
}


def _sequences(T, starts, batch=(3,), dtype=torch.float32, seed=0):
    g = torch.Generator().manual_seed(seed)
    obs = (torch.randn(*batch, T, OBS, generator=g) * torch.tensor([1.0, 5.0, 0.2, 3.0]) + 2.0).to(dtype)
    act = torch.randn(*batch, T, ACT, generator=g).to(dtype)
    next_obs = torch.randn(*batch, T, OBS, generator=g).to(dtype)  # any values: the terminal obs differs from o_t+1
    is_init = torch.zeros(*batch, T, 1, dtype=torch.bool)
    for s in starts:
        is_init[..., s, 0] = True
    return obs, act, is_init, next_obs


def _encoder(dtype=torch.float32, hidden=16, seed=0, **kwargs):
    torch.manual_seed(seed)
    enc = ContextEncoder(D, context_dim=3, hidden=hidden, max_window=32, **kwargs).to(dtype)
    enc.update_statistics(torch.randn(200, D, dtype=dtype) * 2 + 1)  # a padding constant input(norm(0)) != input(0)
    return enc


def _reference_next_windows(obs, act, is_init, next_obs, K):
    """The windows ending at each next observation, by the definition (shift the window at t, append the token)."""
    return InferredContext(_encoder(obs.dtype), K).sequence_windows(obs, act, is_init, next_obs)


@pytest.mark.parametrize("case", list(CASES))
@pytest.mark.parametrize("K", [1, 4, 20])  # K = 20 > T
def test_window_index_gathers_exactly_the_built_windows(case, K):
    T, starts = CASES[case]
    obs, act, is_init, next_obs = _sequences(T, starts, batch=(2, 3))
    tokens = context_tokens(obs, act, is_init)
    next_tokens = torch.cat([next_obs, act], -1)
    table = torch.cat([torch.zeros(1, D), tokens.reshape(-1, D)])
    assert torch.equal(table[window_index(is_init, K)], sliding_windows(tokens, is_init, K))
    table = torch.cat([table, next_tokens.reshape(-1, D)])
    expected = _reference_next_windows(obs, act, is_init, next_obs, K)
    assert torch.equal(table[window_index(is_init, K, shifted=True)], expected)
    index = window_index(is_init, K, start=3, stop=7, shifted=True)
    assert index.shape == (2, 3, 4, K)
    assert torch.equal(table[index], expected[..., 3:7, :, :])


def test_window_index_rejects_bad_arguments():
    is_init = torch.zeros(2, 5, 1, dtype=torch.bool)
    with pytest.raises(ValueError, match="window must be a positive integer, got 0"):
        window_index(is_init, 0)
    with pytest.raises(ValueError, match=r"0 <= start < stop <= T=5, got start=3, stop=3"):
        window_index(is_init, 2, start=3, stop=3)
    with pytest.raises(ValueError, match=r"0 <= start < stop <= T=5, got start=0, stop=6"):
        window_index(is_init, 2, stop=6)
    with pytest.raises(ValueError, match="is_init must have shape"):
        window_index(is_init.squeeze(-1).unsqueeze(0), 2)


def _fast_and_reference(enc, obs, act, is_init, next_obs, K, shifted, start=0, stop=None):
    tokens = context_tokens(obs, act, is_init)
    if shifted:
        next_tokens = torch.cat([next_obs, act], -1)
        windows = _reference_next_windows(obs, act, is_init, next_obs, K)
    else:
        next_tokens = None
        windows = sliding_windows(tokens, is_init, K)
    fast = enc.encode_sequence(tokens, is_init, K, next_tokens=next_tokens, start=start, stop=stop)
    return fast, enc(windows[..., start:stop, :, :])


@pytest.mark.parametrize("case", list(CASES))
@pytest.mark.parametrize("K", [1, 4, 20])
@pytest.mark.parametrize("shifted", [False, True])
def test_no_grad_fast_path_equals_the_encoder_on_windows(case, K, shifted):
    T, starts = CASES[case]
    obs, act, is_init, next_obs = _sequences(T, starts)
    enc = _encoder()
    enc.chunk_elements = 5 * K * enc.hidden  # several chunks of 5 windows, the last one partial (3 x 12 = 36 windows)
    with torch.no_grad():
        fast, reference = _fast_and_reference(enc, obs, act, is_init, next_obs, K, shifted)
    assert fast.shape == (3, T, 3)
    torch.testing.assert_close(fast, reference)


@pytest.mark.parametrize("case", list(CASES))
@pytest.mark.parametrize("K", [1, 4, 20])
def test_fast_path_is_tight_in_float64(case, K):
    T, starts = CASES[case]
    obs, act, is_init, next_obs = _sequences(T, starts, dtype=torch.float64)
    enc = _encoder(torch.float64)
    enc.chunk_elements = 7 * K * enc.hidden
    with torch.no_grad():
        fast, reference = _fast_and_reference(enc, obs, act, is_init, next_obs, K, True, start=2)
    torch.testing.assert_close(fast, reference, rtol=1e-12, atol=1e-12)
    fast, reference = _fast_and_reference(enc, obs, act, is_init, next_obs, K, True, start=2)  # grad path
    torch.testing.assert_close(fast, reference, rtol=1e-12, atol=1e-12)


@pytest.mark.parametrize("K", [1, 4, 20])
@pytest.mark.parametrize("shifted", [False, True])
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_grad_path_gives_every_parameter_the_same_gradient(K, shifted, dtype):
    T, starts = CASES["several"]
    obs, act, is_init, next_obs = _sequences(T, starts, dtype=dtype)
    enc = _encoder(dtype)
    weights = torch.randn(3, T - 1, 3, dtype=dtype)  # a loss that weighs every output differently
    grads = []
    for path in range(2):
        enc.zero_grad()
        fast, reference = _fast_and_reference(enc, obs, act, is_init, next_obs, K, shifted, start=1)
        ((fast if path == 0 else reference) * weights).sum().backward()
        grads.append({name: p.grad.clone() for name, p in enc.named_parameters()})
    tol = {} if dtype == torch.float32 else {"rtol": 1e-11, "atol": 1e-12}
    torch.testing.assert_close(fast, reference, **tol)
    assert set(grads[0]) == {name for name, _ in enc.named_parameters()}
    for name in grads[1]:
        torch.testing.assert_close(grads[0][name], grads[1][name], **tol, msg=lambda m, n=name: f"{n}: {m}")
    # The positional rows the windows use get a gradient (a slot at every distance < K).
    assert (grads[0]["position"][:K].abs().sum(-1) > 0).all()


def test_fast_path_without_token_normalisation_and_with_two_leading_dims():
    obs, act, is_init, next_obs = _sequences(9, [2, 6], batch=(2, 2))
    enc = _encoder(normalize_tokens=False)
    with torch.no_grad():
        fast, reference = _fast_and_reference(enc, obs, act, is_init, next_obs, 5, True, start=4, stop=8)
    assert fast.shape == (2, 2, 4, 3)
    torch.testing.assert_close(fast, reference)


def test_encode_sequence_rejects_bad_inputs():
    enc = _encoder()
    tokens, is_init = torch.randn(2, 6, D), torch.zeros(2, 6, 1, dtype=torch.bool)
    with pytest.raises(ValueError, match=r"token_dim=6, got shape \(2, 6, 5\)"):
        enc.encode_sequence(tokens[..., :5], is_init, 3)
    with pytest.raises(ValueError, match=r"next_tokens must have the shape of tokens \(2, 6, 6\), got \(2, 5, 6\)"):
        enc.encode_sequence(tokens, is_init, 3, next_tokens=tokens[:, :5])
    with pytest.raises(ValueError, match="K=33 must be an integer between 1 and max_window=32"):
        enc.encode_sequence(tokens, is_init, 33)


class _WindowsOnly(nn.Module):
    """An encoder that only reads built windows (no encode_sequence)."""

    def __init__(self, encoder):
        super().__init__()
        self.inner = encoder
        self.token_dim, self.context_dim, self.max_window = encoder.token_dim, encoder.context_dim, encoder.max_window

    def forward(self, window):
        return self.inner(window)


def test_inferred_context_sequence_contexts_with_and_without_a_fast_encoder():
    obs, act, is_init, next_obs = _sequences(10, [4])
    enc = _encoder()
    fast = InferredContext(enc, 6)
    plain = InferredContext(_WindowsOnly(enc), 6)
    windows = fast.sequence_windows(obs, act, is_init, next_obs)
    with torch.no_grad():
        reference = enc(windows[..., 3:9, :, :])
        torch.testing.assert_close(fast.sequence_contexts(obs, act, is_init, next_obs, start=3, stop=9), reference)
        assert torch.equal(plain.sequence_contexts(obs, act, is_init, next_obs, start=3, stop=9), reference)


def _reference_sequence_contexts(self, observation, action, is_init, next_observation, *, start=0, stop=None):
    return self.encoder(self.sequence_windows(observation, action, is_init, next_observation)[..., start:stop, :, :])


@pytest.fixture(scope="module")
def env():
    from torchrl_dali.envs import make_env

    return make_env("walker-walk")


@pytest.mark.parametrize(
    "name, overrides",
    [("dali-s", {}), ("dali-s", {"fd_targets": "end"}), ("dali-s-x", {}), ("dali-s-x", {"history": 4})],
)
def test_world_model_loss_same_losses_and_gradients_as_with_built_windows(name, overrides, env, monkeypatch):
    import copy

    from tests.test_gradient_rules import synthetic_sample
    from torchrl_dali.agent import make_agent

    torch.manual_seed(0)
    K = 6
    agent = make_agent(name, env, size="tiny", window=K, **overrides)
    loss = agent.world_model_loss
    T = max(loss.min_length(8), 2 * K - 1)
    sample = synthetic_sample(3, T, boundary=5)
    runs = []
    for path in ("fast", "reference"):
        module = copy.deepcopy(loss)  # same parameters and token statistics before the call (training mode)
        if path == "reference":
            monkeypatch.setattr(InferredContext, "sequence_contexts", _reference_sequence_contexts)
        torch.manual_seed(1)
        losses, output = module(sample)
        total = sum(v.sum() for k, v in losses.items() if k.startswith("loss_"))
        total.backward()
        encoder = module.context.encoder
        runs.append(
            (
                {k: v.detach() for k, v in losses.items()},
                output.get(("next", "context_embedding")),
                {n: p.grad for n, p in [*encoder.named_parameters(), *module.forward_model.named_parameters()]},
                encoder.token_norm.mean.clone(),
            )
        )
    (fast_losses, fast_c, fast_g, fast_mean), (ref_losses, ref_c, ref_g, ref_mean) = runs
    assert int(loss.context.encoder.token_norm.num_updates) == 0  # the copies moved, the original did not
    assert torch.equal(fast_mean, ref_mean)
    torch.testing.assert_close(fast_c, ref_c)
    assert set(fast_losses.keys()) == set(ref_losses.keys())
    for key in ref_losses.keys():
        torch.testing.assert_close(fast_losses[key], ref_losses[key], msg=lambda m, k=key: f"{k}: {m}")
    assert any(g is not None and g.abs().sum() > 0 for g in fast_g.values())
    for n, g in ref_g.items():
        if g is None:
            assert fast_g[n] is None, n
        else:
            torch.testing.assert_close(fast_g[n], g, msg=lambda m, n=n: f"{n}: {m}")


def test_world_model_loss_updates_the_token_statistics_once_before_encoding(env):
    from tests.test_gradient_rules import synthetic_sample
    from torchrl_dali.agent import make_agent

    torch.manual_seed(0)
    K = 6
    agent = make_agent("dali-s", env, size="tiny", window=K)
    loss = agent.world_model_loss
    sample = synthetic_sample(2, loss.min_length(5), boundary=4)
    encoder = loss.context.encoder
    assert int(encoder.token_norm.num_updates) == 0
    _, output = loss(sample)
    assert int(encoder.token_norm.num_updates) == 1
    tokens = context_tokens(sample["observation"], sample["action"], sample["is_init"])
    torch.testing.assert_close(encoder.token_norm.mean, tokens.reshape(-1, D_WALKER).mean(0))  # first update: set
    # ... and the written ĉ is the encoder's on the built windows with those statistics.
    with torch.no_grad():
        windows = loss.context.sequence_windows(
            sample["observation"], sample["action"], sample["is_init"], sample["next", "observation"]
        )
        torch.testing.assert_close(output["next", "context_embedding"], encoder(windows[:, loss.history :]))


def test_forward_dynamics_loss_same_context_and_gradients_as_with_built_windows():
    from tensordict import TensorDict

    from torchrl_dali.modules.forward_model import ForwardModel
    from torchrl_dali.objectives.context_losses import ForwardDynamicsLoss

    obs, act, is_init, next_obs = _sequences(10, [0, 6])
    td = TensorDict(
        {"observation": obs, "action": act, "is_init": is_init, ("next", "observation"): next_obs}, batch_size=[3, 10]
    )
    torch.manual_seed(0)
    fast = ForwardDynamicsLoss(ContextEncoder(D, hidden=16), ForwardModel(OBS, ACT, hidden=16), window=4)
    reference = ForwardDynamicsLoss(_WindowsOnly(fast.context_encoder), fast.forward_model, window=4)
    results = []
    for module in (fast, reference):
        module.eval()  # the statistics stay fixed: both see the same
        module.zero_grad()
        data = td.clone()
        out = module(data)
        out["loss_forward_dynamics"].backward()
        results.append((out.detach(), data["context_embedding"].detach(), [p.grad.clone() for p in fast.parameters()]))
    torch.testing.assert_close(results[0][1], results[1][1])
    torch.testing.assert_close(results[0][0]["loss_forward_dynamics"], results[1][0]["loss_forward_dynamics"])
    for a, b in zip(results[0][2], results[1][2], strict=True):
        torch.testing.assert_close(a, b)
