"""Velocity commands: random joystick commands and the goal-directed rule.

The goal-directed rule is the *one* command source of evaluation (the same for
every policy): walk at ``speed`` towards the goal, expressed in the body frame,
and turn towards the goal heading with a saturated proportional yaw rate. Near
the goal the speed ramps down so the robot does not overshoot. The body-frame
velocity is scaled down (direction kept) to lie inside the joystick's ranges,
``GOAL_LIN_X`` / ``GOAL_LIN_Y`` (the defaults of ``EnvParams.cmd_lin_x`` /
``cmd_lin_y``): a goal well to the side asks for at most 0.5 m/s sideways while
the yaw term turns the robot towards it, not for ``speed`` sideways (up to
2026-12-18 the rule was unbounded: 0.8 m/s sideways, more than any joystick
command, for a goal at 90 degrees).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

GOAL_LIN_X = (-0.6, 1.0)  # m/s, body-frame forward velocity bounds of the goal rule
GOAL_LIN_Y = (-0.5, 0.5)  # m/s, lateral


def range_scale(v_xy, lin_x=GOAL_LIN_X, lin_y=GOAL_LIN_Y):
    """The factor in (0, 1] that brings the body-frame velocity ``v_xy`` [2] inside the
    box ``lin_x`` x ``lin_y`` (each (lo, hi), lo < 0 < hi) along its own direction."""
    def axis(v, lo, hi):
        bound = jnp.where(v > 0, hi, -lo)
        return jnp.minimum(1.0, bound / jnp.maximum(jnp.abs(v), 1e-9))
    return jnp.minimum(axis(v_xy[0], *lin_x), axis(v_xy[1], *lin_y))


def goal_command(pos_xy: jax.Array, yaw: jax.Array, goal_xy: jax.Array, speed: float,
                 yaw_gain: float = 1.5, max_yaw_rate: float = 1.0,
                 slow_radius: float = 1.0) -> jax.Array:
    """Command (vx, vy, wz) in the body frame that drives towards ``goal_xy``.

    Args:
      pos_xy: f32 [2] robot base position; yaw: f32 [] heading.
      goal_xy: f32 [2] goal; speed: desired walking speed (m/s; the velocity is then
        scaled into ``GOAL_LIN_X`` x ``GOAL_LIN_Y`` along its direction).
    Returns: f32 [3].
    """
    d = goal_xy - pos_xy
    dist = jnp.linalg.norm(d)
    c, s = jnp.cos(yaw), jnp.sin(yaw)
    d_body = jnp.stack([c * d[0] + s * d[1], -s * d[0] + c * d[1]])
    v = speed * jnp.minimum(1.0, dist / slow_radius)
    v_body = d_body / jnp.maximum(dist, 1e-6) * v
    v_body = v_body * range_scale(v_body)
    heading_err = jnp.arctan2(d_body[1], d_body[0])
    wz = jnp.clip(yaw_gain * heading_err, -max_yaw_rate, max_yaw_rate)
    return jnp.stack([v_body[0], v_body[1], wz])


def sample_joystick(key: jax.Array, lin_x, lin_y, yaw_rate, zero_prob: float) -> jax.Array:
    """A random command (vx, vy, wz) with each range (lo, hi); zero with ``zero_prob``."""
    k1, k2, k3, k4 = jax.random.split(key, 4)
    cmd = jnp.stack([
        jax.random.uniform(k1, (), minval=lin_x[0], maxval=lin_x[1]),
        jax.random.uniform(k2, (), minval=lin_y[0], maxval=lin_y[1]),
        jax.random.uniform(k3, (), minval=yaw_rate[0], maxval=yaw_rate[1]),
    ])
    return jnp.where(jax.random.bernoulli(k4, zero_prob), jnp.zeros(3), cmd)
