"""Writes a context into a live dm_control model, with CARL's semantics.

This is the only code in the package that changes MuJoCo's model. CARL rebuilds the
model from rewritten XML on every context change; we change the compiled
model in place (thousands of times cheaper, see
``benchmarks/bench_envs.py``) and then let MuJoCo recompute the constants it
derives at compile time, so the result equals a model compiled from the
edited XML (``tests/test_physics.py`` checks this field by field):

- ``gravity`` g: ``opt.gravity = (0, 0, -g)``.
- ``actuator_strength`` s: every actuator's gear is the task's own gear times
  s. (CARL's XML edit reads the ``gear`` attribute and falls back to 1 when an
  actuator inherits it from a default class, which silently turns
  ball_in_cup's gear 5 into s; we scale what the compiled model holds.)
- ``string_length`` L (ball_in_cup): the string tendon's range is ``[0, L]``
  and the ball's body is shifted up by ``L_default - L``, so that at rest it
  hangs at the end of the shorter string.

The contexts are always applied relative to the unmodified task, so nothing
of one episode's context leaks into the next.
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
# Each draw succeeds with probability (0.975 - L) / 0.3 for L >= 0.675, so at
# the largest allowed string (0.9) 1000 draws all fail with probability 0.75**1000.
_MAX_PLACEMENT_DRAWS = 1000


class ContextualPhysics:
    """Applies contexts to one dm_control ``control.Environment`` in place.

    Args:
        env: the dm_control environment (or a wrapper exposing ``physics`` and
            ``task``), freshly loaded, with its model unmodified.
        task: the task name, e.g. ``"ball_in_cup-catch"``.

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
        """Writes ``context`` (missing features: default) into the model.

        Everything is validated before anything is written. The simulation
        state (positions, velocities, actuator activations) is kept, so a
        context can also change mid-episode.
        """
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

    @property
    def string_length_ratio(self) -> float:
        return self.context["string_length"] / self._length0

    @property
    def ball_shift(self) -> float:
        """How far the ball's body is raised above its default position."""
        return self._length0 - self.context["string_length"]


def use_fast_rendering(physics) -> None:
    """Turns off multisample anti-aliasing for ``physics``' offscreen frames.

    Must run before the first frame: MuJoCo sizes the offscreen buffer when
    the render context is created. Shadows and reflections are turned off per
    frame with :data:`FAST_RENDER_FLAGS`.
    """
    physics.model.vis.quality.offsamples = 0


def _keep_ball_within_reach(task, setter: ContextualPhysics) -> None:
    """Makes ball_in_cup's initial ball position reachable by the string, in a bounded number of draws.

    dm_control's ``BallInCup.initialize_episode`` draws the ball's position
    until it touches nothing, without bound: with a long string the ball's body
    sits lower, and from ``L = 0.975`` every draw is under the floor, so reset
    never returns. :func:`_draw_ball` is that draw (same random numbers, same
    order) with at most ``_MAX_PLACEMENT_DRAWS`` tries.

    dm_control draws the ball's initial position in a box that a string of the
    default length 0.3 always reaches; a shorter string would snap the ball
    back in the first step. After the task's own draw (its random state, its
    collision check), when the string is shorter than the default, the ball is
    placed at its drawn offset from the cup's string anchor (as in the default
    model) scaled by ``L / L_default``: the initial distribution keeps its
    shape and every initial state is reachable. If the scaled ball would sink
    into the cup by more than a few millimetres, the task draws again; strings
    of a few centimetres leave almost no room beside the cup, and after
    ``_MAX_DRAWS`` failed draws the ball starts at rest, hanging from the cup.
    """

    def initialize_episode(physics):
        _draw_ball(task, physics, setter.context)
        ratio = setter.string_length_ratio
        if ratio >= 1.0:
            return
        qpos = physics.named.data.qpos
        for _ in range(_MAX_DRAWS):
            anchor = physics.named.data.site_xpos["cup", ["x", "z"]]
            ball = physics.named.data.site_xpos["ball", ["x", "z"]]
            # Where the task's draw puts the ball in the unmodified model.
            drawn = ball - (0.0, setter.ball_shift)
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
