"""make_env's indexed accessors return exactly what dm_control's named accessors return."""

import numpy as np
import pytest

import torchrl_dali.envs  # noqa: F401  (sets MUJOCO_GL before dm_control loads)
from torchrl_dali.envs import make_env
from torchrl_dali.envs.indexed_physics import INDEXED_DOMAINS, index_physics

suite = pytest.importorskip("dm_control.suite")

TASKS = {"ball_in_cup": "catch", "walker": "walk", "quadruped": "walk"}


def _same(indexed, original) -> None:
    assert type(indexed) is type(original)
    np.testing.assert_array_equal(indexed, original, strict=True)  # values, shape and dtype


def _random_states(physics, rng, count):
    """Random joint positions and velocities (dm_control's own forward pass fills the rest)."""
    for _ in range(count):
        with physics.reset_context():
            physics.data.qpos[:] = rng.uniform(-1.0, 1.0, physics.model.nq)
            physics.data.qvel[:] = rng.normal(0.0, 2.0, physics.model.nv)
        yield


def _ball_near_target(physics, rng, count):
    """Ball-in-Cup states with the ball inside the cup or just outside it (in_target 1 and 0)."""
    target, ball = physics.model.name2id("target", "site"), physics.model.name2id("ball", "body")
    for _ in range(count):
        with physics.reset_context():
            physics.data.qpos[:] = 0.0
        offset = physics.data.site_xpos[target, [0, 2]] - physics.data.xpos[ball, [0, 2]]
        size = physics.model.site_size[target, [0, 2]]
        with physics.reset_context():
            physics.data.qpos[:2] = rng.uniform(-0.2, 0.2, 2)
            physics.data.qpos[2:] = physics.data.qpos[:2] + offset + rng.uniform(-1.5, 1.5, 2) * size
        yield


@pytest.mark.parametrize("domain", sorted(TASKS))
def test_accessors_equal_dm_controls_on_random_states(domain):
    env = suite.load(domain, TASKS[domain], task_kwargs={"random": 0})
    physics = env.physics
    names = index_physics(physics, domain)
    assert names and all(name in vars(physics) for name in names)  # bound on this instance
    rng = np.random.default_rng(0)
    visited = 0
    sources = [_random_states(physics, rng, 200)]
    if domain == "ball_in_cup":
        sources.append(_ball_near_target(physics, rng, 200))
    seen = set()
    for source in sources:
        for _ in source:
            for name in names:
                original = getattr(type(physics), name)(physics)
                _same(getattr(physics, name)(), original)
                if name == "in_target":
                    seen.add(original)
            visited += 1
    assert visited >= 200
    if domain == "ball_in_cup":
        assert seen == {0.0, 1.0}  # the reward's both outcomes were compared


@pytest.mark.parametrize("domain", sorted(TASKS))
def test_episodes_equal_bit_for_bit(domain):
    """Rewards and observations of a whole episode, indexed against dm_control's own accessors."""
    plain = suite.load(domain, TASKS[domain], task_kwargs={"random": 0})
    indexed = suite.load(domain, TASKS[domain], task_kwargs={"random": 0})
    assert index_physics(indexed.physics, domain)
    spec = plain.action_spec()
    actions = np.random.default_rng(1).uniform(spec.minimum, spec.maximum, (300, *spec.shape))
    first, second = plain.reset(), indexed.reset()
    rewards = []
    for action in actions:
        for key in first.observation:
            _same(second.observation[key], first.observation[key])
        first, second = plain.step(action), indexed.step(action)
        assert second.reward == first.reward and type(second.reward) is type(first.reward)
        rewards.append(first.reward)
    assert len(set(rewards)) > 1  # the episode's rewards are not all equal: the comparison saw them change


def test_every_bound_name_is_a_dm_control_accessor():
    """A renamed dm_control method would leave our version unused: each bound name must exist on the class."""
    for domain, task in TASKS.items():
        physics = suite.load(domain, task).physics
        for name in index_physics(physics, domain):
            assert callable(getattr(type(physics), name, None)), (domain, name)
    assert set(INDEXED_DOMAINS) == set(TASKS)


def test_make_env_indexes_and_follows_a_context():
    """make_env binds the accessors; they read the model a context changed in place."""
    env = make_env("ball_in_cup-catch", contexts=[{"string_length": 0.2, "gravity": 4.0}], seed=0)
    physics = env.base_env._env.physics
    assert "in_target" in vars(physics)
    env.rollout(5)
    for name in ("ball_to_target", "in_target"):
        _same(getattr(physics, name)(), getattr(type(physics), name)(physics))


def test_a_domain_without_indexed_accessors_is_left_alone():
    physics = suite.load("cartpole", "swingup", task_kwargs={"random": 0}).physics
    before = dict(vars(physics))
    assert index_physics(physics, "cartpole") == []
    assert vars(physics).keys() == before.keys()
