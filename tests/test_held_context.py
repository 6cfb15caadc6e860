"""``fd_context="held"`` / ``cross_context="held"``: every L_FD transition / L_cross pair of a segment reads the
segment's first ``ĉ`` (not in the paper)."""

import re

import pytest
import torch

from torchrl_dali.agent import make_agent
from torchrl_dali.testing import random_sequences

K, L = 4, 6  # window, world-model steps


@pytest.fixture(scope="module")
def env():
    from torchrl_dali.envs import make_env

    return make_env("walker-walk")


def _loss(env, fd_context):
    torch.manual_seed(0)
    loss = make_agent("dali-s", env, size="tiny", window=K, fd_context=fd_context).world_model_loss
    return loss.eval()  # no statistics move: two calls see the same normalisation


def _fd(loss, sample):
    return loss(sample)[0]["loss_forward_dynamics"]


def _reloaded(variant, key, drop=True):
    """``agent.<key>`` of a ``test``-preset config read back from its dict, ``drop``: without the key (a config
    saved before the key existed). The saved dict itself holds ``None``."""
    from torchrl_dali.training import TrainConfig, make_config

    data = make_config(variant, "ball_in_cup-catch", preset="test").to_dict()
    assert data["agent"][key] is None
    if drop:
        del data["agent"][key]
    return getattr(TrainConfig.from_dict(data).agent, key)


def test_held_l_fd_is_the_first_context_for_every_transition(env):
    loss = _loss(env, "held")
    sample = random_sequences(3, loss.min_length(L), boundary=1)  # the only episode start is in the history
    H, T = loss.history, sample.shape[-1]
    context = loss.context_embeddings(sample)  # steps H .. T-1, the window ending at ("next", observation)
    next_obs, action = sample["next", "observation"], sample["action"]
    n = T - 1 - H
    manual = loss.context_losses.forward_dynamics.transition_loss(
        next_obs[:, H : T - 1],
        action[:, H + 1 :],
        next_obs[:, H + 1 :],
        context[:, :1].expand(-1, n, -1),
        torch.ones(3, n, dtype=torch.bool),
        update_statistics=False,
    )["loss_forward_dynamics"]
    torch.testing.assert_close(_fd(loss, sample), manual.reshape(1))
    loss.fd_context = "window"
    assert not torch.allclose(_fd(loss, sample), manual.reshape(1))


def test_held_l_fd_stops_at_the_segments_first_done(env):
    """Past a done the held ĉ is another episode's: those transitions must not count."""
    held, window = _loss(env, "held"), _loss(env, "window")
    T = held.min_length(L)
    sample = random_sequences(2, T, boundary=held.history + 3)  # done at step H + 2: transitions H, H + 1 count
    later = sample.clone()
    later["next", "observation"][:, held.history + 3 :] += 5.0
    later["observation"][:, held.history + 4 :] += 5.0
    torch.testing.assert_close(_fd(held, later), _fd(held, sample))
    assert not torch.allclose(_fd(window, later), _fd(window, sample))


def test_held_needs_l_fd_at_every_step(env):
    from torchrl_dali.training import make_config

    message = "fd_context='held' chooses which ĉ L_FD reads; it gives the segment's first ĉ to every L_FD "
    message += "transition, so it needs fd_targets='all' (got 'end')"
    with pytest.raises(ValueError, match=re.escape(message)):
        make_agent("dali-s", env, size="tiny", window=K, fd_context="held", fd_targets="end")
    with pytest.raises(ValueError, match=re.escape(message.replace("fd_", "agent.fd_"))):
        make_config("dali-s", "walker-walk", preset="test", overrides=["agent.fd_context=held", "agent.fd_targets=end"])
    assert make_config("dali-s", "walker-walk", preset="test", overrides=["agent.fd_context=held"]).agent.fd_context
    wm = make_agent("dali-s", env, size="tiny", window=K).world_model_loss
    with pytest.raises(ValueError, match=re.escape("fd_context='held' gives the segment's first ĉ to every L_FD")):
        pieces = dict(context=wm.context, forward_model=wm.forward_model)
        type(wm)(wm.world_model, **pieces, fd_context="held", fd_targets="end")


def test_the_agents_default_is_held_and_a_config_written_before_it_keeps_the_window(env):
    from torchrl_dali.agent import FD_CONTEXT

    assert FD_CONTEXT == "held"
    assert make_agent("dali-s-x", env, size="tiny", window=K).world_model_loss.fd_context == "held"
    # L_FD at the segment end has one transition: its own window (the "held" refusal is for an explicit choice).
    assert make_agent("dali-s", env, size="tiny", window=K, fd_targets="end").world_model_loss.fd_context == "window"
    assert _reloaded("dali-s", "fd_context", drop=False) is None
    # A run written before the default: Eq. 1, what it trained with.
    assert _reloaded("dali-s", "fd_context") == "window"
    assert _reloaded("dreamer-dr", "fd_context") is None  # no context encoder: nothing to keep


def _cross_loss(env, cross_context):
    torch.manual_seed(0)
    extra = dict(cross_targets="all", cross_context=cross_context)
    return make_agent("dali-s-x", env, size="tiny", window=K, **extra).world_model_loss.eval()


def _cross(loss, sample):
    torch.manual_seed(1)  # the same posterior draws in every call
    losses, output = loss(sample)
    return losses["loss_cross_z"] + losses["loss_cross_context"], output


def test_held_l_cross_pairs_the_first_context_with_every_steps_z(env):
    loss = _cross_loss(env, "held")
    sample = random_sequences(3, loss.min_length(L), boundary=1)
    H, T = loss.history, sample.shape[-1]
    total, output = _cross(loss, sample)
    context = loss.context_embeddings(sample)[:, :1].expand(-1, T - 1 - H, -1)
    latent = output["next", "state"][:, : T - 1 - H]
    manual = loss.context_losses.cross_modal.pair_loss(context, latent)
    torch.testing.assert_close(total, (manual["loss_cross_z"] + manual["loss_cross_context"]).reshape(1))
    loss.cross_context = "window"
    assert not torch.allclose(_cross(loss, sample)[0], total)


def test_held_l_cross_stops_at_the_segments_first_done(env):
    """``z`` of the episode's last observation counts; the steps after it belong to another episode."""
    held, window = _cross_loss(env, "held"), _cross_loss(env, "window")
    sample = random_sequences(2, held.min_length(L), boundary=held.history + 3)  # done at step H + 2
    later = sample.clone()
    later["next", "observation"][:, held.history + 3 :] += 5.0
    later["observation"][:, held.history + 4 :] += 5.0
    torch.testing.assert_close(_cross(held, later)[0], _cross(held, sample)[0])
    assert not torch.allclose(_cross(window, later)[0], _cross(window, sample)[0])
    earlier = sample.clone()
    earlier["next", "observation"][:, held.history + 2] += 5.0  # the episode's last observation: its z counts
    assert not torch.allclose(_cross(held, earlier)[0], _cross(held, sample)[0])


def test_held_l_cross_needs_l_cross_at_every_step_and_its_own_posterior(env):
    from torchrl_dali.training import make_config

    message = "cross_context='held' chooses which ĉ L_cross reads; it gives the segment's first ĉ to every step's "
    message += "z, so it needs cross_targets='all' (got 'end')"
    with pytest.raises(ValueError, match=re.escape(message)):
        make_agent("dali-s-x", env, size="tiny", window=K, cross_context="held", cross_targets="end")
    assert (
        make_agent("dali-s-x", env, size="tiny", window=K, cross_context="held").world_model_loss.cross_targets == "all"
    )
    overrides = ["agent.cross_context=held", "agent.cross_targets=end"]
    with pytest.raises(ValueError, match=re.escape("needs agent.cross_targets='all' (got 'end')")):
        make_config("dali-s-x", "walker-walk", preset="test", overrides=overrides)
    with pytest.raises(
        ValueError,
        match=re.escape(
            "agent.cross_context='held' chooses which ĉ L_cross reads; variant 'dali-s' has lambda_cross=0.0"
        ),
    ):
        make_config("dali-s", "walker-walk", preset="test", overrides=["agent.cross_context=held"])
    overrides = ["agent.cross_context=held", "agent.cross_targets=all"]
    assert make_config("dali-s-x", "walker-walk", preset="test", overrides=overrides).agent.cross_context == "held"
    wm = _cross_loss(env, "window")
    pieces = dict(context=wm.context, forward_model=wm.forward_model, cross_maps=wm.cross_maps, lambda_cross=1.0)
    with pytest.raises(ValueError, match=re.escape("needs cross_targets='all' (got 'end')")):
        type(wm)(wm.world_model, **pieces, cross_context="held", cross_targets="end")
    with pytest.raises(ValueError, match=re.escape("needs posterior_context_gradient=False: z_t is the posterior")):
        type(wm)(wm.world_model, **pieces, cross_context="held", posterior_context_gradient=True)


def test_the_chi_default_is_held_at_every_step_and_a_config_written_before_it_keeps_eq_2(env):
    from torchrl_dali.agent import CROSS_CONTEXT

    assert CROSS_CONTEXT == "held"
    loss = make_agent("dali-s-x", env, size="tiny", window=K).world_model_loss
    assert (loss.cross_context, loss.cross_targets, loss.steps.cross_targets) == ("held", "all", "all")
    for eq_2 in (dict(cross_targets="end"), dict(posterior_context_gradient=True)):  # an explicit choice of Eq. 2
        loss = make_agent("dali-s-x", env, size="tiny", window=K, **eq_2).world_model_loss
        assert (loss.cross_context, loss.cross_targets) == ("window", "end")
    assert _reloaded("dali-s-x", "cross_context", drop=False) is None
    assert _reloaded("dali-s-x", "cross_context") == "window"  # written before the default: Eq. 2, what it trained with
    assert _reloaded("dali-s", "cross_context") is None  # no L_cross: nothing to keep
