"""The deep RSSM on TorchRL's ``RSSMRolloutV3``: ĉ enters the recurrence at every step, eager and as a scan."""

import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModule
from torchrl.modules import RSSMPosteriorV3, RSSMPriorV3

from torchrl_dali.modules.contextual_rssm import ContextRSSMPriorV3, ContextRSSMRolloutV3, prior_input
from torchrl_dali.modules.world_model import ContextWorldModel

B, T, OBS, ACT, CTX = 3, 6, 5, 2, 3
CTX_KEY = ("next", "context_embedding")


def _sample(wm, seed=0):
    g = torch.Generator().manual_seed(seed)
    is_init = torch.zeros(B, T, 1, dtype=torch.bool)
    is_init[:, 0] = True
    is_init[1, 3] = True  # an episode starts inside row 1
    return TensorDict(
        {
            "state": torch.randn(B, T, wm.size.state_dim, generator=g),  # overwritten: step 0 is a reset
            "belief": torch.randn(B, T, wm.size.deter, generator=g),
            "action": torch.randn(B, T, ACT, generator=g),
            "is_init": is_init,
            "next": {
                "observation": torch.randn(B, T, OBS, generator=g),
                "context_embedding": torch.randn(B, T, CTX, generator=g),
            },
        },
        [B, T],
    )


def _reference(wm, td, uniforms):
    """A plain per-step loop over the networks: reset z, h, a and ĉ at is_init; h_t = f(h, z, a_t, ĉ_t)."""
    prior, posterior = wm.nets.prior, wm.nets.posterior
    embedding = wm.embed(td["next", "observation"])
    state = td["state"][:, 0]
    belief = td["belief"][:, 0]
    out = {"belief": [], "state": [], "prior_logits": [], "posterior_logits": []}
    for t in range(T):
        reset = td["is_init"][:, t]
        state, belief = torch.where(reset, 0, state), torch.where(reset, 0, belief)
        action = torch.where(reset, 0, td["action"][:, t])
        context = torch.where(reset, 0, td["next", "context_embedding"][:, t])
        prior_logits, _, belief = prior(state, belief, prior_input(action, context), _uniform=uniforms[t, 0])
        posterior_logits, state = posterior(belief, embedding[:, t], _uniform=uniforms[t, 1])
        for key, value in zip(out, (belief, state, prior_logits, posterior_logits), strict=True):
            out[key].append(value)
    return {key: torch.stack(values, 1) for key, values in out.items()}


@pytest.fixture(scope="module")
def deep():
    torch.manual_seed(0)
    return ContextWorldModel((OBS,), ACT, size="tiny", integration="deep", context_dim=CTX)


@pytest.mark.parametrize("placement", ["deep", "shallow-recurrence"])
def test_rollout_is_torchrls_and_equals_a_per_step_loop(placement, deep):
    if placement == "deep":
        wm = deep
    else:
        torch.manual_seed(0)
        wm = ContextWorldModel(
            (OBS,), ACT, size="tiny", integration="shallow", context_dim=CTX, shallow_input="recurrence"
        )
    assert isinstance(wm.rollout, ContextRSSMRolloutV3) and wm.rollout._fast_path  # TorchRL's tensor loop
    td = _sample(wm)
    torch.manual_seed(5)
    with torch.no_grad():
        out = wm.latent_model(td.clone())
    torch.manual_seed(5)  # the rollout draws its uniforms first: [T, 2, B, categoricals]
    uniforms = torch.rand(T, 2, B, wm.size.stoch)
    with torch.no_grad():
        expected = _reference(wm, td, uniforms)
    for key, value in expected.items():
        torch.testing.assert_close(out["next", key], value, msg=lambda m, key=key: f"{key}: {m}")


def test_context_enters_the_recurrence_at_every_step_but_the_reset_step(deep):
    td = _sample(deep)

    def beliefs(sample):
        torch.manual_seed(1)
        with torch.no_grad():
            return deep.latent_model(sample.clone())["next", "belief"]

    base = beliefs(td)
    for step in (2, 5):  # a changed ĉ_t changes h_t, and not h before t
        changed = td.clone()
        changed["next", "context_embedding"][:, step] += 1.0
        other = beliefs(changed)
        assert not torch.allclose(other[:, step], base[:, step])
        torch.testing.assert_close(other[:, :step], base[:, :step])
    # At a reset step the recurrence reads neither a nor ĉ (as TorchRL resets the action input).
    changed = td.clone()
    changed["next", "context_embedding"][1, 3] += 1.0
    changed["action"][1, 3] += 1.0
    torch.testing.assert_close(beliefs(changed)[1, 3], base[1, 3])


def test_acting_recurrence_equals_the_rollouts(deep):
    """The acting path's ``update_belief`` (ContextPolicy) gives the rollout's h where no reset intervenes."""
    td = _sample(deep)
    torch.manual_seed(1)
    with torch.no_grad():
        out = deep.latent_model(td.clone())
        t = 2
        belief = deep.update_belief(
            out["next", "state"][:, t - 1], out["next", "belief"][:, t - 1], td["action"][:, t], td[CTX_KEY][:, t]
        )
    torch.testing.assert_close(belief, out["next", "belief"][:, t])


def test_rollout_keeps_the_gradient_rules(deep):
    """θ learns through the recurrence's context projection, ĉ gets no gradient from it."""
    td = _sample(deep)
    context = td[CTX_KEY].clone().requires_grad_(True)
    td[CTX_KEY] = context
    deep.zero_grad()
    out = deep.latent_model(td)
    (out["next", "belief"].sum() + out["next", "prior_logits"].float().sum()).backward()
    assert context.grad is None
    assert deep.nets.prior.rnn.context_projection[0].weight.grad.abs().sum() > 0
    assert deep.nets.prior.rnn.action_projection[0].weight.grad.abs().sum() > 0
    deep.zero_grad()


def test_rollout_refuses_a_prior_without_context():
    prior = TensorDictModule(
        RSSMPriorV3(action_shape=(1,), hidden_dim=8, rnn_hidden_dim=8, num_categoricals=2, num_classes=2, action_dim=1),
        in_keys=["state", "belief", "action"],
        out_keys=[("next", "prior_logits"), ("next", "state"), ("next", "belief")],
    )
    posterior = TensorDictModule(
        RSSMPosteriorV3(hidden_dim=8, num_categoricals=2, num_classes=2, rnn_hidden_dim=8, obs_embed_dim=3),
        in_keys=[("next", "belief"), ("next", "encoded_latents")],
        out_keys=[("next", "posterior_logits"), ("next", "state")],
    )
    with pytest.raises(TypeError, match="needs a ContextRSSMPriorV3 prior"):
        ContextRSSMRolloutV3(prior, posterior, action_key="action")


def test_prior_input_shapes_and_detach():
    prior = ContextRSSMPriorV3(
        context_dim=2, action_dim=1, hidden_dim=8, rnn_hidden_dim=8, num_categoricals=2, num_classes=2, num_blocks=2
    )
    context = torch.randn(3, 2, requires_grad=True)
    step = prior_input(torch.ones(3, 1, dtype=torch.bool), context)  # a one-hot (bool) action becomes float
    assert step.shape == (3, 3) and step.dtype == torch.float32 and not step.requires_grad
    logits, state, belief = prior(torch.zeros(3, 4), torch.zeros(3, 8), step)
    assert (logits.shape, state.shape, belief.shape) == ((3, 2, 2), (3, 4), (3, 8))


def test_rollout_backend_is_checked(deep):
    with pytest.raises(
        ValueError, match=r"unknown rollout_backend 'triton'; allowed values are \['loop', 'scan', 'fused'\]"
    ):
        deep.set_rollout_backend("triton")
    assert deep.rollout_backend == "loop"


@pytest.mark.slow
def test_scan_backend_gives_the_loops_beliefs():
    """``compile_rollout("scan")`` (inductor, fallback_random): the deep posterior rollout of the eager loop."""
    torch.manual_seed(0)
    wm = ContextWorldModel((OBS,), ACT, size="tiny", integration="deep", context_dim=CTX)
    td = _sample(wm)
    torch.manual_seed(2)
    with torch.no_grad():
        eager = wm.latent_model(td.clone())
    wm.set_rollout_backend("scan")
    torch.manual_seed(2)
    with torch.no_grad():
        scan = wm.latent_model(td.clone())
    for key in ("belief", "state", "prior_logits", "posterior_logits"):
        torch.testing.assert_close(scan["next", key], eager["next", key], rtol=1e-5, atol=1e-5)
    wm.set_rollout_backend("loop")
    torch.manual_seed(2)
    with torch.no_grad():
        torch.testing.assert_close(wm.latent_model(td.clone())["next", "belief"], eager["next", "belief"])
