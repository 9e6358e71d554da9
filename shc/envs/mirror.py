"""Left-right mirror symmetry of the G1 and of the navigation observations.

The world reflected in the robot's sagittal plane (``y -> -y`` of the base / heading frame)
is as valid a world as the original; a policy that solves one should solve the other with
the mirrored actions. This module holds the maps that the symmetry loss
(``agent.mirror_coef``, :func:`shc.agents.losses.mirror_loss`) needs:

* joints: the reflection ``S = diag(1, -1, 1)`` takes a rotation about axis ``a`` by ``q`` to
  the rotation about ``-S a`` by ``q`` (a reflection conjugates rotations with a sign,
  ``det S = -1``). So joint ``j`` maps to its partner ``j'`` (``left_`` <-> ``right_`` in the
  name, itself without one) with sign ``(-S a_j) . a_j'``: +1 for pitch axes (y), -1 for roll
  (x) and yaw (z) axes. Taken from the model's joint axes and names (:func:`joint_mirror`);
  ``tests/test_mirror.py`` checks it against MuJoCo's forward kinematics (every body of the
  mirrored pose sits at the reflection of its partner).
* the free joint: position ``(x, -y, z)``, orientation ``S R S`` (quaternion
  ``(w, -x, y, -z)``), linear velocity ``(x, -y, z)``, body-frame angular velocity
  ``(-x, y, -z)`` (an axial vector: ``-S w``).
* the proprioceptive frame of :mod:`shc.envs.nav` (``4 * NU + 13`` values: joint positions,
  velocities, accelerations, previous action, base linear velocity, base angular velocity,
  gravity in the base frame, base height, command ``(vx, vy, wz)``): :func:`proprio_mirror`
  as a permutation and a sign per entry.
* the LiDAR points in the sensor frame: ``(x, -y, z)``. The G1's sensor is mounted on the
  torso's sagittal plane (``y`` offset 0.03 mm) with roll pi and a pitch, both of which keep
  the sensor's xz plane on the torso's, so the reflection is ``y -> -y`` in the sensor frame
  too. The Mid-360 pattern is not itself symmetric ray by ray: the mirrored cloud is the
  mirrored world scanned with every azimuth negated, a pattern of the same coverage and
  density that the policy never saw as such; the set encoder (pooling over points) does not
  see the points' order.

The privileged critic inputs are not mirrored: only the actor enters the symmetry loss.
"""

from __future__ import annotations

from typing import Mapping, Sequence

import flax.struct
import jax
import jax.numpy as jnp
import numpy as np

REFLECT = np.array([1.0, -1.0, 1.0])      # a polar vector (position, velocity, gravity)
REFLECT_AXIAL = np.array([-1.0, 1.0, -1.0])  # an axial vector (angular velocity): -S w


def partner_name(name: str) -> str:
    """``left_x`` <-> ``right_x``; a name with neither prefix is its own partner."""
    for a, b in (("left_", "right_"), ("right_", "left_")):
        if name.startswith(a):
            return b + name[len(a):]
    return name


def joint_mirror(names: Sequence[str], axes: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Permutation and signs of the mirror on a vector of hinge joints.

    Args:
      names: the joints' names, in vector order.
      axes: f [n, 3] their (unit) axes in their bodies' frames.
    Returns:
      (perm i32 [n], sign f32 [n]) with ``mirrored[i] = sign[i] * x[perm[i]]``.
    Raises:
      ValueError: a joint without a partner, or an axis whose reflection is not (up to sign)
        its partner's axis (the model is not left-right symmetric there).
    """
    index = {n: i for i, n in enumerate(names)}
    axes = np.asarray(axes, np.float64)
    perm = np.zeros(len(names), np.int32)
    sign = np.zeros(len(names), np.float32)
    for i, n in enumerate(names):
        p = partner_name(n)
        if p not in index:
            raise ValueError(f"joint {n!r} has no mirror partner {p!r}")
        j = index[p]
        s = float(np.dot(-REFLECT * axes[j], axes[i]))
        if abs(abs(s) - 1.0) > 1e-6:
            raise ValueError(f"joints {n!r} and {p!r}: the reflected axis {(-REFLECT * axes[j])}"
                             f" is not +-{axes[i]} (not mirror-symmetric)")
        perm[i], sign[i] = j, np.sign(s)
    return perm, sign


def model_joint_mirror(model) -> tuple[np.ndarray, np.ndarray]:
    """:func:`joint_mirror` of the model's actuated joints, in actuator order."""
    import mujoco
    jnt = np.asarray(model.actuator_trnid[:, 0])
    names = [mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_JOINT, int(j)) for j in jnt]
    return joint_mirror(names, model.jnt_axis[jnt])


def proprio_mirror(joint_perm: np.ndarray, joint_sign: np.ndarray
                   ) -> tuple[np.ndarray, np.ndarray]:
    """(perm, sign) over one proprioceptive frame of :mod:`shc.envs.nav` (``4 NU + 13``)."""
    nu = len(joint_perm)
    perm, sign = [], []
    for block in range(4):  # joint positions, velocities, accelerations, previous action
        perm.append(block * nu + joint_perm)
        sign.append(joint_sign)
    o = 4 * nu
    for vec in (REFLECT, REFLECT_AXIAL, REFLECT):  # lin. velocity, ang. velocity, gravity
        perm.append(o + np.arange(3))
        sign.append(vec)
        o += 3
    perm.append(np.array([o]))          # base height
    sign.append(np.ones(1))
    perm.append(o + 1 + np.arange(3))   # command (vx, vy, wz): a polar xy, an axial z
    sign.append(np.array([1.0, -1.0, -1.0]))
    return (np.concatenate(perm).astype(np.int32),
            np.concatenate(sign).astype(np.float32))


@flax.struct.dataclass
class MirrorSpec:
    """The mirror on the actor's inputs and outputs (arrays; a pytree)."""
    proprio_perm: jax.Array  # i32 [P]
    proprio_sign: jax.Array  # f32 [P]
    action_perm: jax.Array   # i32 [A]
    action_sign: jax.Array   # f32 [A]


def make_spec(joint_perm, joint_sign) -> MirrorSpec:
    pp, ps = proprio_mirror(np.asarray(joint_perm), np.asarray(joint_sign))
    return MirrorSpec(proprio_perm=jnp.asarray(pp), proprio_sign=jnp.asarray(ps),
                      action_perm=jnp.asarray(joint_perm, jnp.int32),
                      action_sign=jnp.asarray(joint_sign, jnp.float32))


def mirror_action(spec: MirrorSpec, a: jax.Array) -> jax.Array:
    """a [..., A] -> the mirrored action [..., A]."""
    return jnp.take(a, spec.action_perm, axis=-1) * spec.action_sign


def mirror_obs(spec: MirrorSpec, obs: Mapping[str, jax.Array]) -> dict:
    """The actor's observations of the mirrored world (raw, before normalization).

    ``proprio`` [..., H, P] is permuted and signed frame by frame, ``lidar`` [..., N, 3] has
    its y negated, every other key (``lidar_mask``, ``privileged``) is passed unchanged.
    """
    out = dict(obs)
    out["proprio"] = jnp.take(obs["proprio"], spec.proprio_perm, axis=-1) * spec.proprio_sign
    if "lidar" in obs:
        out["lidar"] = obs["lidar"] * jnp.asarray(REFLECT, obs["lidar"].dtype)
    return out


def mirror_obstacles(o):
    """An obstacle layout (:class:`shc.envs.obstacles.Obstacles`, any leading axes) reflected
    ``y -> -y``: positions and velocities, yaws negated."""
    flip = jnp.asarray(REFLECT, o.pos.dtype)
    return o.replace(pos=o.pos * flip, vel=o.vel * flip, yaw=-o.yaw)


def mirror_free_joint(qpos: np.ndarray, qvel: np.ndarray, joint_perm, joint_sign
                      ) -> tuple[np.ndarray, np.ndarray]:
    """(qpos, qvel) of a floating-base robot (free joint first) -> its mirror image."""
    qpos, qvel = np.asarray(qpos), np.asarray(qvel)
    q = qpos.copy()
    q[:3] = qpos[:3] * REFLECT
    w, x, y, z = qpos[3:7]
    q[3:7] = (w, -x, y, -z)  # S R S for R from (w, x, y, z)
    q[7:] = qpos[7:][joint_perm] * joint_sign
    v = qvel.copy()
    v[:3] = qvel[:3] * REFLECT
    v[3:6] = qvel[3:6] * REFLECT_AXIAL
    v[6:] = qvel[6:][joint_perm] * joint_sign
    return q, v
