"""The episode runner beside make_env: EpisodeEnv (a make_env env stepped by hand) and the one-stream seeding."""

import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from torchrl_dali.envs import ContextSet, EpisodeEnv, EpisodeJob, make_env, run_batched_trajectories
from torchrl_dali.evaluation.analysis.probe import collect_random_episodes

sys.path.insert(0, str(Path(__file__).parent))
from reference_episodes import reference_random_episodes  # noqa: E402  (the former probe loop)

WALKER = "walker-walk"
BALL = "ball_in_cup-catch"


def test_a_context_set_on_start_is_in_the_physics_and_the_tensordict():
    contexts = ContextSet(BALL, [{}, {"gravity": 2.45, "string_length": 0.45}])
    env = EpisodeEnv(BALL, contexts, max_episode_steps=4)
    model = env.physics.model
    first = env.start(1, seed=3)
    assert float(-model.opt.gravity[2]) == 2.45
    assert float(first["context", "string_length"]) == pytest.approx(0.45)
    assert float(model.tendon_range.max()) == pytest.approx(0.45)  # the string's upper limit
    env.start(0)
    assert float(-model.opt.gravity[2]) == 9.81
    assert float(model.tendon_range.max()) == pytest.approx(0.3)
    with pytest.raises(ValueError, match=r"index must be an integer in \[0, 2\) \(a context of the set\), got 2"):
        env.start(2)
    with pytest.raises(ValueError, match=r"got -1"):
        env.start(-1)
    env.close()


def test_an_episode_ends_at_max_steps_and_at_the_time_limit():
    env = EpisodeEnv(WALKER, ContextSet(WALKER, [{}]), max_episode_steps=5)
    env.start(0, seed=0)
    lasts = [env.step(np.zeros(6))[1] for _ in range(5)]
    assert lasts == [False] * 4 + [True] and env.steps == 5 and len(env.rewards) == 5
    with pytest.raises(RuntimeError, match=r"no episode is running: start\(\) one"):
        env.step(np.zeros(6))  # (dm_control would silently reset and go on)
    env.start(0)
    assert env.steps == 0 and not env.step(np.zeros(6))[1]
    env.close()
    env = EpisodeEnv(WALKER, ContextSet(WALKER, [{}]), action_repeat=100)  # 1000 control steps: 10 agent steps
    env.start(0, seed=0)
    assert [env.step(np.zeros(6))[1] for _ in range(10)] == [False] * 9 + [True]
    env.close()


def test_stepping_by_hand_equals_the_torchrl_env_bit_for_bit():
    contexts = ContextSet(WALKER, [{"gravity": 4.9, "actuator_strength": 1.8}])
    fast = EpisodeEnv(WALKER, contexts, max_episode_steps=8)
    first = fast.start(0, seed=11)
    slow = make_env(WALKER, contexts=contexts, max_episode_steps=8)
    slow.set_seed(11)
    td = slow.reset()
    assert torch.equal(first["observation"], td["observation"])
    actions = torch.rand(8, 6, generator=torch.Generator().manual_seed(0)) * 2 - 1
    for t, action in enumerate(actions):
        obs, last = fast.step(action.double().numpy())
        td["action"] = action
        td = slow.step(td)["next"]
        assert obs.dtype == np.float32 and torch.equal(torch.from_numpy(obs), td["observation"])
        assert last == bool(td["done"]) == (t == 7)
    assert fast.episode_return() == float(td["episode_reward"])


def test_bad_contexts_and_step_counts_are_refused():
    with pytest.raises(TypeError, match="contexts must be a ContextSet, got list"):
        EpisodeEnv(WALKER, [{}])
    with pytest.raises(ValueError, match=r"max_episode_steps must be None or a positive integer, got 0"):
        EpisodeEnv(WALKER, ContextSet(WALKER, [{}]), max_episode_steps=0)
    job = EpisodeJob(0, {"gravty": 3.0}, 0)
    with pytest.raises(ValueError, match=r"context features \['gravty'\] do not exist for task 'walker-walk'"):
        next(run_batched_trajectories("random", [job], ["observation"], task=WALKER))
    jobs = [EpisodeJob(0, {}, 0)]
    with pytest.raises(ValueError, match=r"unknown seeding 'global'; allowed values are \['episode', 'stream'\]"):
        next(run_batched_trajectories("random", jobs, ["observation"], task=WALKER, seeding="global"))
    with pytest.raises(ValueError, match='seeding="stream" runs the episodes in turn in one env: num_envs must be 1'):
        next(run_batched_trajectories("random", jobs, ["observation"], task=WALKER, seeding="stream", num_envs=2))
    with pytest.raises(ValueError, match=r"max_steps must be None or an integer in \[1, 500\] .* got 501"):
        collect_random_episodes(BALL, ContextSet(BALL, [{}]), max_steps=501)
    with pytest.raises(ValueError, match=r"max_steps must be None or an integer in \[1, 500\] .* got 0"):
        collect_random_episodes(BALL, ContextSet(BALL, [{}]), max_steps=0)
    with pytest.raises(ValueError, match="episodes_per_context must be a positive integer, got 0"):
        collect_random_episodes(BALL, ContextSet(BALL, [{}]), episodes_per_context=0)


@pytest.mark.parametrize(
    "kwargs",
    [
        dict(episodes_per_context=2, max_steps=30, seed=3),
        dict(max_steps=20, seed=1, action_repeat=50),  # the whole episode: it ends at the task's time limit
    ],
)
def test_random_episodes_are_the_former_loops_arrays(kwargs):
    contexts = ContextSet(BALL, [{"gravity": 3.0}, {"string_length": 0.2}, {"gravity": 15.0, "string_length": 0.4}])
    new = collect_random_episodes(BALL, contexts, **kwargs)
    old = reference_random_episodes(BALL, contexts, **kwargs)
    assert new.batch_size == old.batch_size
    for key in old.keys(True, True):
        assert new.get(key).dtype == old.get(key).dtype and torch.equal(new.get(key), old.get(key)), key
    # one stream: every episode its own initial state and actions, contexts cycled in order
    assert len({tuple(o.tolist()) for o in new["observation"][:, 0]}) == len(new)
    assert new["context_value"][:, 0, 0].tolist()[:3] == [3.0, 9.8100004196167, 15.0]


def test_stream_episodes_continue_one_another():
    # one stream: the second pass starts where the first left the env and generator, not afresh
    contexts = ContextSet(WALKER, [{}])
    one = collect_random_episodes(WALKER, contexts, episodes_per_context=2, max_steps=6)
    assert not torch.equal(one["action"][0], one["action"][1])
    assert torch.equal(one["action"][0], collect_random_episodes(WALKER, contexts, max_steps=6)["action"][0])
    assert torch.equal(one["next", "observation"][:, :-1], one["observation"][:, 1:])
