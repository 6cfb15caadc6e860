"""make_agent, the acting policy and its agreement with the losses (ĉ online == ĉ recomputed)."""

import pytest
import torch
from tensordict import TensorDict
from torchrl.envs import StepCounter

from torchrl_dali.agent import make_agent, make_torchrl_actor_loss
from torchrl_dali.data.windows import push_token
from torchrl_dali.envs import make_env
from torchrl_dali.modules.variants import VARIANTS

K = 8
EPISODE = 14  # short episodes (truncation), so rollouts cross episode boundaries


def _short_env(seed=0, contexts="double"):
    env = make_env("walker-walk", contexts=contexts, seed=seed)
    for transform in env.transform:
        if isinstance(transform, StepCounter):
            transform.max_steps = EPISODE
    return env


def _rollout(agent, steps, seed=0):
    env = agent.prime_env(_short_env(seed))
    torch.manual_seed(seed)
    with torch.no_grad():
        return env.rollout(steps, agent.policy, break_when_any_done=False)


@pytest.fixture(scope="module")
def dali():
    torch.manual_seed(0)
    agent = make_agent("dali-d-x", make_env("walker-walk"), size="tiny", window=K)
    return agent, _rollout(agent, 3 * EPISODE + 5)


def test_rollout_crosses_episodes_and_resets_the_window(dali):
    agent, traj = dali
    starts = traj["is_init"].squeeze(-1).nonzero().squeeze(-1).tolist()
    assert starts == [0, EPISODE, 2 * EPISODE, 3 * EPISODE]
    # The window carried out of an episode's first step holds that step's token only.
    window = traj["next", "context_window"][EPISODE]
    assert window[:-1].abs().sum() == 0 and window[-1].abs().sum() > 0
    assert traj["next", "context_window"][EPISODE - 1][:-1].abs().sum() > 0


def test_policy_context_equals_loss_context(dali):
    """The ĉ the policy computed online is the ĉ the loss recomputes from the stored trajectory."""
    agent, traj = dali
    loss = agent.world_model_loss
    sample = traj.unsqueeze(0)
    recomputed = loss.context_embeddings(sample, start=0)[0]  # entry j: the context of ("next", obs)[j]
    online = traj["context_embedding"]  # entry j: computed by the policy at step j
    done = traj["next", "done"].squeeze(-1)
    same_episode = ~done[:-1]
    torch.testing.assert_close(recomputed[:-1][same_episode], online[1:][same_episode], rtol=1e-5, atol=1e-5)
    # At an episode's last step the context is of the terminal observation, which the policy never sees:
    # it is the policy's last window with the terminal token pushed in.
    for j in done.nonzero().squeeze(-1).tolist():
        token = torch.cat([traj["next", "observation"][j], traj["action"][j]])
        window = push_token(traj["next", "context_window"][j], token, torch.tensor([False]))
        with torch.no_grad():
            torch.testing.assert_close(recomputed[j], agent.context(window), rtol=1e-5, atol=1e-5)


def test_history_makes_a_mid_episode_slice_see_the_same_context(dali):
    agent, traj = dali
    loss = agent.world_model_loss
    assert loss.history == K - 1
    start, L = EPISODE + 3, 6  # a slice starting inside the second episode
    sample = traj[start : start + loss.history + L].unsqueeze(0)
    recomputed = loss.context_embeddings(sample)[0]  # the L world-model steps
    online = traj["context_embedding"][start + loss.history + 1 : start + loss.history + 1 + L]
    valid = ~traj["next", "done"].squeeze(-1)[start + loss.history : start + loss.history + L]
    torch.testing.assert_close(recomputed[valid], online[valid], rtol=1e-5, atol=1e-5)
    # Without the history the first world-model steps would see truncated windows, hence another ĉ.
    truncated = traj[start + loss.history : start + loss.history + L].unsqueeze(0)
    loss.history = 0
    try:
        without = loss.context_embeddings(truncated)[0]
    finally:
        loss.history = K - 1
    assert not torch.allclose(without[0], online[0], atol=1e-4)


def test_ground_truth_context_is_normalised_and_required():
    torch.manual_seed(0)
    agent = make_agent("crssm-d", make_env("walker-walk"), size="tiny")
    traj = _rollout(agent, EPISODE + 4)
    loss = agent.world_model_loss
    recomputed = loss.context_embeddings(traj.unsqueeze(0))[0]
    same = ~traj["next", "done"].squeeze(-1)[:-1]
    torch.testing.assert_close(recomputed[:-1][same], traj["context_embedding"][1:][same])
    gravity = traj["context", "gravity"][0, 0]
    assert torch.isclose(traj["context_embedding"][0, 0], 2 * (gravity - 4.9) / 9.8 - 1)
    broken = traj.unsqueeze(0).exclude(("next", "context", "gravity"))
    with pytest.raises(KeyError, match=r"crssm-d.*gravity|gravity.*crssm-d"):
        loss(broken)


@pytest.mark.torch_compat
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64], ids=["float32", "float64"])
@pytest.mark.parametrize("use_reinforce", [False, True])
def test_dreamer_dr_actor_loss_is_torchrls(dtype, use_reinforce, float64_rms_norm):
    """DALIActorLoss (tensor imagination) gives TorchRL's DreamerV3ActorLoss (DreamerEnv imagination).

    The actor is called on a TensorDict per step and the prior is TorchRL's module, as in TorchRL's loss.
    In float32 the results may differ from TorchRL's by an ulp (another evaluation order, and torch's
    kernels differ between versions and thread counts); the symexp'd rewards (here up to ~3e6) amplify
    that to ~6e-6 relative, so each tensor is compared at ``1e-5`` of its largest entry (measured worst
    8e-7 on torch 2.13 and 2.14); in float64 at 1e-10.
    """
    torch.manual_seed(0)
    agent = make_agent("dreamer-dr", make_env("walker-walk"), size="tiny", use_reinforce=use_reinforce)
    with torch.no_grad():  # non-trivial rewards, continuations and values
        for net in (agent.world_model.nets.reward, agent.critic.module[0].module):
            for p in net.parameters():
                p.normal_(0, 0.3)

    def tolerance(ref):
        if not ref.is_floating_point():
            return {}
        if dtype == torch.float64:
            return {"rtol": 1e-10, "atol": 1e-10}
        return {"rtol": 1e-5, "atol": 1e-5 * float(ref.detach().abs().max())}

    if dtype == torch.float64:
        for module in (agent.world_model, agent.actor, agent.critic, agent.actor_loss):
            module.double()
    reference = make_torchrl_actor_loss(agent).to(dtype)
    start = TensorDict(
        {
            "state": torch.zeros(6, agent.size.state_dim, dtype=dtype),
            "belief": torch.randn(6, agent.size.deter, dtype=dtype),
        },
        [6],
    )
    results = []
    for loss in (reference, agent.actor_loss):
        torch.manual_seed(1)
        losses, imagined = loss(start.clone())
        grads = torch.autograd.grad(losses["loss_actor"], list(agent.actor.parameters()))
        results.append((losses, imagined, grads))
    (l_ref, f_ref, g_ref), (l_ours, f_ours, g_ours) = results
    assert set(f_ref.keys(True, True)) == set(f_ours.keys(True, True))
    assert f_ref["lambda_target"].abs().sum() > 0
    assert f_ref["lambda_target"].dtype == dtype
    for key in f_ref.keys(True, True):
        ref = f_ref[key]
        torch.testing.assert_close(f_ours[key], ref, **tolerance(ref), msg=lambda m, key=key: f"{key}: {m}")
    for key in ["loss_actor", "actor_entropy", "return_scale"]:
        torch.testing.assert_close(l_ours[key], l_ref[key], **tolerance(l_ref[key]))
    for a, b in zip(g_ours, g_ref):
        torch.testing.assert_close(a, b, **tolerance(b))


def test_deep_imagination_holds_the_context_fixed_and_feeds_actor_and_critic(dali):
    agent, _ = dali
    assert "context_embedding" in agent.actor.in_keys and "context_embedding" in agent.critic.in_keys
    start = TensorDict(
        {
            "state": torch.zeros(4, agent.size.state_dim),
            "belief": torch.zeros(4, agent.size.deter),
            "context_embedding": torch.randn(4, 8),
        },
        [4],
    )
    _, imagined = agent.actor_loss(start)
    c = imagined["context_embedding"]
    torch.testing.assert_close(c, start["context_embedding"].unsqueeze(1).expand_as(c))
    torch.testing.assert_close(imagined["next", "context_embedding"], c)
    with pytest.raises(KeyError, match="context_embedding"):
        agent.actor_loss(start.exclude("context_embedding"))
    shallow = make_agent("dali-s", make_env("walker-walk"), size="tiny", window=K)
    assert "context_embedding" not in shallow.actor.in_keys and "context_embedding" not in shallow.critic.in_keys


def test_policy_runs_in_a_collector():
    from torchrl.collectors import Collector

    torch.manual_seed(0)
    agent = make_agent("dali-s", make_env("walker-walk"), size="tiny", window=K)
    collector = Collector(agent.prime_env(_short_env()), agent.policy, frames_per_batch=10, total_frames=20)
    batches = list(collector)
    collector.shutdown()
    assert len(batches) == 2
    data = torch.cat(batches, 0)
    assert data["context_window"].shape == (20, K, 24 + 6)
    assert data["context_embedding"].shape == (20, 8)
    # step_mdp carried the policy's recurrent outputs: the input state of step t is the output of t - 1.
    torch.testing.assert_close(data["previous_action"][1:10], data["action"][:9])


def test_one_update_trains_every_group():
    for name in ("dreamer-dr", "dali-s-x", "crssm-d"):
        torch.manual_seed(0)
        agent = make_agent(name, make_env("walker-walk"), size="tiny", window=K, horizon=3)
        traj = _rollout(agent, 30)
        T = agent.sample_length(12)
        sample = torch.stack([traj[:T], traj[30 - T :]])
        optimizer = agent.optimizer()
        before = {g: [p.detach().clone() for p in ps] for g, ps in agent.param_groups.items()}
        agent.update(sample, optimizer)
        for group, params in agent.param_groups.items():
            if params:
                assert any(not torch.equal(p, q) for p, q in zip(params, before[group])), (name, group)
        assert {g["name"]: g["lr"] for g in optimizer.param_groups}["actor"] == agent.config.lr_actor


def test_make_agent_rejects_bad_input():
    env = make_env("walker-walk")
    with pytest.raises(ValueError, match="allowed variants"):
        make_agent("dali-z", env, size="tiny")
    with pytest.raises(ValueError, match="allowed overrides"):
        make_agent("dali-s", env, size="tiny", learning_rate=1.0)
    with pytest.raises(ValueError, match="allowed presets"):
        make_agent("dali-s", env, size="medium")
    from torchrl.envs import CatTensors, TransformedEnv
    from torchrl.envs.libs.dm_control import DMControlEnv

    plain = TransformedEnv(
        DMControlEnv("walker", "walk"), CatTensors(["orientations", "height", "velocity"], out_key="observation")
    )
    with pytest.raises(ValueError, match="task="):  # no ContextTransform to read the task from
        make_agent("crssm-s", plain, size="tiny")
    assert make_agent("crssm-s", plain, size="tiny", task="walker-walk").context.task == "walker-walk"
    assert set(VARIANTS) == {"dreamer-dr", "crssm-s", "crssm-d", "dali-s", "dali-s-x", "dali-d", "dali-d-x"}


def test_world_model_loss_moves_the_token_statistics_in_training_mode_only():
    torch.manual_seed(0)
    agent = make_agent("dali-s", make_env("walker-walk"), size="tiny", window=K)
    traj = _rollout(agent, 2 * EPISODE)
    sample = traj[: agent.sample_length(8)].unsqueeze(0)
    norm = agent.context.encoder.token_norm
    before = norm.mean.clone()
    agent.world_model_loss.eval()
    agent.world_model_loss(sample)
    torch.testing.assert_close(norm.mean, before, rtol=0, atol=0)
    agent.world_model_loss.train()
    agent.world_model_loss(sample)
    assert not torch.equal(norm.mean, before), "training never updated the encoder's token statistics"


def test_the_context_term_weight_defaults_to_the_encoder_studys_and_the_forward_model_to_128():
    from torchrl_dali.agent import CROSS_CONTEXT_WEIGHT

    env = make_env("walker-walk")
    agent = make_agent("dali-s-x", env, size="tiny", window=K)
    assert agent.world_model_loss.cross_context_weight == CROSS_CONTEXT_WEIGHT == 0.1
    assert agent.world_model_loss.cross_context_norm == "none"  # Eq. 2 reads ĉ as it is
    assert (
        make_agent(
            "dali-s-x", env, size="tiny", window=K, cross_context_weight=1.0
        ).world_model_loss.cross_context_weight
        == 1.0
    )
    # The forward model is the paper's 128 wide in both size presets.
    for size in ("tiny", "small"):
        forward_model = make_agent("dali-s", env, size=size, window=K).forward_model
        assert forward_model.net[0].out_features == 128, size
