"""The physical effect of each context, measured in MuJoCo, and CARL equivalence."""

import xml.etree.ElementTree as ET

import mujoco
import numpy as np
import pytest
import torch
from dm_control import suite
from torchrl.envs.utils import step_mdp

from torchrl_dali.envs import ContextSet, make_env
from torchrl_dali.envs.physics import ContextualPhysics

# MuJoCo's tendon limit is soft: a string yanked taut by the cup stretches by
# up to ~2.5 cm for a moment, whatever its length (measured on the default task).
LIMIT_SLACK = 0.035


def physics_of(env):
    return env.base_env._env.physics


def env_with(task, *contexts, **kwargs):
    return make_env(task, contexts=ContextSet(task, contexts), order="sequential", seed=0, **kwargs)


@pytest.mark.parametrize("gravity", [1.5, 9.81, 18.0])
def test_free_fall_acceleration_equals_gravity(gravity):
    env = env_with("ball_in_cup-catch", {"gravity": gravity})
    env.reset()
    physics = physics_of(env)
    # Hold the ball beside the cup, inside the string's reach, at rest.
    with physics.reset_context():
        physics.named.data.qpos["ball_x"] = 0.1
        physics.named.data.qpos["ball_z"] = 0.25
    assert physics.named.data.ten_length["string"] < 0.25  # string slack
    steps = 20
    for _ in range(steps):
        physics.step()
    elapsed = steps * physics.model.opt.timestep
    measured = -physics.named.data.qvel["ball_z"].item() / elapsed
    assert measured == pytest.approx(gravity, rel=1e-6)
    assert physics.named.data.qvel["ball_x"].item() == 0.0


@pytest.mark.parametrize("length", [0.15, 0.45])
def test_ball_stays_within_string_length(length):
    torch.manual_seed(0)
    env = env_with("ball_in_cup-catch", {"string_length": length})
    physics = physics_of(env)
    lengths = []
    td = env.reset()
    for _ in range(300):
        td = step_mdp(env.rand_step(td))
        lengths.append(physics.named.data.ten_length["string"].item())
    lengths = np.asarray(lengths)
    assert lengths.max() <= length + LIMIT_SLACK
    assert lengths.max() >= 0.9 * length, "the string never became taut"


def test_first_observation_reflects_the_context():
    # Long and very short strings alternate: each episode's initial state must
    # be drawn under its own string (the context is applied before the draw).
    env = env_with("ball_in_cup-catch", {"string_length": 0.6}, {"string_length": 0.06})
    physics = physics_of(env)
    for expected in (0.6, 0.06) * 5:
        td = env.reset()
        assert td["context", "string_length"].item() == pytest.approx(expected)
        assert physics.named.data.ten_length["string"] <= expected + 1e-6
        np.testing.assert_allclose(td["observation"][:4].numpy(), physics.data.qpos, atol=1e-6)


def test_joint_torque_scales_with_actuator_strength():
    torques = {}
    for strength in (1.0, 0.5, 2.0):
        env = env_with("walker-walk", {"actuator_strength": strength})
        env.reset()
        physics = physics_of(env)
        physics.data.ctrl[:] = 0.5
        mujoco.mj_forward(physics.model.ptr, physics.data.ptr)
        torques[strength] = physics.data.qfrc_actuator.copy()
    assert np.abs(torques[1.0]).max() > 0
    np.testing.assert_allclose(torques[0.5], 0.5 * torques[1.0], rtol=1e-9)
    np.testing.assert_allclose(torques[2.0], 2.0 * torques[1.0], rtol=1e-9)


def test_inherited_gear_is_scaled_not_replaced():
    # ball_in_cup's motors inherit gear 5 from a default class; CARL's XML edit
    # reads no gear attribute there and would write 1 * s instead of 5 * s.
    env = suite.load("ball_in_cup", "catch")
    setter = ContextualPhysics(env, "walker-walk")  # a task with actuator_strength
    setter.apply({"actuator_strength": 1.5})
    assert env.physics.model.actuator_gear[:, 0].tolist() == [7.5, 7.5]


def test_contexts_do_not_leak_across_episodes():
    sequence = [
        {"gravity": 3.0, "actuator_strength": 2.0},
        {"gravity": 15.0, "actuator_strength": 0.5},
        {},
    ]
    env = env_with("walker-walk", *sequence)
    physics = physics_of(env)
    gear0 = suite.load("walker", "walk").physics.model.actuator_gear.copy()
    for _ in range(2):  # two passes: values hold across resets
        for context in ContextSet("walker-walk", sequence):
            td = env.reset()
            td = env.rollout(5, auto_reset=False, tensordict=td)
            assert physics.model.opt.gravity.tolist() == [0.0, 0.0, -context["gravity"]]
            np.testing.assert_array_equal(physics.model.actuator_gear, gear0 * context["actuator_strength"])
            assert (td["next", "context", "gravity"] == np.float32(context["gravity"])).all()


def _model_and_assets(domain):
    module = getattr(suite, domain)
    if domain == "quadruped":  # quadruped-walk builds its XML at load time
        return module.make_model(floor_size=module._DEFAULT_TIME_LIMIT * module._WALK_SPEED), module.common.ASSETS
    return module.get_model_and_assets()


def _carl_xml(task, context):
    """The task's XML edited as CARL does (gear scaled from its effective value)."""
    domain, name = task.split("-")
    xml, assets = _model_and_assets(domain)
    reference = mujoco.MjModel.from_xml_string(xml, assets)
    root = ET.fromstring(xml)
    option = root.find("option")
    if option is None:
        option = ET.SubElement(root, "option")
    option.set("gravity", f"0 0 {-context['gravity']}")
    if "actuator_strength" in context:
        for i, actuator in enumerate(root.find("actuator")):
            gear = reference.actuator_gear[i] * context["actuator_strength"]
            actuator.set("gear", " ".join(repr(float(g)) for g in gear))
    if "string_length" in context:
        root.find("tendon").find("spatial").set("range", f"0 {context['string_length']!r}")
        ball = next(b for b in root.iter("body") if b.get("name") == "ball")
        x, y, z = (float(v) for v in ball.get("pos").split())
        ball.set("pos", f"{x!r} {y!r} {z + 0.3 - context['string_length']!r}")
    return mujoco.MjModel.from_xml_string(ET.tostring(root, encoding="unicode"), assets)


def _numeric_fields(model):
    for name in dir(model):
        if name.startswith("_"):
            continue
        value = getattr(model, name, None)
        if isinstance(value, np.ndarray) and value.dtype.kind in "fiub":
            yield name, value


@pytest.mark.parametrize(
    "task, context",
    [
        ("ball_in_cup-catch", {"gravity": 4.0, "string_length": 0.12}),
        ("ball_in_cup-catch", {"gravity": 19.6, "string_length": 0.6}),
        ("walker-walk", {"gravity": 2.45, "actuator_strength": 1.8}),
        ("quadruped-walk", {"gravity": 15.68, "actuator_strength": 0.3}),
    ],
)
def test_in_place_model_equals_carl_xml_model(task, context):
    domain, name = task.split("-")
    env = suite.load(domain, name)
    setter = ContextualPhysics(env, task)
    setter.apply({"gravity": 7.0})  # a previous context must not matter
    setter.apply(context)
    in_place = env.physics.model.ptr
    compiled = _carl_xml(task, context)
    fields = dict(_numeric_fields(compiled))
    assert len(fields) > 100
    mismatched = [
        field
        for field, expected in fields.items()
        if not np.allclose(getattr(in_place, field), expected, rtol=1e-12, atol=1e-12)
    ]
    assert mismatched == []
    # the fields a context touches did change
    assert in_place.opt.gravity[2] == -context["gravity"]
    default = suite.load(domain, name).physics.model
    if "actuator_strength" in context:
        assert not np.allclose(in_place.actuator_gear, default.actuator_gear)


def test_same_seed_same_contexts_and_initial_states():
    def first_resets(seed, n=6):
        env = make_env("ball_in_cup-catch", contexts="double", seed=seed)
        out = []
        for _ in range(n):
            td = env.reset()
            out.append((td["context", "gravity"].item(), td["context", "string_length"].item(), td["observation"]))
        return out

    a, b, c = first_resets(11), first_resets(11), first_resets(12)
    for (ga, la, oa), (gb, lb, ob) in zip(a, b):
        assert (ga, la) == (gb, lb)
        assert (oa == ob).all()
    assert [x[:2] for x in a] != [x[:2] for x in c]


def test_set_seed_restarts_the_sequence():
    env = make_env("walker-walk", contexts="double", seed=5)
    first = [env.reset()["context", "gravity"].item() for _ in range(4)]
    env.set_seed(5)
    again = [env.reset()["context", "gravity"].item() for _ in range(4)]
    assert first == again


@pytest.mark.parametrize("order", ["cycle", "sequential"])
def test_cycle_visits_every_context_once_per_pass(order):
    contexts = ContextSet("walker-walk", [{"gravity": g} for g in (2.0, 4.0, 6.0, 8.0, 10.0)])
    env = make_env("walker-walk", contexts=contexts, order=order, seed=0)
    passes = [[env.reset()["context", "gravity"].item() for _ in range(5)] for _ in range(3)]
    for drawn in passes:
        assert sorted(drawn) == [2.0, 4.0, 6.0, 8.0, 10.0]
    if order == "sequential":
        assert passes[0] == [2.0, 4.0, 6.0, 8.0, 10.0]
    else:
        assert len({tuple(p) for p in passes}) > 1, "cycle order is never reshuffled"


def test_uniform_order_draws_with_replacement():
    contexts = ContextSet("walker-walk", [{"gravity": g} for g in (2.0, 4.0, 6.0)])
    env = make_env("walker-walk", contexts=contexts, order="uniform", seed=0)
    drawn = [env.reset()["context", "gravity"].item() for _ in range(30)]
    assert set(drawn) == {2.0, 4.0, 6.0}
    assert any(drawn[i : i + 3].count(drawn[i]) > 1 for i in range(27))


def test_apply_keeps_the_simulation_state():
    env = suite.load("ball_in_cup", "catch", task_kwargs={"random": 0})
    setter = ContextualPhysics(env, "ball_in_cup-catch")
    env.reset()
    for _ in range(20):
        env.step(np.full(2, 0.7))
    state = env.physics.get_state().copy()
    setter.apply({"gravity": 5.0, "string_length": 0.2})
    np.testing.assert_array_equal(env.physics.get_state(), state)
    assert env.physics.model.opt.gravity[2] == -5.0
