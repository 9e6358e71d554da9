"""Obstacle layouts: a fixed number of typed slots, as arrays.

Every obstacle is *vertical*: boxes rotate about the world z axis only (``yaw``),
capsules and cylinders stand upright, spheres are spheres. This keeps the
robot-obstacle distance ``D_obs`` (see :mod:`shc.envs.geometry`) exact and cheap.

Sizes follow MuJoCo's conventions:

=========  =====================================================
kind       size
=========  =====================================================
box        (half x, half y, half z)
capsule    (radius, half length of the core segment, unused)
cylinder   (radius, half height, unused)
sphere     (radius, unused, unused)
=========  =====================================================

A slot's kind is fixed when the scene is compiled (``slot_kinds``); layouts choose
pose, size, velocity and whether the slot is used. Unused slots park at
``PARK_POS`` and are ignored by every distance, cost and ray.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

BOX, CAPSULE, CYLINDER, SPHERE = 0, 1, 2, 3
KIND_NAMES = {BOX: "box", CAPSULE: "capsule", CYLINDER: "cylinder", SPHERE: "sphere"}
# Default slots: walls/platforms/pillars (boxes), people and poles (capsules),
# round pillars (cylinders), hanging clutter (spheres).
DEFAULT_SLOTS = (BOX,) * 6 + (CAPSULE,) * 6 + (CYLINDER,) * 2 + (SPHERE,) * 2
DEFAULT_SIZE = {BOX: (0.2, 0.2, 0.5), CAPSULE: (0.25, 0.6, 0.0),
                CYLINDER: (0.2, 0.8, 0.0), SPHERE: (0.2, 0.0, 0.0)}
PARK_POS = (100.0, 100.0, -50.0)


@struct.dataclass
class Obstacles:
    """A layout of K obstacle slots (one environment; vmap for many).

    Attributes:
      kind: i32 [K] slot kind (BOX, CAPSULE, CYLINDER, SPHERE), fixed per scene.
      pos: f32 [K, 3] centre in the world frame.
      yaw: f32 [K] rotation about world z (boxes; ignored by round shapes).
      size: f32 [K, 3] MuJoCo-style size (see module doc).
      vel: f32 [K, 3] world velocity (dynamic agents; 0 for static obstacles).
      active: bool [K] slot in use.
      human: bool [K] the obstacle is a person (proxemic comfort uses these).
    """

    kind: jax.Array
    pos: jax.Array
    yaw: jax.Array
    size: jax.Array
    vel: jax.Array
    active: jax.Array
    human: jax.Array

    @property
    def num_slots(self) -> int:
        return self.kind.shape[-1]


def empty(slot_kinds=DEFAULT_SLOTS) -> Obstacles:
    """All slots parked and inactive."""
    k = len(slot_kinds)
    return Obstacles(
        kind=jnp.asarray(np.array(slot_kinds, dtype=np.int32)),
        pos=jnp.broadcast_to(jnp.asarray(PARK_POS, jnp.float32), (k, 3)),
        yaw=jnp.zeros((k,), jnp.float32),
        size=jnp.asarray(np.array([DEFAULT_SIZE[s] for s in slot_kinds], np.float32)),
        vel=jnp.zeros((k, 3), jnp.float32),
        active=jnp.zeros((k,), bool),
        human=jnp.zeros((k,), bool),
    )


def advance(obs: Obstacles, dt: float) -> Obstacles:
    """Moves active obstacles by ``vel * dt`` (constant-velocity agents)."""
    return obs.replace(pos=obs.pos + jnp.where(obs.active[:, None], obs.vel * dt, 0.0))


def parked_pos(obs: Obstacles) -> jax.Array:
    """Positions with inactive slots moved to ``PARK_POS`` (for mocap bodies)."""
    return jnp.where(obs.active[:, None], obs.pos, jnp.asarray(PARK_POS, jnp.float32))


def yaw_quat(yaw: jax.Array) -> jax.Array:
    """[..., 4] MuJoCo quaternions (w, x, y, z) of rotations about z."""
    return jnp.stack([jnp.cos(yaw / 2), jnp.zeros_like(yaw), jnp.zeros_like(yaw),
                      jnp.sin(yaw / 2)], axis=-1)


def yaw_mat(yaw: jax.Array) -> jax.Array:
    """[..., 3, 3] rotation matrices about z."""
    c, s = jnp.cos(yaw), jnp.sin(yaw)
    z, o = jnp.zeros_like(yaw), jnp.ones_like(yaw)
    return jnp.stack([jnp.stack([c, -s, z], -1), jnp.stack([s, c, z], -1),
                      jnp.stack([z, z, o], -1)], -2)
