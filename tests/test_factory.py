"""make_env: observations, keys, specs, action repeat, batched envs, bad input."""

import functools

import pytest
import torch
from torchrl.envs import ParallelEnv, SerialEnv
from torchrl.envs.libs.dm_control import DMControlEnv
from torchrl.envs.utils import check_env_specs

from torchrl_dali.envs import TASKS, ContextSet, make_env


@pytest.mark.parametrize("task", sorted(TASKS))
def test_featurized_env(task):
    env = make_env(task, contexts="double", seed=0)
    check_env_specs(env)
    domain, name = task.split("-")
    state_specs = DMControlEnv(domain, name).observation_spec.values()
    state_dim = sum(spec.shape[-1] if spec.shape else 1 for spec in state_specs)
    td = env.rollout(20)
    assert td["observation"].shape == (20, state_dim)
    assert td["observation"].dtype == td["next", "reward"].dtype == torch.float32
    assert td["is_init"][0].item() and not td["is_init"][1:].any()
    assert td["next", "step_count"][-1].item() == 20
    torch.testing.assert_close(td["next", "episode_reward"][-1], td["next", "reward"].sum(0))
    # the ground truth is there at every step, constant within the episode, and in the spec
    for name in ("gravity",) + tuple(k for k in ("string_length", "actuator_strength") if k in td["context"].keys()):
        assert (td["context", name] == td["context", name][0]).all()
        assert (td["next", "context", name] == td["context", name][0]).all()
    assert ("context", "gravity") in env.observation_spec.keys(True)


def test_observation_excludes_context_unless_asked():
    contexts = ContextSet("walker-walk", [{"gravity": 3.5, "actuator_strength": 1.25}])
    plain = make_env("walker-walk", contexts=contexts, seed=0).reset()
    with_context = make_env("walker-walk", contexts=contexts, seed=0, observe_context=True).reset()
    assert with_context["observation"].shape[-1] == plain["observation"].shape[-1] + 2
    torch.testing.assert_close(with_context["observation"][:-2], plain["observation"])
    assert with_context["observation"][-2:].tolist() == [3.5, 1.25]
    assert with_context["context", "gravity"].item() == 3.5


def test_contexts_change_between_episodes():
    env = make_env("ball_in_cup-catch", contexts="double", seed=0)
    td = env.rollout(1100, break_when_any_done=False)  # 500 agent steps per episode
    gravity = td["context", "gravity"].squeeze(-1)
    starts = td["is_init"].squeeze(-1).nonzero().squeeze(-1).tolist()
    assert starts == [0, 500, 1000]
    episode_values = [gravity[s].item() for s in starts]
    assert len(set(episode_values)) == 3
    for start, end in zip(starts, starts[1:] + [len(gravity)]):
        assert (gravity[start:end] == gravity[start]).all()


def test_action_repeat_sums_rewards_over_repeated_actions():
    torch.manual_seed(0)
    actions = torch.rand(30, 6) * 2 - 1
    repeat_2 = make_env("walker-walk", seed=3, action_repeat=2)
    repeat_1 = make_env("walker-walk", seed=3, action_repeat=1)
    td2, td1 = repeat_2.reset(), repeat_1.reset()
    torch.testing.assert_close(td2["observation"], td1["observation"])
    for action in actions:
        td2 = repeat_2.step(td2.set("action", action))
        reward = 0.0
        for _ in range(2):
            td1 = repeat_1.step(td1.set("action", action))
            reward += td1["next", "reward"]
            td1 = td1["next"].exclude("reward")
        torch.testing.assert_close(td2["next", "reward"], reward, rtol=1e-5, atol=1e-6)
        td2 = td2["next"].exclude("reward")
    torch.testing.assert_close(td2["observation"], td1["observation"], rtol=1e-5, atol=1e-5)


def test_episode_length_follows_action_repeat():
    for repeat, length in ((2, 500), (4, 250)):
        td = make_env("ball_in_cup-catch", seed=0, action_repeat=repeat).rollout(2000)
        assert td.shape[0] == length and td["next", "truncated"][-1].item()


def test_max_episode_steps_truncates_episodes():
    td = make_env("ball_in_cup-catch", seed=0, max_episode_steps=30).rollout(100, break_when_any_done=False)
    assert td["next", "truncated"].reshape(-1).nonzero().reshape(-1).tolist() == [29, 59, 89]


def test_serial_env_workers_draw_their_own_contexts():
    env = SerialEnv(2, functools.partial(make_env, "walker-walk", contexts="double"))
    env.set_seed(0)
    check_env_specs(env)
    td = env.reset()
    assert td["context", "gravity"][0] != td["context", "gravity"][1]


@pytest.mark.slow
def test_parallel_env_workers_draw_their_own_contexts():
    make = functools.partial(make_env, "ball_in_cup-catch", contexts="double")
    env = ParallelEnv(2, make)
    try:
        env.set_seed(7)
        first = env.reset()["context"].clone()
        check_env_specs(env)
        env.set_seed(7)
        again = env.reset()["context"]
        assert (first == again).all(), "the same seed gave other contexts"
        assert first["gravity"][0] != first["gravity"][1], "both workers drew the same context"
        # the workers match a serial env seeded the same way
        serial = SerialEnv(2, make)
        serial.set_seed(7)
        assert (serial.reset()["context"] == first).all()
    finally:
        env.close()


@pytest.mark.slow
@pytest.mark.parametrize("task", ["ball_in_cup-catch", "quadruped-walk"])
def test_pixel_env(task):
    env = make_env(task, modality="pixels", seed=0)
    check_env_specs(env)
    td = env.rollout(3)
    assert td["pixels"].shape == (3, 3, 64, 64) and td["pixels"].dtype == torch.float32
    assert 0.0 <= td["pixels"].min() and td["pixels"].max() <= 1.0
    assert "observation" not in td.keys() and "position" not in td.keys()
    assert not torch.equal(td["pixels"][0], td["next", "pixels"][-1]), "frames do not follow the state"


@pytest.mark.slow
def test_first_frame_shows_the_context():
    # The ball hangs at rest (initial positions scaled into reach): a short and
    # a long string put it in visibly different places in the first frame.
    frames = {}
    for length in (0.06, 0.6):
        contexts = ContextSet("ball_in_cup-catch", [{"string_length": length}])
        frames[length] = make_env("ball_in_cup-catch", modality="pixels", contexts=contexts, seed=1).reset()["pixels"]
    assert (frames[0.06] - frames[0.6]).abs().sum() > 20


@pytest.mark.slow
def test_fast_render_differs_only_in_quality():
    fast = make_env("walker-walk", modality="pixels", seed=0).reset()["pixels"]
    slow = make_env("walker-walk", modality="pixels", seed=0, fast_render=False).reset()["pixels"]
    difference = (fast - slow).abs()
    assert difference.max() > 0, "the fast settings changed nothing"
    assert difference.mean() < 0.05, "the fast settings changed the scene, not only its quality"


@pytest.mark.parametrize(
    "kwargs, match",
    [
        (dict(task="walker-run"), r"unknown task 'walker-run'; allowed tasks are \['ball_in_cup-catch'"),
        (dict(modality="depth"), r"unknown modality 'depth'; allowed modalities are \['featurized', 'pixels'\]"),
        (dict(contexts="tripple"), r"unknown context set 'tripple'; allowed names are \['default'"),
        (dict(contexts=[{"gravity": -1.0}]), r"non-physical value -1.0 for context feature 'gravity'"),
        (dict(contexts=[{"friction": 2.0}]), r"\['friction'\] do not exist for task 'walker-walk'"),
        (dict(contexts=ContextSet("ball_in_cup-catch", [{}])), r"is for task 'ball_in_cup-catch', not 'walker-walk'"),
        (dict(order="random"), r"unknown context order 'random'; allowed orders are \['cycle'"),
        (dict(action_repeat=0), r"action_repeat must be a positive integer, got 0"),
        (dict(max_episode_steps=0), r"max_episode_steps must be None or a positive integer, got 0"),
        (dict(modality="pixels", observe_context=True), r"observe_context=True needs modality='featurized'"),
    ],
)
def test_bad_input(kwargs, match):
    kwargs = {"task": "walker-walk", **kwargs}
    with pytest.raises(ValueError, match=match):
        make_env(kwargs.pop("task"), **kwargs)
