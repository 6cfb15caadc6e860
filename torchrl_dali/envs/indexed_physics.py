"""dm_control's reward and observation accessors with the names resolved once (docs/envs.md).

:func:`index_physics` binds, on one physics, accessors that read the entries ``physics.named`` would look up
by name at every call, by integer index: the same values of the same types (``tests/test_indexed_physics.py``),
read from ``physics.data`` / ``physics.model`` at every call, so they follow a context applied in place.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

__all__ = ["INDEXED_DOMAINS", "index_physics"]

_XZ = np.array([0, 2])  # the 'x' and 'z' columns of a position
_XX_XZ = np.array([0, 2])  # the 'xx' and 'xz' entries of a rotation matrix
_ZZ = 8  # the 'zz' entry of a rotation matrix


def _sensor_indices(model, names) -> np.ndarray:
    """The ``sensordata`` entries of the named sensors, in order (what ``named.data.sensordata[names]`` reads)."""
    ids = [model.name2id(name, "sensor") for name in names]
    return np.concatenate([np.arange(model.sensor_adr[i], model.sensor_adr[i] + model.sensor_dim[i]) for i in ids])


def _ball_in_cup(physics) -> dict[str, Callable]:
    model = physics.model
    target, ball = model.name2id("target", "site"), model.name2id("ball", "body")
    ball_geom = model.name2id("ball", "geom")

    def ball_to_target():
        return physics.data.site_xpos[target, _XZ] - physics.data.xpos[ball, _XZ]

    def in_target():
        # dm_control's vector expression element by element: the same float64 operations, no numpy call overhead
        site, ball_pos, size = physics.data.site_xpos[target], physics.data.xpos[ball], physics.model.site_size[target]
        radius = physics.model.geom_size[ball_geom, 0]
        inside = abs(site[0] - ball_pos[0]) < size[0] - radius and abs(site[2] - ball_pos[2]) < size[2] - radius
        return float(bool(inside))

    return {"ball_to_target": ball_to_target, "in_target": in_target}


def _walker(physics) -> dict[str, Callable]:
    torso = physics.model.name2id("torso", "body")
    velocity = _sensor_indices(physics.model, ["torso_subtreelinvel"])[0]  # its x component
    return {
        "torso_upright": lambda: physics.data.xmat[torso, _ZZ],
        "torso_height": lambda: physics.data.xpos[torso, 2],
        "horizontal_velocity": lambda: physics.data.sensordata[velocity],
        "orientations": lambda: physics.data.xmat[1:, _XX_XZ].ravel(),
    }


def _quadruped(physics) -> dict[str, Callable]:
    """The accessors quadruped-walk's observation and reward read (escape / fetch's others are left as they are)."""
    from dm_control.mujoco.wrapper.mjbindings import enums

    model = physics.model
    torso = model.name2id("torso", "body")
    velocimeter = _sensor_indices(model, ["velocimeter"])
    [hinges] = np.nonzero(model.jnt_type == enums.mjtJoint.mjJNT_HINGE)
    hinge_qpos, hinge_qvel = model.jnt_qposadr[hinges], model.jnt_dofadr[hinges]

    def sensors(*types):  # in model order, as Physics._get_sensor_names lists them
        [ids] = np.where(np.isin(model.sensor_type, types).ravel())
        return _sensor_indices(model, [model.id2name(i, "sensor") for i in ids])

    imu = sensors(enums.mjtSensor.mjSENS_GYRO, enums.mjtSensor.mjSENS_ACCELEROMETER)
    force_torque = sensors(enums.mjtSensor.mjSENS_FORCE, enums.mjtSensor.mjSENS_TORQUE)
    return {
        "torso_upright": lambda: np.asarray(physics.data.xmat[torso, _ZZ]),
        "torso_velocity": lambda: physics.data.sensordata[velocimeter],
        "egocentric_state": lambda: np.hstack(
            (physics.data.qpos[hinge_qpos], physics.data.qvel[hinge_qvel], physics.data.act)
        ),
        "imu": lambda: physics.data.sensordata[imu],
        "force_torque": lambda: np.arcsinh(physics.data.sensordata[force_torque]),
    }


#: domain -> builder of its indexed accessors (method name -> function of no arguments)
INDEXED_DOMAINS: dict[str, Callable] = {"ball_in_cup": _ball_in_cup, "walker": _walker, "quadruped": _quadruped}


def index_physics(physics, domain: str) -> list[str]:
    """Binds the indexed accessors of ``domain`` on ``physics`` (a dm_control suite physics); returns their names
    (``[]`` for a domain without them: left as it is).

    >>> from dm_control import suite
    >>> env = suite.load("ball_in_cup", "catch", task_kwargs={"random": 0})
    >>> index_physics(env.physics, "ball_in_cup")
    ['ball_to_target', 'in_target']
    >>> env.reset().observation["position"].shape
    (4,)
    """
    build = INDEXED_DOMAINS.get(domain)
    if build is None:
        return []
    accessors = build(physics)
    for name, function in accessors.items():
        setattr(physics, name, function)
    return list(accessors)
