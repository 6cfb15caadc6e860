"""Replay slices that start anywhere in an episode (zero-padded window history), and the L_cross target choice."""

import copy

import pytest
import torch
from tensordict import TensorDict

from torchrl_dali.agent import make_agent
from torchrl_dali.data.history_slices import MASK_KEY, pad_history
from torchrl_dali.envs import make_env
from torchrl_dali.objectives.functional import cross_modal_loss
from torchrl_dali.training.replay import make_replay_buffer

EPISODE, EPISODES, L, H = 12, 3, 4, 3


def _episodes(interleaved: bool) -> TensorDict:
    """``EPISODES`` episodes of ``EPISODE`` steps; observation ``100 * episode + step + 1`` (never 0)."""
    step = torch.arange(EPISODE)
    parts = []
    for e in range(EPISODES):
        obs = (100 * e + step + 1).float().unsqueeze(-1)
        parts.append(
            TensorDict(
                {
                    "observation": obs,
                    "action": torch.ones(EPISODE, 1),
                    "is_init": (step == 0).unsqueeze(-1),
                    "episode": torch.full((EPISODE,), e),
                    "step_count": step.unsqueeze(-1),
                    "next": {"observation": obs + 1, "done": (step == EPISODE - 1).unsqueeze(-1)},
                },
                [EPISODE],
            )
        )
    if interleaved:  # stored in chunks of 4 steps, episode by episode in turn (as several envs store them)
        return torch.cat([p[i : i + 4] for i in range(0, EPISODE, 4) for p in parts])
    return torch.cat(parts)


@pytest.mark.parametrize(("interleaved", "storage"), [(False, "memory"), (True, "memory"), (False, "memmap")])
def test_slices_start_anywhere_with_the_history_zero_padded_before_the_episode_start(interleaved, storage, tmp_path):
    data = _episodes(interleaved)
    samples = {}
    for history in (0, H):
        rb = make_replay_buffer(
            sample_length=history + L,
            history=history,
            batch_size=64,
            capacity=100,
            interleaved=interleaved,
            storage=storage,
            scratch_dir=tmp_path / str(history),
        )
        rb.extend(data)
        torch.manual_seed(0)
        samples[history] = [rb.sample() for _ in range(20)]
        assert torch.equal(rb.storage[: len(rb)]["observation"], data["observation"])  # padding wrote a copy
    starts = []
    for plain, padded in zip(samples[0], samples[H]):
        assert padded.shape == (64, H + L)
        # Without and with history the world-model steps are the very same draws: one distribution for all variants.
        assert torch.equal(plain["index"], padded["index"][:, H:])
        assert torch.equal(plain["observation"], padded["observation"][:, H:])
        obs = padded["observation"].squeeze(-1)
        position = (obs[:, H] - 1) % 100  # the episode step of the first world-model step
        starts.append(position)
        # History: the H steps before it in the same episode, zeros (mask False, is_init unset) before its start.
        offset = torch.arange(-H, 0)
        real = position[:, None] + offset >= 0
        assert torch.equal(padded[MASK_KEY][:, :H], real) and padded[MASK_KEY][:, H:].all()
        assert torch.equal(obs[:, :H], torch.where(real, obs[:, H : H + 1] + offset, 0))
        assert not padded["is_init"][:, :H][~real].any() and not padded["action"][:, :H][~real].any()
        assert torch.equal(padded["is_init"].squeeze(-1)[:, H], position == 0)
    starts = torch.cat(starts)
    # Every start position of an episode is drawn, the episode's first step included.
    assert set(starts.long().tolist()) == set(range(EPISODE - L + 1))


def test_pad_history_leaves_a_sample_without_padding_unchanged():
    is_init = torch.zeros(2, 3, 1, dtype=torch.bool)
    sample = TensorDict({"observation": torch.randn(2, 3, 1), "is_init": is_init}, [2, 3])
    sample.set(MASK_KEY, torch.ones(2, 3, dtype=torch.bool))
    before = sample.clone()
    assert (pad_history(sample) == before).all()
    sample[MASK_KEY][1, 0] = False
    pad_history(sample)
    assert sample["observation"][1, 0].eq(0).all() and sample["is_init"][1, :, 0].tolist() == [False, True, False]


@pytest.fixture(scope="module")
def env():
    return make_env("walker-walk")


def _sample(T: int, start: int, seed: int = 0) -> TensorDict:
    """Two walker-like sequences ``[2, T]`` of an episode starting at ``start``, padded before it as a buffer pads."""
    g = torch.Generator().manual_seed(seed)
    obs = torch.randn(2, T + 1, 24, generator=g)
    context = {"gravity": torch.full((2, T, 1), 7.0), "actuator_strength": torch.full((2, T, 1), 0.8)}
    sample = TensorDict(
        {
            "observation": obs[:, :-1],
            "action": torch.rand(2, T, 6, generator=g) * 2 - 1,
            "is_init": (torch.arange(T) == start).reshape(1, T, 1).expand(2, T, 1).clone(),
            "context": context,
            "next": {
                "observation": obs[:, 1:],
                "reward": torch.rand(2, T, 1, generator=g),
                "done": torch.zeros(2, T, 1, dtype=torch.bool),
                "terminated": torch.zeros(2, T, 1, dtype=torch.bool),
                "context": {k: v.clone() for k, v in context.items()},
            },
        },
        [2, T],
    )
    sample.set(MASK_KEY, (torch.arange(T) >= start).expand(2, T).clone())
    return pad_history(sample)


def _losses(agent, sample):
    """The world-model losses from the agent's state (a copy: the running statistics move in training mode)."""
    torch.manual_seed(3)
    losses, _ = copy.deepcopy(agent.world_model_loss)(sample.clone())
    return losses


@pytest.mark.parametrize("name", ["dali-s", "dali-s-x"])
def test_the_losses_never_read_the_padded_steps_and_skip_them_in_the_token_statistics(name, env):
    torch.manual_seed(0)
    agent = make_agent(name, env, size="tiny", window=6, horizon=2)
    T = agent.sample_length(8)
    start = agent.history - 2  # the first world-model steps see 2 steps of real history, then padding
    sample = _sample(T, start)
    reference = _losses(agent, sample)
    garbage = sample.clone()
    for key in ("observation", "action", ("next", "observation"), ("next", "reward")):
        garbage[key][:, :start] = torch.randn_like(garbage[key][:, :start])
    same = _losses(agent, garbage)
    for key in reference.keys():
        torch.testing.assert_close(same[key], reference[key], rtol=0, atol=0, msg=key)
    # The mask is what keeps the padded tokens out of the encoder's running statistics.
    unmasked = _losses(agent, garbage.exclude(MASK_KEY))
    assert not torch.equal(unmasked["loss_forward_dynamics"], reference["loss_forward_dynamics"])
    # A sample that touches no episode start: the mask (all True) changes nothing.
    full = _sample(T, 0)
    torch.testing.assert_close(_losses(agent, full), _losses(agent, full.exclude(MASK_KEY)), rtol=0, atol=0)


def test_cross_targets_all_aligns_every_step_with_the_world_model_pass(env, monkeypatch):
    torch.manual_seed(0)
    extra = dict(cross_targets="all", cross_context="window", fd_targets="end")  # Eq. 2's ĉ_t at every step
    agent = make_agent("dali-s-x", env, size="tiny", window=6, horizon=2, **extra)
    loss = agent.world_model_loss
    assert loss.cross_targets == "all" and agent.sample_length(3) == agent.history + 3  # no 2K - 1 minimum
    monkeypatch.setattr(loss, "unroll_segment", None)  # "all" runs no extra unroll
    sample = _sample(agent.sample_length(8), 2)
    torch.manual_seed(3)
    losses, output = loss(sample.clone())
    contexts = loss.context_embeddings(sample)[:, :-1]  # ĉ of steps H .. T-2 (no gradient, same values)
    latent = output["next", "state"][:, :-1]
    loss_z, loss_c = cross_modal_loss(contexts, latent, agent.cross_maps)
    torch.testing.assert_close(losses["loss_cross_z"].reshape(()), loss.lambda_cross * loss_z)
    weight = loss.lambda_cross * loss.cross_context_weight
    torch.testing.assert_close(losses["loss_cross_context"].reshape(()), weight * loss_c)
    monkeypatch.undo()
    # L_FD stays at the segment end: the value of the ("end", "end") loss.
    torch.manual_seed(0)
    default = make_agent("dali-s-x", env, size="tiny", window=6, horizon=2, fd_targets="end", cross_targets="end")
    default.world_model_loss.load_state_dict(loss.state_dict())
    reference = _losses(default, sample)
    torch.testing.assert_close(losses["loss_forward_dynamics"], reference["loss_forward_dynamics"])
    assert not torch.allclose(losses["loss_cross_z"], reference["loss_cross_z"])
    with pytest.raises(ValueError, match=r"unknown cross_targets 'every'; allowed values are None or \['end', 'all'\]"):
        make_agent("dali-s-x", env, size="tiny", window=6, cross_targets="every")


def test_a_full_circular_storage_pads_where_an_episode_start_was_overwritten():
    rb = make_replay_buffer(sample_length=H + L, history=H, batch_size=256, capacity=30)
    rb.extend(_episodes(interleaved=False))  # 36 steps: episode 0's first 6 are overwritten, episode 2 wraps
    torch.manual_seed(0)
    sample = rb.sample()
    obs, real = sample["observation"].squeeze(-1), sample[MASK_KEY]
    episode, step = (obs[:, H] - 1) // 100, (obs[:, H] - 1) % 100
    available = torch.where(episode == 0, step - 6, step)  # stored steps of the episode before the slice
    expected = torch.arange(-H, 0) + available[:, None] >= 0
    assert torch.equal(real[:, :H], expected)
    assert torch.equal(obs[:, :H], torch.where(expected, obs[:, H : H + 1] + torch.arange(-H, 0), 0))
    # The oldest stored step of the overwritten episode is marked as its start (windows begin there).
    first_real = real & ~torch.nn.functional.pad(real, (1, 0), value=True)[:, :-1]
    assert sample["is_init"].squeeze(-1)[first_real].all()
    assert ((episode == 0) & (step < 6 + H)).any() and ((episode == 2) & (step >= 6)).any()


def test_bad_history_settings_are_rejected():
    from torchrl_dali.data.history_slices import HistorySliceSampler

    with pytest.raises(ValueError, match=r"history must be an integer in \[0, sample_length=4\), got 4"):
        make_replay_buffer(sample_length=4, history=4, batch_size=2, capacity=10)
    with pytest.raises(ValueError, match="history must be a non-negative integer, got -1"):
        HistorySliceSampler(slice_len=4, history=-1)
    with pytest.raises(ValueError, match="needs slice_len"):
        HistorySliceSampler(num_slices=4, history=2)
    with pytest.raises(ValueError, match="keep strict_length=True and no span"):
        HistorySliceSampler(slice_len=4, history=2, strict_length=False)
