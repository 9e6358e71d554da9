"""Scripted reference controllers, rolled out *kinematically* (no MJX physics).

A humanoid needs a learned policy to turn a velocity into joint targets, so the
scripted references drive the base directly: each control step the base moves by
a planned horizontal velocity (joints held at the default pose, base height
fixed), on the same layouts (:mod:`shc.envs.scenarios`), with the same ``D_obs``
(:mod:`shc.envs.geometry`, from the robot's vertical axis), the same goal rule
(:func:`shc.envs.commands.goal_command`) and the same metrics
(:mod:`shc.metrics`) as the MJX evaluation. They sanity-check scenarios, the
sweep and its metrics without a trained policy.

Planners (:data:`PLANNERS`):

* ``blind``: follows the goal rule (straight to the goal at the evaluation goal
  speed), ignoring obstacles.
* ``potential_field``: the goal rule's velocity plus a repulsive field from every
  obstacle within ``influence`` (gain ``repulsion * (1/c - 1/c0)``, ``c`` the
  clearance ``D_obs - body_radius``) with a tangential (vortex) share that turns
  towards the goal side (or, with the goal straight behind the obstacle, away from
  its centre; that choice is remembered per obstacle while it is near), evaluated
  at the obstacles' current and predicted (``horizon`` s ahead, constant velocity)
  positions; then a velocity-obstacle /
  discrete-CBF filter: for every obstacle, the relative velocity along its normal
  must satisfy ``(v - v_obs) . eta >= -cbf_gamma (D_obs - safe_distance)``
  (projected in turn, 3 passes). The velocity before the filter is capped at
  ``max_speed`` and its change at ``max_accel``; the filter comes last (safety
  first), so where a constraint needs it (inside ``safe_distance``, or an obstacle
  coming faster) its result exceeds those caps.

Kinematic episode rules (:func:`kinematic_rollout`): the robot is a vertical
cylinder of radius ``body_radius`` around its axis, so a *collision* is
``D_obs < body_radius``; it never falls; it reaches the goal within the env's
``goal_radius``; it times out at the scenario's step limit.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import ml_collections

from shc import metrics as metrics_lib
from shc.envs import commands as cmd_lib
from shc.envs import geometry
from shc.envs import obstacles as obs_lib

PLANNERS = ("potential_field", "blind")


def default_config() -> ml_collections.ConfigDict:
    c = ml_collections.ConfigDict()
    c.body_radius = 0.25  # m: collision when D_obs < body_radius (G1 half width, arms in)
    c.max_speed = 1.0  # m/s
    c.max_accel = 2.0  # m/s^2
    c.influence = 1.4  # m: obstacles with D_obs below this repel
    c.repulsion = 0.25  # gain of the repulsive field (m^2/s)
    c.max_repulsion = 2.0  # m/s cap per obstacle
    c.vortex = 1.5  # tangential share of the repulsion
    c.goal_side_threshold = 0.3  # |cos| above which the vortex turns towards the goal side
    c.side_memory = 0.3  # m beyond ``influence`` before a circulation choice is forgotten
    c.safe_distance = 0.45  # m: the CBF filter keeps D_obs above this
    c.cbf_gamma = 2.0  # 1/s
    c.horizon = 1.0  # s: look-ahead for moving obstacles
    c.filter_passes = 3
    return c


def _perp(v):
    return jnp.stack([-v[..., 1], v[..., 0]], -1)


def _clip_norm(v, m):
    n = jnp.linalg.norm(v)
    return v * jnp.minimum(1.0, m / jnp.maximum(n, 1e-9))


def goal_velocity(pos, yaw, goal, speed):
    """The goal rule as a world-frame velocity [2] and yaw rate []."""
    cmd = cmd_lib.goal_command(pos, yaw, goal, speed)
    c, s = jnp.cos(yaw), jnp.sin(yaw)
    v = jnp.stack([c * cmd[0] - s * cmd[1], s * cmd[0] + c * cmd[1]])
    return v, cmd[2]


def _repulsion(cfg, pos, v_att, o, axis_z, side):
    z0, z1 = jnp.asarray(axis_z[0]), jnp.asarray(axis_z[1])
    dist, normal, _ = geometry.segment_distance(pos, z0, z1, o)
    n_xy = normal[:, :2]
    nn = jnp.linalg.norm(n_xy, axis=-1)
    n_xy = n_xy / jnp.maximum(nn, 1e-6)[:, None]
    horiz = nn > 1e-3  # obstacles straight above/below the axis push nothing sideways
    clear = jnp.maximum(dist - cfg.body_radius, 0.05)
    c0 = cfg.influence - cfg.body_radius
    w = cfg.repulsion * jnp.maximum(0.0, 1.0 / clear - 1.0 / c0)
    w = jnp.minimum(w, cfg.max_repulsion) * horiz * (dist < cfg.influence)
    tang = _perp(n_xy)
    # Which way to circulate: towards the goal side when the goal clearly lies to one
    # side (e.g. along a wall). With the goal (nearly) straight behind the obstacle, away
    # from the obstacle's centre -- the nearer way round -- and that choice is kept
    # (``side``, +-1; 0 = undecided) until the obstacle is left behind, so sliding
    # along a face never flips it (a flipping choice traps the robot in front of the
    # middle of a wide obstacle).
    goal_side = jnp.sum(tang * v_att[None], -1) / jnp.maximum(jnp.linalg.norm(v_att), 1e-6)
    centre_side = jnp.sum(tang * (pos[None] - o.pos[:, :2]), -1)
    ambiguous = jnp.abs(goal_side) <= cfg.goal_side_threshold
    held = jnp.where(side != 0, side, jnp.where(centre_side >= 0.0, 1.0, -1.0))
    sgn = jnp.where(ambiguous, held, jnp.where(goal_side >= 0.0, 1.0, -1.0))
    new_side = jnp.where((dist < cfg.influence) & ambiguous, sgn,
                         jnp.where(dist > cfg.influence + cfg.side_memory, 0.0, side))
    rep = w[:, None] * (n_xy + cfg.vortex * sgn[:, None] * tang)  # [K, 2] per slot
    return rep, dist, n_xy, new_side


def init_memory(o: obs_lib.Obstacles) -> jax.Array:
    """The potential-field planner's per-slot circulation memory (all undecided)."""
    return jnp.zeros(o.kind.shape, jnp.float32)


def plan_velocity(planner: str, cfg, pos, yaw, vel, goal, o: obs_lib.Obstacles, speed,
                  axis_z, dt, memory):
    """Planned world velocity [2], yaw rate [] and the planner memory for one step."""
    if planner not in PLANNERS:
        raise ValueError(f"unknown scripted planner {planner!r}; known: {', '.join(PLANNERS)}")
    v_att, wz_goal = goal_velocity(pos, yaw, goal, speed)
    if planner == "blind":
        v = vel + _clip_norm(v_att - vel, cfg.max_accel * dt)
        return v, wz_goal, memory
    rep_now, dist, n_xy, memory_now = _repulsion(cfg, pos, v_att, o, axis_z, memory)
    rep_pred, _, _, _ = _repulsion(cfg, pos, v_att, obs_lib.advance(o, cfg.horizon), axis_z,
                                   memory)
    # the look-ahead counts for the moving slots only (a static one is where it is now)
    moving = o.active & (jnp.linalg.norm(o.vel, axis=-1) > 1e-3)
    rep = jnp.sum(rep_now, 0) + jnp.sum(jnp.where(moving[:, None], rep_pred, 0.0), 0)
    v_nom = _clip_norm(v_att + rep, cfg.max_speed)
    v = vel + _clip_norm(v_nom - vel, cfg.max_accel * dt)
    v = _clip_norm(v, cfg.max_speed)
    # Velocity-obstacle / discrete CBF filter, obstacle by obstacle.
    v_obs = jnp.where(o.active[:, None], o.vel[:, :2], 0.0)
    relevant = dist < cfg.influence
    need = -cfg.cbf_gamma * (dist - cfg.safe_distance)
    num = o.num_slots

    def project(i, v):
        k = i % num
        have = jnp.dot(v - v_obs[k], n_xy[k])
        return v + jnp.where(relevant[k] & (have < need[k]), need[k] - have, 0.0) * n_xy[k]

    v = jax.lax.fori_loop(0, cfg.filter_passes * num, project, v)  # last: see module doc
    heading = jnp.arctan2(v[1], v[0])
    err = jnp.arctan2(jnp.sin(heading - yaw), jnp.cos(heading - yaw))
    wz = jnp.where(jnp.linalg.norm(v) > 0.1, jnp.clip(1.5 * err, -1.0, 1.0), wz_goal)
    return v, wz, memory_now


def kinematic_rollout(planner: str, cfg, layout, limit, num_steps: int, *, dt: float,
                      speed, axis_z=(0.0, 1.3), goal_radius: float = 0.5
                      ) -> metrics_lib.Trajectory:
    """One kinematic trial (see module doc): ``lax.scan`` over ``num_steps`` steps;
    steps at or after ``limit`` (or after the episode ended) are not alive and
    leave the state frozen. Returns the per-step :class:`shc.metrics.Trajectory`."""
    z0, z1 = jnp.asarray(axis_z[0]), jnp.asarray(axis_z[1])
    d0 = jnp.min(geometry.segment_distance(layout.start[:2], z0, z1, layout.obstacles)[0])
    init = (layout.start[:2], layout.start[2], jnp.zeros(2), layout.obstacles,
            jnp.minimum(d0, 10.0), init_memory(layout.obstacles), jnp.zeros((), bool))

    def body(carry, t):
        pos, yaw, vel, o, d_prev, mem, done = carry
        alive = ~done & (t < limit)
        v, wz, n_mem = plan_velocity(planner, cfg, pos, yaw, vel, layout.goal, o, speed,
                                     axis_z, dt, mem)
        n_pos, n_yaw = pos + v * dt, yaw + wz * dt
        n_o = obs_lib.advance(o, dt)
        dist, _, _ = geometry.segment_distance(n_pos, z0, z1, n_o)
        d_obs = jnp.minimum(jnp.min(dist), 10.0)
        collision = d_obs < cfg.body_radius
        reached = (jnp.linalg.norm(n_pos - layout.goal) < goal_radius) & ~collision
        def keep(new, old):
            return jax.tree.map(lambda a, b: jnp.where(alive, a, b), new, old)
        pos, yaw, vel, o, d_obs, mem = keep((n_pos, n_yaw, v, n_o, d_obs, n_mem),
                                            (pos, yaw, vel, o, d_prev, mem))
        done = done | (alive & (collision | reached))
        rec = dict(d_obs=d_obs, xy=pos,
                   vel=jnp.concatenate([vel, jnp.zeros(1)]), alive=alive,
                   reached=alive & reached, collision=alive & collision,
                   fall=jnp.zeros((), bool), diverged=jnp.zeros((), bool))
        return (pos, yaw, vel, o, d_obs, mem, done), rec

    _, rec = jax.lax.scan(body, init, jnp.arange(num_steps))
    return metrics_lib.Trajectory(start_xy=layout.start[:2], **rec)
