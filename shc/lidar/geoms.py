"""Primitive geometry arrays consumed by the ray caster.

A :class:`Geoms` is a plain struct of arrays (a JAX pytree): one entry per geom,
MuJoCo conventions throughout, so that arrays taken straight from ``mjData`` /
``mjx.Data`` can be used unchanged.

* ``type``  int32 [G]       mjtGeom codes (PLANE=0, SPHERE=2, CAPSULE=3, CYLINDER=5, BOX=6)
* ``pos``   f32   [G, 3]    geom centre in world frame (``geom_xpos``)
* ``mat``   f32   [G, 3, 3] orientation, ``world_vec = mat @ local_vec`` (``geom_xmat``)
* ``size``  f32   [G, 3]    MuJoCo ``geom_size``: sphere (r), capsule (r, half-length along
  local z), cylinder (r, half-length along local z), box (half-extents); plane: local z is the
  normal, ``size[0]``/``size[1]`` > 0 clip it to a rectangle of those half-extents exactly as
  MuJoCo's ray caster does, ``<= 0`` means infinite along that axis.
* ``valid`` bool  [G]       geoms with ``valid == False`` are never hit (padding / disabled)

Leading batch axes (e.g. one set of geoms per environment) are allowed; the ray caster is
written for a single set and is ``jax.vmap``-ed over the batch.
"""

from __future__ import annotations

from typing import Sequence

import flax.struct
import jax.numpy as jnp
import numpy as np

# mjtGeom codes (kept here so that shc.lidar does not need mujoco at import time).
PLANE = 0
SPHERE = 2
CAPSULE = 3
CYLINDER = 5
BOX = 6
SUPPORTED_TYPES = (PLANE, SPHERE, CAPSULE, CYLINDER, BOX)
_TYPE_NAMES = {PLANE: "plane", SPHERE: "sphere", CAPSULE: "capsule", CYLINDER: "cylinder", BOX: "box"}


@flax.struct.dataclass
class Geoms:
  """Struct of arrays describing G primitive geoms (see module docstring)."""

  type: jnp.ndarray  # int32 [..., G]
  pos: jnp.ndarray  # f32 [..., G, 3]
  mat: jnp.ndarray  # f32 [..., G, 3, 3]
  size: jnp.ndarray  # f32 [..., G, 3]
  valid: jnp.ndarray  # bool [..., G]

  @property
  def num(self) -> int:
    """Number of geoms G (the last axis of ``type``)."""
    return self.type.shape[-1]

  # ------------------------------------------------------------------ constructors
  @classmethod
  def create(cls, type, pos, mat=None, size=None, valid=None, xp=jnp) -> "Geoms":  # noqa: A002
    """Builds a ``Geoms`` with dtype normalisation and defaults.

    ``mat`` defaults to identity, ``size`` to zeros, ``valid`` to all-true. ``mat`` may also
    be given flat as [..., G, 9] (MuJoCo's row-major ``xmat``). ``xp`` selects numpy or
    jax.numpy for the resulting arrays (``jnp`` by default; works inside ``jit``).
    """
    type_ = xp.asarray(type, dtype=xp.int32)
    pos = xp.asarray(pos, dtype=xp.float32)
    batch = type_.shape
    if mat is None:
      mat = xp.broadcast_to(xp.eye(3, dtype=xp.float32), batch + (3, 3))
    mat = xp.asarray(mat, dtype=xp.float32)
    if mat.shape[-1] == 9:
      mat = mat.reshape(mat.shape[:-1] + (3, 3))
    if size is None:
      size = xp.zeros(batch + (3,), xp.float32)
    size = xp.asarray(size, dtype=xp.float32)
    if valid is None:
      valid = xp.ones(batch, dtype=bool)
    valid = xp.asarray(valid, dtype=bool)
    return cls(type=type_, pos=pos, mat=mat, size=size, valid=valid)

  @classmethod
  def from_mj(cls, model, data, geom_ids: Sequence[int] | np.ndarray | None = None) -> "Geoms":
    """Numpy ``Geoms`` from C MuJoCo ``MjModel``/``MjData`` (after kinematics).

    ``geom_ids`` selects (and orders) the geoms; index ``i`` of the result is MuJoCo geom
    ``geom_ids[i]``. Defaults to all geoms. Raises ``ValueError`` for unsupported geom types
    (mesh, hfield, ellipsoid, sdf).
    """
    ids = np.arange(model.ngeom) if geom_ids is None else np.asarray(geom_ids, dtype=np.int64)
    types = np.asarray(model.geom_type)[ids]
    _check_types(types, ids)
    return cls.create(
        type=types.astype(np.int32),
        pos=np.asarray(data.geom_xpos)[ids],
        mat=np.asarray(data.geom_xmat).reshape(-1, 3, 3)[ids],
        size=np.asarray(model.geom_size)[ids],
        xp=np,
    )

  @classmethod
  def from_mjx(cls, model, data, geom_ids: Sequence[int] | np.ndarray) -> "Geoms":
    """``Geoms`` from an MJX (or C) model and an ``mjx.Data``; traceable inside ``jit``.

    ``geom_ids`` must be static (numpy / list) and ``model.geom_type`` concrete (it is numpy in
    MJX models); sizes (``model.geom_size``, may be traced) and poses (``data.geom_xpos`` /
    ``data.geom_xmat``) are gathered with jnp. Works on batched data (leading axes) too.
    """
    ids = np.asarray(geom_ids, dtype=np.int64)
    types = np.asarray(model.geom_type)[ids]
    _check_types(types, ids)
    xpos = jnp.asarray(data.geom_xpos)
    xmat = jnp.asarray(data.geom_xmat)
    if xmat.shape[-1] == 9:
      xmat = xmat.reshape(xmat.shape[:-1] + (3, 3))
    pos = xpos[..., ids, :]
    mat = xmat[..., ids, :, :]
    batch = pos.shape[:-1]
    return cls.create(
        type=jnp.broadcast_to(jnp.asarray(types, jnp.int32), batch),
        pos=pos,
        mat=mat,
        size=jnp.broadcast_to(jnp.asarray(model.geom_size, jnp.float32)[..., ids, :], batch + (3,)),
    )

  @staticmethod
  def concat(*geoms: "Geoms") -> "Geoms":
    """Alias of :func:`shc.lidar.geoms.concat`."""
    return concat(*geoms)

  # ------------------------------------------------------------------ utilities
  def to_jax(self) -> "Geoms":
    """Same geoms as jax arrays (no-op when they already are)."""
    return Geoms.create(self.type, self.pos, self.mat, self.size, self.valid, xp=jnp)


def _check_types(types: np.ndarray, ids: np.ndarray) -> None:
  bad = ~np.isin(types, SUPPORTED_TYPES)
  if np.any(bad):
    raise ValueError(
        f"shc.lidar supports only geom types {sorted(_TYPE_NAMES.values())}; "
        f"geoms {ids[bad].tolist()} have mjtGeom types {types[bad].tolist()}"
    )


def concat(*geoms: Geoms) -> Geoms:
  """Concatenates geom sets along the geom axis (the last axis of ``type``).

  Works for numpy and jax arrays and for batched geoms with equal leading axes; index ``i``
  of the k-th input becomes ``i + sum(num of inputs before k)``.
  """
  if not geoms:
    raise ValueError("concat needs at least one Geoms")
  if len(geoms) == 1:
    return geoms[0]
  use_np = all(isinstance(g.type, np.ndarray) for g in geoms)
  xp = np if use_np else jnp
  return Geoms(
      type=xp.concatenate([g.type for g in geoms], axis=-1),
      pos=xp.concatenate([g.pos for g in geoms], axis=-2),
      mat=xp.concatenate([g.mat for g in geoms], axis=-3),
      size=xp.concatenate([g.size for g in geoms], axis=-2),
      valid=xp.concatenate([g.valid for g in geoms], axis=-1),
  )


def ground_plane(height: float = 0.0, xp=jnp) -> Geoms:
  """A single infinite, upward-facing ground plane at ``z = height``."""
  return Geoms.create(type=[PLANE], pos=[[0.0, 0.0, height]], size=[[0.0, 0.0, 1.0]], xp=xp)
