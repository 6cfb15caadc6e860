"""The functional maths and the TorchRL losses of context learning."""

import pytest
import torch
from tensordict import TensorDict

from torchrl_dali.data.windows import context_tokens, sliding_windows
from torchrl_dali.modules.context_encoder import ContextEncoder
from torchrl_dali.modules.cross_modal import CrossModalMaps
from torchrl_dali.modules.forward_model import ForwardModel
from torchrl_dali.objectives.context_losses import CrossModalLoss, ForwardDynamicsLoss
from torchrl_dali.objectives.functional import cross_modal_loss, forward_dynamics_loss, standardize_context

OBS, ACT, CTX = 4, 2, 8


def _sequences(B=3, T=12, seed=0):
    g = torch.Generator().manual_seed(seed)
    is_init = torch.zeros(B, T, 1, dtype=torch.bool)
    is_init[:, 0] = True
    is_init[1, 6] = True
    return TensorDict(
        {
            "observation": torch.randn(B, T, OBS, generator=g),
            "action": torch.randn(B, T, ACT, generator=g),
            "is_init": is_init,
            ("next", "observation"): torch.randn(B, T, OBS, generator=g),
        },
        batch_size=[B, T],
    )


def _fd_loss(window=5):
    torch.manual_seed(0)
    enc = ContextEncoder(token_dim=OBS + ACT, context_dim=CTX, hidden=16)
    fm = ForwardModel(OBS, ACT, CTX, hidden=16)
    return ForwardDynamicsLoss(enc, fm, window=window)


# --- functional -----------------------------------------------------------------


def test_forward_dynamics_loss_values_and_target_detached():
    pred = torch.tensor([[0.0, 0.0], [1.0, 1.0]], requires_grad=True)
    target = torch.tensor([[1.0, 2.0], [1.0, 3.0]], requires_grad=True)
    loss = forward_dynamics_loss(pred, target)
    assert loss.item() == pytest.approx((1 + 4 + 0 + 4) / 2)  # squared L2 over features, mean over batch
    assert forward_dynamics_loss(pred, target, feature_reduction="mean").item() == pytest.approx(9 / 4)
    assert forward_dynamics_loss(pred, target, torch.tensor([True, False])).item() == pytest.approx(5.0)
    loss.backward()
    assert target.grad is None
    assert pred.grad.abs().sum() > 0
    with pytest.raises(ValueError, match="feature_reduction 'max'"):
        forward_dynamics_loss(pred, target, feature_reduction="max")


def test_cross_modal_loss_values():
    torch.manual_seed(0)
    maps = CrossModalMaps(context_dim=3, latent_dim=6)
    c, z = torch.randn(4, 3), torch.randn(4, 6)
    loss_z, loss_c = cross_modal_loss(c, z, maps)
    expected_z = (z - c @ maps.w_z.weight.T).pow(2).sum(-1).mean()
    expected_c = (c - z @ maps.w_c.weight.T).pow(2).sum(-1).mean()
    torch.testing.assert_close(loss_z, expected_z)
    torch.testing.assert_close(loss_c, expected_c)


def _scale_gradient(context_norm: str) -> float:
    """d/ds of L_cross's ĉ-term at ĉ = s · c, s = 1: the pull on ĉ's overall scale."""
    torch.manual_seed(0)
    maps = CrossModalMaps(context_dim=4, latent_dim=6)
    c, z = torch.randn(32, 4), torch.randn(32, 6)
    scale = torch.ones((), requires_grad=True)
    _, loss_c = cross_modal_loss(scale * c, z, maps, context_norm=context_norm)
    (gradient,) = torch.autograd.grad(loss_c, scale)
    return float(gradient)


def test_eq2_pulls_the_context_scale_and_batch_standardisation_removes_the_pull():
    # Eq. 2 as written: ||ĉ - W_ĉ z||² with W_ĉ z fixed grows with ĉ's scale beyond its fit.
    assert abs(_scale_gradient("none")) > 1.0
    assert abs(_scale_gradient("batch")) < 1e-4


def test_standardize_context_is_masked_and_unit_scaled():
    c = torch.tensor([[1.0, 2.0], [3.0, 6.0], [100.0, -100.0]])
    out = standardize_context(c, mask=torch.tensor([True, True, False]))
    torch.testing.assert_close(out[:2], torch.tensor([[-1.0, -1.0], [1.0, 1.0]]), atol=1e-5, rtol=0)
    with pytest.raises(ValueError, match=r"unknown context_norm 'layer'; allowed values are \['none', 'batch'\]"):
        cross_modal_loss(c, torch.zeros(3, 2), CrossModalMaps(2, 2), context_norm="layer")


def test_cross_modal_loss_module_weights_the_context_term():
    torch.manual_seed(0)
    maps = CrossModalMaps(context_dim=3, latent_dim=6)
    td = TensorDict({"context_embedding": torch.randn(4, 3), "state": torch.randn(4, 6)}, [4])
    plain = CrossModalLoss(maps)(td)
    weighted = CrossModalLoss(maps, lambda_cross=2.0, context_weight=0.1)(td)
    torch.testing.assert_close(weighted["loss_cross_context"], 0.2 * plain["loss_cross_context"])
    torch.testing.assert_close(weighted["loss_cross_z"], 2.0 * plain["loss_cross_z"])
    with pytest.raises(ValueError, match=r"context_weight must be >= 0, got -1"):
        CrossModalLoss(maps, context_weight=-1)


def test_cross_modal_gradients_stop_at_z():
    torch.manual_seed(0)
    maps = CrossModalMaps(context_dim=8, latent_dim=32)
    c = torch.randn(5, 7, 8, requires_grad=True)
    z = torch.randn(5, 7, 32, requires_grad=True)
    for term in cross_modal_loss(c, z, maps):  # each term alone
        maps.zero_grad()
        c.grad = z.grad = None
        term.backward()
        assert z.grad is None or torch.count_nonzero(z.grad) == 0
        assert c.grad.abs().sum() > 0
    loss_z, loss_c = cross_modal_loss(c, z, maps)
    maps.zero_grad()
    (loss_z + loss_c).backward()
    assert z.grad is None or torch.count_nonzero(z.grad) == 0
    assert maps.w_z.weight.grad.abs().sum() > 0
    assert maps.w_c.weight.grad.abs().sum() > 0
    # detach_latent=False (a z that is a function of ĉ alone): z keeps its graph, the values stay.
    z.grad = None
    kept = cross_modal_loss(c, z, maps, detach_latent=False)
    for term, value in zip(kept, (loss_z, loss_c), strict=True):
        torch.testing.assert_close(term, value)
    sum(kept).backward()
    assert z.grad.abs().sum() > 0


# --- ForwardDynamicsLoss --------------------------------------------------------


def test_forward_dynamics_loss_module_matches_manual_computation():
    loss = _fd_loss()
    td = _sequences()
    out = loss(td)
    enc, fm = loss.context_encoder, loss.forward_model
    windows = sliding_windows(context_tokens(td["observation"], td["action"], td["is_init"]), td["is_init"], 5)
    c = enc(windows)
    torch.testing.assert_close(td["context_embedding"], c)
    delta = td["next", "observation"] - td["observation"]
    target = (delta - delta.reshape(-1, OBS).mean(0)) / delta.reshape(-1, OBS).std(0, unbiased=False)
    expected = (target - fm(td["observation"], td["action"], c)).pow(2).sum(-1).mean()
    torch.testing.assert_close(out["loss_forward_dynamics"], expected, rtol=1e-4, atol=1e-5)
    # training mode: the first batch set the encoder's token and the forward model's input statistics
    tokens = context_tokens(td["observation"], td["action"], td["is_init"]).reshape(-1, OBS + ACT)
    torch.testing.assert_close(enc.token_norm.mean, tokens.mean(0))
    torch.testing.assert_close(fm.obs_norm.mean, td["observation"].reshape(-1, OBS).mean(0))
    assert set(out.keys()) == {"loss_forward_dynamics", "forward_dynamics_mse_raw", "context_std"}
    assert not out["forward_dynamics_mse_raw"].requires_grad and not out["context_std"].requires_grad


def test_forward_dynamics_gradients_reach_phi_but_not_the_inputs():
    loss = _fd_loss()
    td = _sequences()
    td["observation"].requires_grad_(True)
    td["next", "observation"].requires_grad_(True)
    loss(td)["loss_forward_dynamics"].backward()
    for name, p in loss.named_parameters():
        assert p.grad is not None and p.grad.abs().sum() > 0, name
    assert td["observation"].grad is None and td["next", "observation"].grad is None


def test_forward_dynamics_context_respects_episode_boundary():
    loss = _fd_loss(window=8)
    td = _sequences()
    loss.eval()
    loss(td)
    base = td["context_embedding"].detach().clone()
    td2 = _sequences()
    td2["observation"][1, 5] += 3.0  # last step before the episode start at t = 6
    loss(td2)
    changed = td2["context_embedding"].detach()
    assert torch.equal(changed[1, 6:], base[1, 6:])
    assert (changed[1, 5] - base[1, 5]).abs().max() > 1e-5
    assert torch.equal(changed[0], base[0])


def test_forward_dynamics_statistics_move_only_in_training_mode():
    loss = _fd_loss()
    loss.eval()
    loss(_sequences())
    norms = (loss.forward_model.delta_norm, loss.forward_model.obs_norm, loss.context_encoder.token_norm)
    assert [n.num_updates.item() for n in norms] == [0, 0, 0]
    assert torch.equal(loss.forward_model.delta_mean, torch.zeros(OBS))
    loss.train()
    loss(_sequences())
    assert [n.num_updates.item() for n in norms] == [1, 1, 1]
    assert loss.forward_model.delta_mean.abs().sum() > 0


def test_forward_dynamics_set_keys_nested():
    loss = _fd_loss()
    td = _sequences()
    nested = TensorDict(
        {
            ("wm", "embed"): td["observation"],
            ("agent", "act"): td["action"],
            ("collector", "is_init"): td["is_init"],
            ("next", "wm", "embed"): td["next", "observation"],
        },
        batch_size=td.batch_size,
    )
    loss.set_keys(
        observation=("wm", "embed"),
        action=("agent", "act"),
        is_init=("collector", "is_init"),
        context_embedding=("ctx", "c_hat"),
    )
    assert loss.next_observation_key == ("next", "wm", "embed")  # derived from the observation key
    loss.eval()
    out_nested = loss(nested)
    assert ("ctx", "c_hat") in nested.keys(True) and "context_embedding" not in nested.keys()
    loss.set_keys(observation=None, action=None, is_init=None, context_embedding=None)
    out_default = loss(td)
    torch.testing.assert_close(out_nested["loss_forward_dynamics"], out_default["loss_forward_dynamics"])
    torch.testing.assert_close(nested["ctx", "c_hat"], td["context_embedding"])
    # an explicit next-observation key wins over the derived one
    loss.set_keys(next_observation=("elsewhere", "obs"))
    td["elsewhere", "obs"] = td["observation"] + 1.0
    assert loss.next_observation_key == ("elsewhere", "obs")
    loss(td)
    with pytest.raises(ValueError, match="not an accepted tensordict key"):
        loss.set_keys(pixels="x")


def test_forward_dynamics_missing_key_error_names_key_and_loss():
    loss = _fd_loss()
    td = _sequences()
    del td["next", "observation"]
    with pytest.raises(KeyError) as err:
        loss(td)
    assert err.value.args[0].startswith("ForwardDynamicsLoss: key ('next', 'observation') ('next_observation'")
    loss.set_keys(action="act")
    with pytest.raises(KeyError) as err:
        loss(_sequences())
    assert err.value.args[0].startswith("ForwardDynamicsLoss: key 'act' ('action' in set_keys) is missing")


def test_forward_dynamics_bad_arguments():
    enc = ContextEncoder(token_dim=OBS + ACT, hidden=16, max_window=32)
    fm = ForwardModel(OBS, ACT, hidden=16)
    with pytest.raises(ValueError, match="window=64 exceeds the context encoder's max_window=32"):
        ForwardDynamicsLoss(enc, fm, window=64)
    with pytest.raises(ValueError, match=r"needs a \[\*B, T\] tensordict"):
        ForwardDynamicsLoss(enc, fm, window=4)(TensorDict({}, batch_size=[]))


# --- CrossModalLoss -------------------------------------------------------------


def test_cross_modal_loss_module_and_gradient_to_encoder():
    fd = _fd_loss()
    torch.manual_seed(1)
    maps = CrossModalMaps(context_dim=CTX, latent_dim=16)
    cross = CrossModalLoss(maps)
    td = _sequences()
    fd(td)
    state = torch.randn(3, 12, 16, requires_grad=True)
    td["state"] = state
    out = cross(td)
    expected = cross_modal_loss(td["context_embedding"], td["state"], maps)
    torch.testing.assert_close(out["loss_cross_z"], expected[0])
    torch.testing.assert_close(out["loss_cross_context"], expected[1])
    (out["loss_cross_z"] + out["loss_cross_context"]).backward()
    assert state.grad is None
    # the context embedding written by ForwardDynamicsLoss keeps its graph: L_cross trains g_φ too
    assert fd.context_encoder.input.weight.grad.abs().sum() > 0
    assert fd.forward_model.net[0].weight.grad is None
    half = CrossModalLoss(maps, lambda_cross=0.5)(td)
    torch.testing.assert_close(half["loss_cross_z"], 0.5 * out["loss_cross_z"].detach())


def test_cross_modal_set_keys_and_missing_key():
    cross = CrossModalLoss(CrossModalMaps(context_dim=CTX, latent_dim=16))
    td = TensorDict({("a", "c"): torch.randn(2, CTX), ("next", "state"): torch.randn(2, 16)}, [2])
    with pytest.raises(KeyError) as err:
        cross(td)
    assert err.value.args[0].startswith("CrossModalLoss: key 'context_embedding' ")
    cross.set_keys(context_embedding=("a", "c"), state=("next", "state"))
    out = cross(td)
    assert out["loss_cross_z"] > 0 and out["loss_cross_context"] > 0
    del td["next", "state"]
    with pytest.raises(KeyError) as err:
        cross(td)
    assert err.value.args[0].startswith("CrossModalLoss: key ('next', 'state') ('state' in set_keys)")


# --- the losses the agent runs ---------------------------------------------------


def test_transition_loss_masks_the_loss_and_the_statistics():
    """``transition_loss`` (what DALIWorldModelLoss and the probe call): masked rows count nowhere."""
    loss = _fd_loss()
    g = torch.Generator().manual_seed(3)
    obs, act, nxt = (
        torch.randn(2, 5, OBS, generator=g),
        torch.randn(2, 5, ACT, generator=g),
        torch.randn(2, 5, OBS, generator=g),
    )
    context = torch.randn(2, 5, CTX, generator=g, requires_grad=True)
    mask = torch.ones(2, 5, dtype=torch.bool)
    mask[1, 3:] = False
    garbage = nxt.clone()
    garbage[1, 3:] = 1e6  # a transition across an episode boundary
    out = loss.transition_loss(obs, act, garbage, context, mask, update_statistics=True)
    fm = loss.forward_model
    delta = (nxt - obs)[mask]
    torch.testing.assert_close(fm.delta_mean, delta.mean(0))  # the first update sets the statistics
    expected = (fm.standardize_delta(delta) - fm(obs[mask], act[mask], context[mask])).pow(2).sum(-1).mean()
    torch.testing.assert_close(out["loss_forward_dynamics"], expected)
    raw = ((fm(obs, act, context) - fm.standardize_delta(nxt - obs)) * fm.delta_std).pow(2).sum(-1)
    torch.testing.assert_close(out["forward_dynamics_mse_raw"], raw[mask].mean())
    out["loss_forward_dynamics"].backward()
    assert context.grad[1, 3:].abs().sum() == 0 and context.grad[mask].abs().sum() > 0
    loss.eval()  # default: statistics move in training mode only
    loss.transition_loss(obs, act, nxt, context.detach())
    assert fm.delta_norm.num_updates.item() == 1


def test_pair_loss_keeps_the_latents_graph_only_when_asked():
    torch.manual_seed(0)
    loss = CrossModalLoss(CrossModalMaps(context_dim=3, latent_dim=6), lambda_cross=2.0, context_weight=0.5)
    c = torch.randn(4, 3, requires_grad=True)
    z = torch.randn(4, 6, requires_grad=True)
    out = loss.pair_loss(c, z)
    loss_z, loss_c = cross_modal_loss(c, z, loss.maps)
    torch.testing.assert_close(out["loss_cross_z"], 2.0 * loss_z)
    torch.testing.assert_close(out["loss_cross_context"], 2.0 * 0.5 * loss_c)
    assert list(out.keys()) == ["loss_cross_z", "loss_cross_context"]
    sum(out.values()).backward()
    assert z.grad is None and c.grad.abs().sum() > 0  # z detached: θ gets nothing
    sum(loss.pair_loss(c, z, detach_latent=False).values()).backward()
    assert z.grad.abs().sum() > 0


def test_the_agent_computes_its_context_losses_with_these_modules():
    """DALIWorldModelLoss's L_FD and L_cross are ForwardDynamicsLoss / CrossModalLoss on the agent's modules,
    and the agent's checkpoint keys do not change (the losses stay out of the module tree)."""
    from torchrl_dali.agent import make_agent
    from torchrl_dali.envs import make_env
    from torchrl_dali.testing import random_sequences

    torch.manual_seed(0)
    agent = make_agent("dali-s-x", make_env("walker-walk"), size="tiny", window=4, cross_context_weight=0.3)
    wm_loss = agent.world_model_loss
    fd, cross = wm_loss.context_losses
    # By name: --import-mode=importlib may load the module twice (its doctests), two classes of each name.
    assert (type(fd).__name__, type(cross).__name__) == ("ForwardDynamicsLoss", "CrossModalLoss")
    assert fd.forward_model is agent.forward_model and fd.context_encoder is agent.context.encoder
    assert cross.maps is agent.cross_maps and cross.context_weight == 0.3 and cross.lambda_cross == 1.0
    assert not any(key.startswith(("context_losses", "_context_losses")) for key in wm_loss.state_dict())
    calls = []
    for module, name in ((fd, "transition_loss"), (cross, "pair_loss")):
        original = getattr(module, name)
        setattr(module, name, lambda *a, _f=original, _n=name, **k: calls.append(_n) or _f(*a, **k))
    losses, _ = wm_loss(random_sequences(2, agent.sample_length(6), boundary=4))
    assert calls == ["transition_loss", "pair_loss"]
    assert {"loss_forward_dynamics", "loss_cross_z", "loss_cross_context"} <= set(losses.keys())
