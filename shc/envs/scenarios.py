"""Obstacle layouts: pure functions from a key to (obstacles, start, goal).

``training_layout`` is the randomized training distribution: obstacles of every
kind scattered around the straight path from start to goal (static boxes,
suspended platforms, pillars, hanging spheres, and people walking across or
against the path), with a ``difficulty`` in [0, 1] that scales how many slots
are used and how fast people walk, plus a share of obstacle-free joystick
episodes.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import ml_collections
from flax import struct

from shc.envs import obstacles as obs_lib


@struct.dataclass
class Layout:
    obstacles: obs_lib.Obstacles
    start: jax.Array  # [3] x, y, yaw
    goal: jax.Array  # [2]
    joystick: jax.Array  # bool: obstacle-free episode with random joystick commands


def default_training_config() -> ml_collections.ConfigDict:
    c = ml_collections.ConfigDict()
    c.joystick_prob = 0.25
    c.goal_distance = (4.0, 7.0)
    c.fill_prob = 0.6  # probability a slot is used at difficulty 1
    c.lateral_std = 0.7
    c.clear_radius = 1.2  # no obstacle within this distance of the start or the goal
    c.human_speed = (0.4, 1.2)
    c.dynamic_prob = 0.6
    c.suspended_prob = 0.25
    return c


def _u(key, lo, hi, shape=()):
    return jax.random.uniform(key, shape, minval=lo, maxval=hi)


def random_obstacles(key, slot_kinds, start_xy, goal_xy, cfg, difficulty):
    """Obstacles around the segment start -> goal (see module doc)."""
    o = obs_lib.empty(slot_kinds)
    k = len(slot_kinds)
    ks = jax.random.split(key, 12)
    kind = o.kind
    path = goal_xy - start_xy
    length = jnp.linalg.norm(path)
    along = path / jnp.maximum(length, 1e-6)
    perp = jnp.array([-along[1], along[0]])
    t = _u(ks[0], 0.15, 0.9, (k,)) * length
    lat = cfg.lateral_std * jax.random.normal(ks[1], (k,))
    xy = start_xy[None] + t[:, None] * along[None] + lat[:, None] * perp[None]

    is_box, is_cap = kind == obs_lib.BOX, kind == obs_lib.CAPSULE
    is_cyl, is_sph = kind == obs_lib.CYLINDER, kind == obs_lib.SPHERE
    # Boxes: standing blocks/walls, or suspended platforms (bottom between knee and head).
    bx = _u(ks[2], 0.1, 0.5, (k, 2))
    suspended = jax.random.bernoulli(ks[3], cfg.suspended_prob, (k,)) & is_box
    bz_stand = _u(ks[4], 0.3, 1.0, (k,))
    bz_thin = _u(ks[4], 0.05, 0.15, (k,))
    bottom = _u(ks[5], 0.6, 1.1, (k,))
    box_hz = jnp.where(suspended, bz_thin, bz_stand)
    box_z = jnp.where(suspended, bottom + bz_thin, bz_stand)
    # People: capsules standing on the floor.
    r_cap = _u(ks[6], 0.2, 0.3, (k,))
    hl_cap = _u(ks[6], 0.45, 0.6, (k,))
    # Pillars and hanging spheres.
    r_cyl = _u(ks[7], 0.1, 0.4, (k,))
    hz_cyl = _u(ks[7], 0.5, 1.0, (k,))
    r_sph = _u(ks[8], 0.1, 0.3, (k,))
    z_sph = _u(ks[8], 0.4, 1.5, (k,))

    size = jnp.where(is_box[:, None], jnp.concatenate([bx, box_hz[:, None]], -1),
           jnp.where(is_cap[:, None], jnp.stack([r_cap, hl_cap, jnp.zeros(k)], -1),
           jnp.where(is_cyl[:, None], jnp.stack([r_cyl, hz_cyl, jnp.zeros(k)], -1),
                     jnp.stack([r_sph, jnp.zeros(k), jnp.zeros(k)], -1))))
    z = jnp.where(is_box, box_z, jnp.where(is_cap, hl_cap + r_cap,
                  jnp.where(is_cyl, hz_cyl, z_sph)))
    pos = jnp.concatenate([xy, z[:, None]], -1)
    yaw = _u(ks[9], -jnp.pi, jnp.pi, (k,))

    # People walk across or against the path at a difficulty-scaled speed.
    moving = jax.random.bernoulli(ks[10], cfg.dynamic_prob, (k,)) & is_cap
    heading = _u(ks[11], -jnp.pi, jnp.pi, (k,))
    speed = _u(jax.random.fold_in(key, 1), cfg.human_speed[0], cfg.human_speed[1], (k,))
    speed = speed * jnp.clip(difficulty, 0.0, 1.0)
    vel = jnp.stack([jnp.cos(heading), jnp.sin(heading), jnp.zeros(k)], -1) * speed[:, None]
    vel = jnp.where(moving[:, None], vel, 0.0)
    # Start moving agents back along their heading so they cross the path mid-episode.
    pos = pos - jnp.where(moving[:, None], vel * 3.0, 0.0)

    active = jax.random.bernoulli(jax.random.fold_in(key, 2),
                                  cfg.fill_prob * jnp.clip(difficulty, 0.0, 1.0), (k,))
    d_start = jnp.linalg.norm(pos[:, :2] - start_xy[None], axis=-1)
    d_goal = jnp.linalg.norm(pos[:, :2] - goal_xy[None], axis=-1)
    active = active & (d_start > cfg.clear_radius) & (d_goal > cfg.clear_radius)
    return o.replace(pos=pos, yaw=yaw, size=size, vel=vel, active=active, human=is_cap)


def training_layout(key, slot_kinds, cfg, difficulty) -> Layout:
    """One training episode's layout (robot starts at the origin, random heading)."""
    k_yaw, k_dist, k_dir, k_obs, k_joy = jax.random.split(key, 5)
    yaw = _u(k_yaw, -jnp.pi, jnp.pi)
    dist = _u(k_dist, cfg.goal_distance[0], cfg.goal_distance[1])
    direction = yaw + _u(k_dir, -0.5, 0.5)
    start = jnp.zeros(2)
    goal = start + dist * jnp.array([jnp.cos(direction), jnp.sin(direction)])
    joystick = jax.random.bernoulli(k_joy, cfg.joystick_prob)
    o = random_obstacles(k_obs, slot_kinds, start, goal, cfg, difficulty)
    o = o.replace(active=o.active & ~joystick)
    return Layout(obstacles=o, start=jnp.array([start[0], start[1], yaw]), goal=goal,
                  joystick=joystick)
