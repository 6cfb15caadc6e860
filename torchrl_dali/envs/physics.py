"""Writes a context into a live dm_control model, with CARL's semantics (docs/envs.md, "Physics semantics").

The only code that changes MuJoCo's model: in place, then ``mj_setConst``, equal to a model compiled from
CARL's edited XML (``tests/test_physics.py``) and thousands of times cheaper. Gravity g: ``opt.gravity =
(0, 0, -g)``; actuator strength s: the task's own gears times s; string length L (ball_in_cup): the tendon's
range ``[0, L]``, the ball's body raised by ``L_default - L``. Always relative to the unmodified task.
"""

from __future__ import annotations

from collections.abc import Mapping

import mujoco
import numpy as np

from torchrl_dali.envs.contexts import default_context, validate_context

__all__ = ["ContextualPhysics", "FAST_RENDER_FLAGS", "use_fast_rendering"]

#: Render flags that ``physics.render`` overrides for fast frames.
FAST_RENDER_FLAGS = {"shadow": False, "reflection": False}

_MAX_PENETRATION = 0.005  # metres
_MAX_DRAWS = 20
_MAX_PLACEMENT_DRAWS = 1000  # a draw succeeds with probability (0.975 - L) / 0.3: at L = 0.9, 0.75**1000 fail


class ContextualPhysics:
    """Applies contexts of ``task`` in place to a freshly loaded dm_control ``env`` (anything with ``physics``
    and ``task``).

    Examples:
        >>> from dm_control import suite
        >>> from torchrl_dali.envs.physics import ContextualPhysics
        >>> env = suite.load("walker", "walk")
        >>> setter = ContextualPhysics(env, "walker-walk")
        >>> setter.apply({"gravity": 3.0, "actuator_strength": 2.0})
        >>> float(env.physics.model.opt.gravity[2])
        -3.0
        >>> float(env.physics.named.model.actuator_gear["right_hip", 0])
        200.0
    """

    def __init__(self, env, task: str):
        self.task = task
        self._physics = env.physics
        model = self._physics.model.ptr
        self._gear0 = model.actuator_gear.copy()
        self.context = default_context(task)
        if "string_length" in self.context:
            self._string = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_TENDON, "string")
            self._ball = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, "ball")
            self._ball_pos0 = model.body_pos[self._ball].copy()
            self._length0 = float(model.tendon_range[self._string, 1])
            _keep_ball_within_reach(env.task, self)

    def apply(self, context: Mapping[str, float]) -> None:
        """Writes ``context`` (missing features: default) into the model, validated first; the simulation
        state is kept (a context can change mid-episode)."""
        context = validate_context(self.task, context)
        model = self._physics.model.ptr
        model.opt.gravity[:] = (0.0, 0.0, -context["gravity"])
        if "actuator_strength" in context:
            np.multiply(self._gear0, context["actuator_strength"], out=model.actuator_gear)
        if "string_length" in context:
            length = context["string_length"]
            model.tendon_range[self._string, 1] = length
            model.body_pos[self._ball] = self._ball_pos0
            model.body_pos[self._ball, 2] += self._length0 - length
        # mj_setConst uses the data as scratch space: keep the simulation state.
        state = self._physics.get_state()
        mujoco.mj_setConst(model, self._physics.data.ptr)
        self._physics.set_state(state)
        self._physics.forward()
        if "string_length" in context:
            # The compiler sets a tendon's spring rest length to its length at
            # qpos0; mj_setConst recomputes the length but not the rest length.
            model.tendon_lengthspring[self._string] = model.tendon_length0[self._string]
        self.context = context


def use_fast_rendering(physics) -> None:
    """Turns off multisampling for ``physics``' offscreen frames (before the first frame: MuJoCo sizes the
    buffer when the render context is created); :data:`FAST_RENDER_FLAGS` turn off the rest per frame."""
    physics.model.vis.quality.offsamples = 0


def _keep_ball_within_reach(task, setter: ContextualPhysics) -> None:
    """ball_in_cup's initial ball position: dm_control's draw with bounded tries (:func:`_draw_ball`), its offset
    from the cup scaled by ``L / L_default`` for a shorter string (docs/envs.md, "Physics semantics")."""

    def initialize_episode(physics):
        _draw_ball(task, physics, setter.context)
        ratio = setter.context["string_length"] / setter._length0
        if ratio >= 1.0:
            return
        qpos = physics.named.data.qpos
        for _ in range(_MAX_DRAWS):
            anchor = physics.named.data.site_xpos["cup", ["x", "z"]]
            ball = physics.named.data.site_xpos["ball", ["x", "z"]]
            # Where the task's draw puts the ball in the unmodified model.
            drawn = ball - (0.0, setter._length0 - setter.context["string_length"])
            qpos[["ball_x", "ball_z"]] += anchor + ratio * (drawn - anchor) - ball
            physics.after_reset()
            if _penetration(physics) < _MAX_PENETRATION:
                return
            _draw_ball(task, physics, setter.context)
        qpos[["ball_x", "ball_z"]] = 0.0
        physics.after_reset()

    task.initialize_episode = initialize_episode


def _draw_ball(task, physics, context: Mapping[str, float]) -> None:
    """dm_control's ``BallInCup.initialize_episode``, with at most ``_MAX_PLACEMENT_DRAWS`` draws.

    Raises:
        RuntimeError: no collision-free position was drawn (naming the context).
    """
    from dm_control.suite.ball_in_cup import BallInCup

    for _ in range(_MAX_PLACEMENT_DRAWS):
        physics.named.data.qpos["ball_x"] = task.random.uniform(-0.2, 0.2)
        physics.named.data.qpos["ball_z"] = task.random.uniform(0.2, 0.5)
        physics.after_reset()
        if physics.data.ncon == 0:
            super(BallInCup, task).initialize_episode(physics)  # as BallInCup's own super() call
            return
    raise RuntimeError(
        f"ball_in_cup reset: no collision-free initial ball position in {_MAX_PLACEMENT_DRAWS} draws "
        f"under context {dict(context)}"
    )


def _penetration(physics) -> float:
    ncon = physics.data.ncon
    return float(-physics.data.contact.dist[:ncon].min()) if ncon else 0.0
