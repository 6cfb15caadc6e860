"""ContextEncoder, ForwardModel, CrossModalMaps."""

import pytest
import torch
import torch.nn.functional as F

from torchrl_dali.data.windows import context_tokens, sliding_windows
from torchrl_dali.modules.context_encoder import ContextEncoder
from torchrl_dali.modules.cross_modal import CrossModalMaps
from torchrl_dali.modules.forward_model import ForwardModel


def _encoder(token_dim=5, **kw):
    torch.manual_seed(0)
    enc = ContextEncoder(token_dim=token_dim, context_dim=8, hidden=32, **kw)
    # token statistics away from the identity, so the reference checks the normalisation too
    enc.update_statistics(torch.randn(100, token_dim) * 3.0 + 1.0)
    return enc


def _reference(enc, window):
    """The architecture of Appendix C written out with the module's own weights, one window [K, D]."""
    K = window.shape[0]
    pos = torch.stack([enc.position[K - 1 - j] for j in range(K)])  # slot j is K-1-j steps from the end
    window = (window - enc.token_norm.mean) / enc.token_norm.var.sqrt()
    x = window @ enc.input.weight.T + enc.input.bias + pos
    h = F.layer_norm(x, (enc.hidden,), enc.norm_attn.weight, enc.norm_attn.bias)
    q, k, v = (h @ enc.qkv.weight.T + enc.qkv.bias).split(enc.hidden, dim=-1)
    att = torch.softmax(q @ k.T / enc.hidden**0.5, dim=-1) @ v
    y = x + att @ enc.attn_out.weight.T + enc.attn_out.bias
    u = F.layer_norm(y, (enc.hidden,), enc.norm_mlp.weight, enc.norm_mlp.bias)
    l1, l2 = enc.mlp[0], enc.mlp[2]
    m = F.silu(F.silu(u @ l1.weight.T + l1.bias) @ l2.weight.T + l2.bias)
    return (u + m).mean(0) @ enc.output.weight.T + enc.output.bias


@pytest.mark.parametrize("K", [1, 16, 64])
def test_encoder_matches_reference_architecture_for_any_window(K):
    enc = _encoder()
    window = torch.randn(3, K, 5)
    out = enc(window)
    assert out.shape == (3, 8)
    for b in range(3):
        torch.testing.assert_close(out[b], _reference(enc, window[b]), rtol=1e-4, atol=1e-5)


def test_encoder_same_weights_for_k16_and_k64_and_leading_dims():
    enc = _encoder()
    w64 = torch.randn(2, 4, 64, 5)
    w16 = w64[..., -16:, :]
    c64, c16 = enc(w64), enc(w16)
    assert c64.shape == c16.shape == (2, 4, 8)
    # the K=64 window sees 48 older tokens the K=16 one does not
    assert (c64 - c16).abs().max() > 1e-4
    torch.testing.assert_close(enc(w64.reshape(8, 64, 5)).reshape(2, 4, 8), c64, rtol=1e-5, atol=1e-6)


def test_encoder_depends_on_every_slot_and_on_order():
    enc = _encoder()
    window = torch.randn(1, 16, 5)
    base = enc(window)
    for j in (0, 7, 15):  # oldest, middle, newest
        changed = window.clone()
        changed[0, j] += 1.0
        assert (enc(changed) - base).abs().max() > 1e-4, f"slot {j} is ignored"
    swapped = window.clone()
    swapped[0, [0, 15]] = window[0, [15, 0]]
    assert (enc(swapped) - base).abs().max() > 1e-4, "the encoder ignores the order of the tokens"


def test_encoder_ignores_steps_before_the_episode_start():
    enc = _encoder()
    T, K = 30, 16
    obs, act = torch.randn(T, 4), torch.randn(T, 1)
    is_init = torch.zeros(T, 1, dtype=torch.bool)
    is_init[10] = True

    def contexts(o, a):
        return enc(sliding_windows(context_tokens(o, a, is_init), is_init, K))

    base = contexts(obs, act)
    obs2, act2 = obs.clone(), act.clone()
    obs2[9] += 5.0  # last step of the previous episode
    act2[9] += 5.0  # the action a_9 is never part of the new episode's tokens
    changed = contexts(obs2, act2)
    assert torch.equal(changed[10:], base[10:])
    assert (changed[9] - base[9]).abs().max() > 1e-4
    obs3 = obs.clone()
    obs3[12] += 5.0  # inside the new episode: windows ending at 12..27 see it
    changed = contexts(obs3, act)
    assert torch.equal(changed[:12], base[:12])
    assert ((changed[12:28] - base[12:28]).abs().amax(-1) > 1e-5).all()
    assert torch.equal(changed[28:], base[28:])  # K = 16: step 12 has left the window


def test_encoder_all_parameters_get_gradients():
    enc = _encoder()
    enc(torch.randn(4, 16, 5)).pow(2).sum().backward()
    for name, p in enc.named_parameters():
        assert p.grad is not None and p.grad.abs().sum() > 0, name
    assert enc.position.grad[16:].abs().sum() == 0  # rows beyond K are not used


def test_encoder_shape_errors():
    enc = _encoder(max_window=32)
    with pytest.raises(ValueError, match=r"token_dim=5.*last dimension 6"):
        enc(torch.randn(2, 8, 6))
    with pytest.raises(ValueError, match=r"K=33.*max_window=32"):
        enc(torch.randn(2, 33, 5))
    with pytest.raises(ValueError, match="context_dim must be a positive integer"):
        ContextEncoder(token_dim=5, context_dim=0)


def test_forward_model_statistics_and_predict():
    torch.manual_seed(0)
    fm = ForwardModel(obs_dim=3, action_dim=2, context_dim=4, hidden=16, momentum=0.1)
    delta = torch.randn(500, 3) * torch.tensor([0.1, 1.0, 10.0]) + torch.tensor([1.0, 0.0, -2.0])
    fm.update_statistics(delta)  # the first batch sets the statistics
    z = fm.standardize_delta(delta)
    torch.testing.assert_close(z.mean(0), torch.zeros(3), atol=1e-5, rtol=0)
    torch.testing.assert_close(z.std(0, unbiased=False), torch.ones(3), atol=1e-4, rtol=0)
    old_mean = fm.delta_mean.clone()
    fm.update_statistics(delta + 10.0)  # later batches move by `momentum`
    torch.testing.assert_close(fm.delta_mean, old_mean + 1.0, rtol=1e-5, atol=1e-5)
    o, a, c = torch.randn(7, 3), torch.randn(7, 2), torch.randn(7, 4)
    expected = o + fm.delta_mean + fm.delta_norm.var.sqrt() * fm(o, a, c)
    torch.testing.assert_close(fm.predict(o, a, c), expected)
    # the prediction depends on the context
    assert (fm(o, a, c + 1.0) - fm(o, a, c)).abs().max() > 1e-4


def test_forward_model_standardises_its_observation_input():
    torch.manual_seed(0)
    fm = ForwardModel(obs_dim=3, action_dim=1, context_dim=2, hidden=8)
    raw = ForwardModel(obs_dim=3, action_dim=1, context_dim=2, hidden=8, normalize_input=False)
    raw.load_state_dict(fm.state_dict())
    obs = torch.randn(200, 3) * 50.0 + 7.0
    fm.update_statistics(torch.randn(200, 3))  # without the observation: input statistics unchanged
    assert fm.obs_norm.num_updates.item() == 0
    fm.update_statistics(torch.randn(200, 3), observation=obs)
    raw.delta_norm.load_state_dict(fm.delta_norm.state_dict())
    o, a, c = obs[:5], torch.randn(5, 1), torch.randn(5, 2)
    standardised = (o - obs.mean(0)) / obs.std(0, unbiased=False)
    torch.testing.assert_close(fm(o, a, c), raw(standardised, a, c), rtol=1e-4, atol=1e-5)


def test_forward_model_masked_statistics_and_shape_error():
    fm = ForwardModel(obs_dim=2, action_dim=1, context_dim=1, hidden=8)
    delta = torch.tensor([[1.0, 1.0], [3.0, 3.0], [100.0, 100.0]])
    fm.update_statistics(delta, mask=torch.tensor([True, True, False]))
    assert fm.delta_mean.tolist() == [2.0, 2.0]
    with pytest.raises(ValueError, match=r"\(obs_dim, action_dim, context_dim\)=\(2, 1, 1\), got \(2, 1, 3\)"):
        fm(torch.randn(4, 2), torch.randn(4, 1), torch.randn(4, 3))


def test_forward_model_layers_and_widths():
    fm = ForwardModel(obs_dim=8, action_dim=2, context_dim=8)  # paper: 2 x 128 SiLU
    linears = [m for m in fm.net if isinstance(m, torch.nn.Linear)]
    assert [(m.in_features, m.out_features) for m in linears] == [(18, 128), (128, 128), (128, 8)]
    assert sum(isinstance(m, torch.nn.SiLU) for m in fm.net) == 2


def test_cross_modal_maps_are_linear_without_bias():
    torch.manual_seed(0)
    maps = CrossModalMaps(context_dim=8, latent_dim=32 * 32)
    assert maps.w_z.bias is None and maps.w_c.bias is None
    assert maps.w_z.weight.shape == (1024, 8) and maps.w_c.weight.shape == (8, 1024)
    c, z = torch.randn(5, 8), torch.randn(5, 1024)
    torch.testing.assert_close(maps.to_latent(2 * c), 2 * maps.to_latent(c))
    torch.testing.assert_close(maps.to_context(z + z), 2 * maps.to_context(z))
    assert CrossModalMaps(8, 16, bias=True).w_z.bias is not None
    with pytest.raises(ValueError, match="latent_dim=1024, got last dimension 16"):
        maps.to_context(torch.randn(5, 16))
