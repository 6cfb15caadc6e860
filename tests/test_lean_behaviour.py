"""The lean behaviour-learning paths (LeanActor, LeanCritic, the FusedRSSM prior, DALIValueLoss) equal the reference.

The reference is the TensorDict path: the actor module called on a TensorDict per imagined step,
TorchRL's prior module, the critic through ``hold_out_net`` and TorchRL's ``DreamerV3ValueLoss.forward``.
The comparisons run in float64, where the two summation orders agree to ~1e-15 (in float32 the
symexp'd rewards amplify rounding differences); TorchRL's DreamerV3 RMSNorm is patched to keep
float64 (it computes in float32 otherwise).
"""

import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import ProbabilisticTensorDictModule, ProbabilisticTensorDictSequential, TensorDictModule
from torchrl.modules.distributions.continuous import IndependentNormal
from torchrl.objectives import DreamerV3ValueLoss

from torchrl_dali.agent import make_agent
from torchrl_dali.envs import make_env
from torchrl_dali.modules.actor_critic import LeanActor, LeanCritic, make_actor, make_critic

TIGHT = {"rtol": 1e-10, "atol": 1e-10}


def _agent(name: str, **overrides):
    torch.manual_seed(0)
    agent = make_agent(name, make_env("walker-walk"), size="tiny", **overrides)
    with torch.no_grad():  # non-trivial rewards, continuations and values
        for net in (agent.world_model.nets.reward, agent.critic.module[0].module):
            for p in net.parameters():
                p.normal_(0, 0.1)
    for module in (agent.world_model, agent.actor, agent.critic, agent.actor_loss, agent.value_loss):
        module.double()
    return agent


def _start(agent, count: int = 7) -> TensorDict:
    g = torch.Generator().manual_seed(3)
    start = {
        "state": torch.randn(count, agent.size.state_dim, generator=g, dtype=torch.float64),
        "belief": torch.randn(count, agent.size.deter, generator=g, dtype=torch.float64),
    }
    if agent.world_model.context_in_recurrence:
        start["context_embedding"] = torch.randn(count, agent.world_model.context_dim, generator=g, dtype=torch.float64)
    return TensorDict(start, [count])


def _behaviour(agent, start, lean: bool):
    """Actor loss, imagined data, actor gradients, value loss and critic gradients on one path (same seed)."""
    loss = agent.actor_loss
    loss.lean = loss.imagination.lean = agent.value_loss.lean = lean
    saved = {k: v.clone() for k, v in loss.retnorm.state_dict().items()}  # the return scale's EMA: same start
    torch.manual_seed(1)
    losses, imagined = loss(start.clone())
    loss.retnorm.load_state_dict(saved)
    actor_grads = torch.autograd.grad(losses["loss_actor"], list(agent.actor.parameters()))
    value, _ = agent.value_loss(imagined.detach())
    critic = [p for p in agent.value_loss.parameters() if p.requires_grad]
    critic_grads = torch.autograd.grad(value["loss_value"], critic)
    return losses, imagined, actor_grads, value, critic_grads


@pytest.mark.parametrize(
    ("name", "overrides"),
    [("dreamer-dr", {}), ("dali-d-x", {}), ("dali-s-x", {"shallow_input": "recurrence"})],
    ids=["dreamer-dr", "dali-d-x", "dali-s-x-recurrence"],
)
@pytest.mark.parametrize("use_reinforce", [False, True])
def test_lean_behaviour_equals_the_reference_path(name, overrides, use_reinforce, float64_rms_norm):
    agent = _agent(name, use_reinforce=use_reinforce, **overrides)
    start = _start(agent)
    assert LeanActor.supports(agent.actor) and LeanCritic.supports(agent.critic)
    reference = _behaviour(agent, start, lean=False)
    lean = _behaviour(agent, start, lean=True)
    (l_ref, f_ref, ga_ref, v_ref, gc_ref), (l_lean, f_lean, ga_lean, v_lean, gc_lean) = reference, lean
    assert set(f_ref.keys(True, True)) == set(f_lean.keys(True, True))
    assert f_ref["action"].std() > 0.1 and f_ref["lambda_target"].std() > 0
    # The fixed context reaches actor and critic of deep variants only; the recurrence reads it in both.
    assert ("context_embedding" in agent.actor.in_keys) == agent.variant.deep
    if agent.world_model.context_in_recurrence:
        moved = start.clone()
        moved["context_embedding"] = moved["context_embedding"] + 3.0
        loss = agent.actor_loss
        beliefs = []
        for states in (start, moved):
            torch.manual_seed(1)  # the same draws: only the context differs
            beliefs.append(loss.imagine(states)["next", "belief"])
        assert not torch.allclose(*beliefs)
        with pytest.raises(KeyError, match="whose recurrence reads the context imagines with a fixed context"):
            loss.imagine(start.exclude("context_embedding"))
    for key in f_ref.keys(True, True):
        torch.testing.assert_close(f_lean[key], f_ref[key], **TIGHT, msg=lambda m, key=key: f"{key}: {m}")
    for key in ["loss_actor", "actor_entropy", "return_scale", "return_low", "return_high"]:
        torch.testing.assert_close(l_lean[key], l_ref[key], **TIGHT)
    for key in ["loss_value", "value_slow_loss"]:
        torch.testing.assert_close(v_lean[key], v_ref[key], **TIGHT)
    assert v_ref["value_slow_loss"] > 0
    for a, b in zip(ga_lean + gc_lean, ga_ref + gc_ref, strict=True):
        assert b.abs().sum() > 0
        torch.testing.assert_close(a, b, **TIGHT)


def test_lean_actor_draws_the_reference_samples():
    """Same seed, same actions, log-probabilities and entropy as the actor module (float32, exactly)."""
    torch.manual_seed(0)
    actor = make_actor(10, 3, hidden=16, layers=2, context_key="context_embedding")
    inputs = TensorDict(
        {"state": torch.randn(5, 4), "belief": torch.randn(5, 4), "context_embedding": torch.randn(5, 2)}, [5]
    )
    lean = LeanActor(actor)
    torch.manual_seed(2)
    loc, scale = lean.dist_params(inputs["state"], inputs["belief"], inputs["context_embedding"])
    action = lean.sample(loc, scale)
    torch.manual_seed(2)
    reference = actor(inputs.clone())
    for key, value in {"loc": loc, "scale": scale, "action": action}.items():
        torch.testing.assert_close(value, reference[key])
    torch.testing.assert_close(LeanActor.log_prob(action, loc, scale), reference["action_log_prob"])
    dist = actor.get_dist(inputs.clone())
    torch.testing.assert_close(LeanActor.entropy(scale), dist.entropy())


def test_lean_value_loss_equals_torchrls(float64_rms_norm):
    """DALIValueLoss (lean) gives DreamerV3ValueLoss's losses and critic gradients."""
    torch.manual_seed(0)
    critic = make_critic(6, hidden=8, layers=2, num_bins=11).double()
    ours = _value_loss_of(critic)
    with torch.no_grad():  # a slow critic that differs from the critic
        for p in ours.target_value_model_params.values(True, True):
            p.add_(torch.randn_like(p) * 0.3)
    data = TensorDict(
        {
            "state": torch.randn(4, 3, 4, dtype=torch.float64),
            "belief": torch.randn(4, 3, 2, dtype=torch.float64),
            "lambda_target": torch.randn(4, 3, 1, dtype=torch.float64) * 5,
            "discount_weight": torch.rand(4, 3, 1, dtype=torch.float64),
        },
        [4, 3],
    )
    results = []
    for lean in (True, False):
        ours.lean = lean
        losses, _ = ours(data)
        results.append((losses, torch.autograd.grad(losses["loss_value"], list(critic.parameters()))))
    (lean, g_lean), (reference, g_ref) = results
    assert isinstance(ours, DreamerV3ValueLoss) and reference["value_slow_loss"] > 0
    for key in ["loss_value", "value_slow_loss"]:
        torch.testing.assert_close(lean[key], reference[key], **TIGHT)
    for a, b in zip(g_lean, g_ref, strict=True):
        torch.testing.assert_close(a, b, **TIGHT)


def _value_loss_of(critic):
    from torchrl_dali.objectives.behaviour import DALIValueLoss

    return DALIValueLoss(critic, value_loss="two_hot", num_value_bins=11, slow_critic_regularization=1.0).double()


def test_unrecognised_actor_falls_back_to_the_tensordict_path():
    """An actor LeanActor does not reproduce (here: tanh_loc) imagines through the actor module."""
    agent = make_agent("dreamer-dr", make_env("walker-walk"), size="tiny")
    net = agent.actor.module[0]
    other = ProbabilisticTensorDictSequential(
        TensorDictModule(net.module, in_keys=net.in_keys, out_keys=["loc", "scale"]),
        ProbabilisticTensorDictModule(
            in_keys=["loc", "scale"],
            out_keys=["action"],
            distribution_class=IndependentNormal,
            distribution_kwargs={"tanh_loc": True, "upscale": 0.5},
            return_log_prob=True,
            log_prob_key="action_log_prob",
        ),
    )
    assert LeanActor.supports(agent.actor) and not LeanActor.supports(other)
    loss = agent.actor_loss
    loss.actor_model = other
    assert loss.lean and loss.lean_actor() is None
    start = TensorDict({"state": torch.zeros(4, agent.size.state_dim), "belief": torch.randn(4, agent.size.deter)}, [4])
    _, imagined = loss(start)
    expected = other(imagined.select("state", "belief").clone())
    # tanh_loc squashes loc into [-0.5, 0.5]: the actor module's distribution was used, not LeanActor's.
    assert imagined["loc"].abs().max() <= 0.5
    torch.testing.assert_close(imagined["loc"], expected["loc"])
    log_prob = other.get_dist(imagined.select("state", "belief").clone()).log_prob(imagined["action"])
    torch.testing.assert_close(imagined["action_log_prob"], log_prob)
