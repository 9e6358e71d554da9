"""Evaluation metrics of one trial: pure functions of its per-step arrays.

Every function takes the arrays of ONE trial (``jax.vmap`` for many) recorded
after each control step ``t = 0 .. T-1``:

* ``d_obs`` f32 [T]: ``D_obs`` after the step (:mod:`shc.envs.geometry`, the one
  distance definition; the env reports it as ``state.metrics['d_obs']``);
* ``xy`` f32 [T, 2]: base (pelvis) position; ``vel`` f32 [T, 3]: base linear
  velocity in the world frame;
* ``alive`` bool [T]: the episode was running during step t (it had not ended
  before it and the time limit was not reached). The step on which an episode
  ends counts; every step after it is ignored, so arrays may be padded freely;
* ``dt``: control period (s).

Definitions (one each; the paper's Table II uses the first two):

* ``time_unsafe``: seconds with ``D_obs < 0.6`` m (:data:`UNSAFE_DISTANCE`);
* ``time_uncomfortable``: seconds with ``0.6 <= D_obs < 1.2`` m (:data:`COMFORT_DISTANCE`);
* ``min_d_obs``: smallest ``D_obs`` (NaN when no step ran);
* ``episode_time``: seconds the episode ran; ``time_to_goal``: the same when the
  trial succeeded, else NaN;
* ``path_length``: length of the base's xy polyline from ``start_xy`` (or the first
  sample) through every running step; ``mean_speed``: path length / episode time;
* approach speed: the closing rate of the nearest obstacle, ``max(0, -dD_obs/dt)``
  by finite differences between consecutive running steps, counted only while
  ``D_obs < INTERACTION_RANGE`` (2.4 m = twice the social distance): its mean
  over those steps (0 when there are none) and its maximum. It includes the
  obstacle's own motion (people walking towards the robot);
* ``accel_rms`` / ``jerk_rms``: RMS norm of the base acceleration (first difference
  of ``vel`` / dt) and jerk (second difference / dt^2) over consecutive running steps
  (0 when there are too few);
* velocity tracking (:func:`tracking_errors`, the flat-ground joystick episodes of
  ``shc.evaluate --joystick``): mean ``||cmd_xy - v_xy||`` (body-frame base linear
  velocity against the commanded one, m/s) and mean ``|cmd_yaw - w_z|`` (rad/s), over
  the running steps that are at least ``settle_steps`` after the last command
  change (a step change of the command cannot be tracked at once);
* outcome (:func:`outcome`): ``success`` = goal reached before the time limit with no
  robot-obstacle contact and no fall; otherwise exactly one of ``collision``,
  ``fall``, ``diverged`` (physics NaN) or ``timeout`` (time ran out / never reached).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import struct

UNSAFE_DISTANCE = 0.6  # m: D_obs below this is the paper's "unsafe space"
COMFORT_DISTANCE = 1.2  # m: [0.6, 1.2) is "uncomfortable but safe" (social distance)
INTERACTION_RANGE = 2.4  # m: approach speeds count within this D_obs

OUTCOMES = ("success", "collision", "fall", "diverged", "timeout")  # one per trial (outcome)
METRIC_NAMES = OUTCOMES + (
    "time_unsafe", "time_uncomfortable", "min_d_obs", "episode_time", "time_to_goal",
    "path_length", "mean_speed", "approach_speed_mean", "approach_speed_max", "accel_rms",
    "jerk_rms")


def _f(x):
    return jnp.asarray(x, jnp.float32)


def time_in_band(d_obs, alive, dt, lo, hi) -> jax.Array:
    """Seconds with ``lo <= d_obs < hi`` while the episode runs."""
    d = _f(d_obs)
    inside = (d >= lo) & (d < hi) & jnp.asarray(alive, bool)
    return jnp.sum(inside) * _f(dt)


def time_unsafe(d_obs, alive, dt) -> jax.Array:
    """Seconds in the unsafe space ``D_obs < 0.6`` m."""
    return time_in_band(d_obs, alive, dt, -jnp.inf, UNSAFE_DISTANCE)


def time_uncomfortable(d_obs, alive, dt) -> jax.Array:
    """Seconds in the uncomfortable-but-safe space ``0.6 <= D_obs < 1.2`` m."""
    return time_in_band(d_obs, alive, dt, UNSAFE_DISTANCE, COMFORT_DISTANCE)


def min_d_obs(d_obs, alive) -> jax.Array:
    """Smallest D_obs while running (NaN if no step ran)."""
    a = jnp.asarray(alive, bool)
    m = jnp.min(jnp.where(a, _f(d_obs), jnp.inf))
    return jnp.where(jnp.any(a), m, jnp.nan)


def episode_time(alive, dt) -> jax.Array:
    """Seconds the episode ran."""
    return jnp.sum(jnp.asarray(alive, bool)) * _f(dt)


def time_to_goal(alive, success, dt) -> jax.Array:
    """Seconds until the goal was reached (NaN unless ``success``)."""
    return jnp.where(success, episode_time(alive, dt), jnp.nan)


def path_length(xy, alive, start_xy=None) -> jax.Array:
    """Length of the base's xy path over the running steps (from ``start_xy`` if given)."""
    xy = _f(xy)
    a = jnp.asarray(alive, bool)
    prev = jnp.concatenate([xy[:1] if start_xy is None else _f(start_xy)[None], xy[:-1]], 0)
    seg = jnp.linalg.norm(xy - prev, axis=-1)
    return jnp.sum(jnp.where(a, seg, 0.0))


def mean_speed(xy, alive, dt, start_xy=None) -> jax.Array:
    """Path length / episode time (0 if no step ran)."""
    t = episode_time(alive, dt)
    return jnp.where(t > 0, path_length(xy, alive, start_xy) / jnp.maximum(t, 1e-9), 0.0)


def _pairs(alive):
    a = jnp.asarray(alive, bool)
    return a[1:] & a[:-1]


def approach_speed(d_obs, alive, dt, max_range=INTERACTION_RANGE):
    """(mean, max) closing speed of the nearest obstacle within ``max_range`` (m/s)."""
    d = _f(d_obs)
    rate = jnp.maximum(0.0, -(d[1:] - d[:-1]) / _f(dt))
    valid = _pairs(alive) & (d[1:] < max_range)
    n = jnp.sum(valid)
    mean = jnp.where(n > 0, jnp.sum(jnp.where(valid, rate, 0.0)) / jnp.maximum(n, 1), 0.0)
    return mean, jnp.max(jnp.where(valid, rate, 0.0), initial=0.0)  # 0 for a 1-step trial


def accel_rms(vel, alive, dt) -> jax.Array:
    """RMS norm of the base acceleration (m/s^2)."""
    v = _f(vel)
    acc = (v[1:] - v[:-1]) / _f(dt)
    valid = _pairs(alive)
    n = jnp.sum(valid)
    sq = jnp.sum(jnp.where(valid, jnp.sum(acc ** 2, -1), 0.0))
    return jnp.sqrt(sq / jnp.maximum(n, 1))


def jerk_rms(vel, alive, dt) -> jax.Array:
    """RMS norm of the base jerk (m/s^3)."""
    v = _f(vel)
    jerk = (v[2:] - 2 * v[1:-1] + v[:-2]) / _f(dt) ** 2
    a = jnp.asarray(alive, bool)
    valid = a[2:] & a[1:-1] & a[:-2]
    n = jnp.sum(valid)
    sq = jnp.sum(jnp.where(valid, jnp.sum(jerk ** 2, -1), 0.0))
    return jnp.sqrt(sq / jnp.maximum(n, 1))


def tracking_errors(cmd, lin_vel, yaw_rate, alive, settle_steps: int) -> dict:
    """Velocity-tracking errors of one trial.

    Args:
      cmd: f32 [T, 3] the command the policy acted on at step t (x, y m/s body frame;
        yaw rate rad/s); lin_vel: f32 [T, 2] body-frame base velocity after step t;
        yaw_rate: f32 [T] base yaw rate after step t; alive: bool [T];
      settle_steps: steps after a command change (and after the start) left out.
    Returns:
      {"lin_vel_error": m/s, "yaw_rate_error": rad/s, "mean_lin_vel": f32 [2] m/s and
       "mean_yaw_rate": rad/s, the velocities reached (all means over the steps that
       counted, NaN when none), "tracked_steps": i32 number of steps that counted}.
    """
    c = _f(cmd)
    t = jnp.arange(c.shape[0])
    changed = jnp.concatenate([jnp.ones((1,), bool), jnp.any(c[1:] != c[:-1], -1)])
    last_change = jax.lax.cummax(jnp.where(changed, t, 0))
    valid = jnp.asarray(alive, bool) & (t - last_change >= settle_steps)
    n = jnp.sum(valid)
    lin = jnp.linalg.norm(c[:, :2] - _f(lin_vel), axis=-1)
    yaw = jnp.abs(c[:, 2] - _f(yaw_rate))
    mean = lambda e: jnp.where(n > 0, jnp.sum(jnp.where(valid, e, 0.0)) / jnp.maximum(n, 1),  # noqa: E731
                               jnp.nan)
    return {"lin_vel_error": mean(lin), "yaw_rate_error": mean(yaw),
            "mean_lin_vel": jax.vmap(mean, 1)(_f(lin_vel)), "mean_yaw_rate": mean(_f(yaw_rate)),
            "tracked_steps": n.astype(jnp.int32)}


def outcome(alive, reached, collision, fall, diverged=None) -> dict:
    """Trial outcome from per-step event flags [T] (counted only on running steps).

    ``success``: reached the goal with no collision, fall or divergence; otherwise
    exactly one failure mode, by priority collision > fall > diverged > timeout.
    """
    a = jnp.asarray(alive, bool)
    ev = lambda x: jnp.any(a & jnp.asarray(x, bool))  # noqa: E731
    col, fal = ev(collision), ev(fall)
    div = jnp.zeros((), bool) if diverged is None else ev(diverged)
    reach = ev(reached)
    success = reach & ~col & ~fal & ~div
    collision_ = col
    fall_ = fal & ~col
    div_ = div & ~col & ~fal
    timeout = ~success & ~col & ~fal & ~div
    return {"success": success, "collision": collision_, "fall": fall_, "diverged": div_,
            "timeout": timeout}


def trial_metrics(d_obs, xy, vel, alive, dt, reached, collision, fall, diverged=None,
                  start_xy=None) -> dict:
    """Every metric of :data:`METRIC_NAMES` for one trial (f32 / bool scalars)."""
    out = outcome(alive, reached, collision, fall, diverged)
    am, ax = approach_speed(d_obs, alive, dt)
    out.update(
        time_unsafe=time_unsafe(d_obs, alive, dt),
        time_uncomfortable=time_uncomfortable(d_obs, alive, dt),
        min_d_obs=min_d_obs(d_obs, alive),
        episode_time=episode_time(alive, dt),
        time_to_goal=time_to_goal(alive, out["success"], dt),
        path_length=path_length(xy, alive, start_xy),
        mean_speed=mean_speed(xy, alive, dt, start_xy),
        approach_speed_mean=am, approach_speed_max=ax,
        accel_rms=accel_rms(vel, alive, dt), jerk_rms=jerk_rms(vel, alive, dt))
    return out


@struct.dataclass
class Trajectory:
    """One trial's per-step record (leading [T]; batched trials add a leading axis).

    Written by the MJX rollout (:mod:`shc.evaluate`) and the kinematic one
    (:mod:`shc.scripted`) alike, so both feed the same :func:`trial_metrics`.
    """

    d_obs: jax.Array  # f32 [T]
    xy: jax.Array  # f32 [T, 2]
    vel: jax.Array  # f32 [T, 3]
    alive: jax.Array  # bool [T]
    reached: jax.Array  # bool [T]
    collision: jax.Array  # bool [T]
    fall: jax.Array  # bool [T]
    diverged: jax.Array  # bool [T]
    start_xy: jax.Array  # f32 [2]


def trajectory_metrics(traj: Trajectory, dt) -> dict:
    """:func:`trial_metrics` of one :class:`Trajectory`."""
    return trial_metrics(traj.d_obs, traj.xy, traj.vel, traj.alive, dt, traj.reached,
                         traj.collision, traj.fall, traj.diverged, start_xy=traj.start_xy)
