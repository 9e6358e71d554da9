"""Analytic ray casting against oriented primitives, in pure ``jax.numpy``.

Every supported primitive is convex, so a ray ``o + t d`` meets it in one interval
``[t_in, t_out]`` (possibly empty). Each primitive's interval is built from a few shared
pieces, computed for every (ray, geom) pair with vectorised formulas and chosen by geom type
with ``jnp.where`` (no Python loop over geoms, so geom types may be traced values and differ
between environments); ``static_types=`` instead evaluates each type group with only its own
formula when the layout is fixed. The pieces:

* three slabs ``|x_k| <= h_k`` in the geom frame (box: all three; cylinder and the capsule's
  straight part: the z slab of half-height ``size[1]``),
* the infinite radial cylinder ``x^2 + y^2 <= r^2`` (cylinder, capsule),
* two spheres of radius ``r`` at ``z = +-h`` (the capsule's end caps; a sphere is the cap with
  ``h = 0``),
* the front face of a plane.

The reported distance is the smallest non-negative boundary crossing: ``t_in`` when the origin
is outside, ``t_out`` when it is inside.

Semantics (checked against ``mujoco.mj_ray`` 4.0.1, see tests/test_lidar.py):

* A ray whose origin is **inside** a sphere, capsule, cylinder or box reports the distance to
  the **exit** point (``mj_ray`` takes the smallest non-negative root/face crossing). An
  origin on the surface gives 0 when the ray points inwards or outwards.
* **Planes are one-sided**: a ray hits a plane only when it comes from the front (local +z)
  side and points towards it (``d_local_z < 0``); from behind, or parallel to it, it never
  hits. ``size[0]``/``size[1] > 0`` clip the plane to a rectangle (as ``mj_ray`` does), ``<= 0``
  leaves it infinite.
* The nearest hit over all valid geoms wins; equal distances resolve to the lowest geom index
  (as ``mj_ray``). Misses give ``dist = inf`` and ``geom_id = -1``.
* Rays are assumed to be unit length (distance = ray parameter ``t``).

Layout for XLA: with ``R`` rays and ``G`` geoms the dense method is one elementwise [R, G]
expression feeding one variadic (distance, id) min-reduction over G, which XLA fuses into a
single kernel (the [R, G] intermediates are not materialised; under ``vmap`` over E envs it
is [E, R, G] the same way). Ray directions are rotated into geom frames with explicit
multiply-adds, not ``matmul`` (whose default GPU/TPU precision may be TF32/bf16).

Measured on one H100 (jax 0.11.2, bench/lidar_bench.py scene: 16 mixed obstacles + ground,
per-env poses), ray casting only: 4096 envs x 4000 rays in 4.1 ms (dense), 3.0 ms
(``static_types``), 3.8 ms (scan); 4096 x 20000 rays in 18.5 / 11.9 / 17.2 ms. All methods
matched ``mj_ray`` there too (0 hit/id mismatches, max error 2e-5 m on the test scenes).
On CPU, ``method="scan"`` is the fastest, but XLA:CPU at ``--xla_backend_optimization_level=0``
miscompiles it for a few exactly axis-parallel rays (see tests); ``"dense"`` is the default.
"""

from __future__ import annotations

from typing import Sequence

import jax
import jax.numpy as jnp
from jax import lax
import numpy as np

from shc.lidar.geoms import BOX, CAPSULE, CYLINDER, PLANE, SPHERE, SUPPORTED_TYPES, Geoms

_INF = jnp.inf
# |component| below which a ray is treated as parallel to a slab / the plane (f32 unit rays).
_PARALLEL_EPS = 1e-12
# squared xy-norm of a local ray direction below which it is treated as parallel to the z axis
_AXIS_PARALLEL_A = 1e-10


def _slab(p, v, h):
  """Interval of t with |p + t v| <= h. p, h broadcast against v."""
  par = jnp.abs(v) < _PARALLEL_EPS
  inv = 1.0 / jnp.where(par, 1.0, v)
  t1 = (-h - p) * inv
  t2 = (h - p) * inv
  inside = jnp.abs(p) <= h
  lo = jnp.where(par, jnp.where(inside, -_INF, _INF), jnp.minimum(t1, t2))
  hi = jnp.where(par, jnp.where(inside, _INF, -_INF), jnp.maximum(t1, t2))
  return lo, hi


def _radial(px, py, pz, vx, vy, vz, r):
  """Interval of t with (px + t vx)^2 + (py + t vy)^2 <= r^2 (infinite cylinder about z).

  Rays within ~1e-5 rad of the axis (``vx^2 + vy^2 < 1e-10``) are treated as parallel to it,
  with the radial test made where the ray crosses z = 0; over a slab of half-height h the
  neglected radial drift is < 1e-5 * h, while the quadratic would be ill-conditioned there.
  """
  a = vx * vx + vy * vy
  b = px * vx + py * vy
  cz = px * vy - py * vx  # z component of p x v: a*r^2 - cz^2 is the discriminant, cancellation free
  c = px * px + py * py - r * r
  disc = a * r * r - cz * cz
  s = jnp.sqrt(jnp.maximum(disc, 0.0))
  # numerically stable roots of a t^2 + 2 b t + c = 0
  q = -(b + jnp.where(b >= 0, s, -s))
  q_safe = jnp.where(q == 0, 1.0, q)
  par = a < _AXIS_PARALLEL_A
  a_safe = jnp.where(par, 1.0, a)
  t1 = q / a_safe
  t2 = jnp.where(q == 0, -t1, c / q_safe)
  empty = disc < 0
  lo = jnp.where(empty, _INF, jnp.minimum(t1, t2))
  hi = jnp.where(empty, -_INF, jnp.maximum(t1, t2))
  # (near-)parallel: radial position where the ray crosses z = 0 (|vz| ~ 1 here)
  t0 = -pz / jnp.where(par, vz, 1.0)
  x0 = px + t0 * vx
  y0 = py + t0 * vy
  inside = x0 * x0 + y0 * y0 <= r * r
  lo = jnp.where(par, jnp.where(inside, -_INF, _INF), lo)
  hi = jnp.where(par, jnp.where(inside, _INF, -_INF), hi)
  return lo, hi


def _sphere(px, py, pz, vx, vy, vz, r):
  """Interval of t with |p + t v| <= r, v unit."""
  b = px * vx + py * vy + pz * vz
  # |p x v|^2 = |p|^2 - b^2 for unit v, computed without cancellation
  cx = py * vz - pz * vy
  cy = pz * vx - px * vz
  cz = px * vy - py * vx
  disc = r * r - (cx * cx + cy * cy + cz * cz)
  s = jnp.sqrt(jnp.maximum(disc, 0.0))
  empty = disc < 0
  lo = jnp.where(empty, _INF, -b - s)
  hi = jnp.where(empty, -_INF, -b + s)
  return lo, hi


def _canon(lo, hi):
  """Maps empty intervals (lo > hi) to (inf, -inf) so that unions by min/max stay correct."""
  empty = lo > hi
  return jnp.where(empty, _INF, lo), jnp.where(empty, -_INF, hi)


def _box_interval(size, lp, lv):
  s0, s1, s2 = size
  xlo, xhi = _slab(lp[0], lv[0], s0)
  ylo, yhi = _slab(lp[1], lv[1], s1)
  zlo, zhi = _slab(lp[2], lv[2], s2)
  return jnp.maximum(jnp.maximum(xlo, ylo), zlo), jnp.minimum(jnp.minimum(xhi, yhi), zhi)


def _cylinder_interval(size, lp, lv):
  """Finite cylinder of radius size[0], half-height size[1] (canonical empty)."""
  zlo, zhi = _slab(lp[2], lv[2], size[1])
  rlo, rhi = _radial(lp[0], lp[1], lp[2], lv[0], lv[1], lv[2], size[0])
  return _canon(jnp.maximum(rlo, zlo), jnp.minimum(rhi, zhi))


def _capsule_interval(size, lp, lv, h=None):
  """Capsule = finite cylinder U two spheres at z = +-h (convex: hull of the pieces)."""
  h = size[1] if h is None else h
  side_lo, side_hi = _cylinder_interval(size, lp, lv)
  c1lo, c1hi = _sphere(lp[0], lp[1], lp[2] - h, lv[0], lv[1], lv[2], size[0])
  c2lo, c2hi = _sphere(lp[0], lp[1], lp[2] + h, lv[0], lv[1], lv[2], size[0])
  return jnp.minimum(side_lo, jnp.minimum(c1lo, c2lo)), jnp.maximum(side_hi, jnp.maximum(c1hi, c2hi))


def _sphere_interval(size, lp, lv):
  return _sphere(lp[0], lp[1], lp[2], lv[0], lv[1], lv[2], size[0])


def _plane_dist(size, lp, lv):
  """Front-face hit distance of a (possibly rectangle-clipped) plane, inf on a miss."""
  s0, s1 = size[0], size[1]
  px, py, pz = lp
  vx, vy, vz = lv
  front = vz < -_PARALLEL_EPS
  tp = -pz / jnp.where(front, vz, -1.0)
  qx = px + tp * vx
  qy = py + tp * vy
  # nested selects rather than boolean |/& chains (XLA:CPU at -O0 has miscompiled the latter)
  in_x = jnp.where(s0 > 0, jnp.abs(qx) <= s0, True)
  in_y = jnp.where(s1 > 0, jnp.abs(qy) <= s1, True)
  ok = jnp.where(front, jnp.where(tp >= 0, jnp.where(in_x, in_y, False), False), False)
  return jnp.where(ok, tp, _INF)


def _first_crossing(lo, hi):
  """Smallest non-negative boundary crossing of [lo, hi] (inf if empty / behind)."""
  d = jnp.where(lo >= 0, lo, jnp.where(hi >= 0, hi, _INF))
  return jnp.where(lo <= hi, d, _INF)


_SOLID_INTERVAL = {
    BOX: _box_interval,
    CYLINDER: _cylinder_interval,
    CAPSULE: _capsule_interval,
    SPHERE: _sphere_interval,
}


def intersect_type(gtype: int, size, lp, lv):
  """Distance to the first crossing for geoms of one STATIC type (see :func:`intersect_local`)."""
  if gtype == PLANE:
    return _plane_dist(size, lp, lv)
  if gtype not in _SOLID_INTERVAL:
    raise ValueError(f"unsupported geom type {gtype}")
  return _first_crossing(*_SOLID_INTERVAL[gtype](size, lp, lv))


def intersect_local(gtype, size, lp, lv):
  """Distance along the ray to the first boundary crossing, in the geom's local frame.

  The geom type may be a traced array: every piece is computed and the result selected by
  type (types other than the supported ones never hit).

  Args:
    gtype: int geom type, broadcastable against the per-pair arrays.
    size: tuple (s0, s1, s2) of geom sizes, each broadcastable.
    lp: tuple (px, py, pz) ray origin in the geom frame.
    lv: tuple (vx, vy, vz) unit ray direction in the geom frame.

  Returns:
    distance (``inf`` for a miss), with the broadcast shape of the inputs.
  """
  s0, s1, s2 = size
  px, py, pz = lp
  vx, vy, vz = lv
  is_box = gtype == BOX
  is_caps = gtype == CAPSULE
  is_cyl = gtype == CYLINDER
  is_sph = gtype == SPHERE
  is_plane = gtype == PLANE

  # slabs: x/y only matter for boxes; z serves box (size[2]) and cylinder/capsule (size[1])
  xlo, xhi = _slab(px, vx, s0)
  ylo, yhi = _slab(py, vy, s1)
  zlo, zhi = _slab(pz, vz, jnp.where(is_box, s2, s1))
  box_lo = jnp.maximum(jnp.maximum(xlo, ylo), zlo)
  box_hi = jnp.minimum(jnp.minimum(xhi, yhi), zhi)

  # straight part of cylinder / capsule
  rlo, rhi = _radial(px, py, pz, vx, vy, vz, s0)
  side_lo, side_hi = _canon(jnp.maximum(rlo, zlo), jnp.minimum(rhi, zhi))

  # spheres at z = +h and z = -h (h = 0 for a sphere)
  h = jnp.where(is_caps, s1, 0.0)
  c1lo, c1hi = _sphere(px, py, pz - h, vx, vy, vz, s0)
  c2lo, c2hi = _sphere(px, py, pz + h, vx, vy, vz, s0)
  caps_lo = jnp.minimum(side_lo, jnp.minimum(c1lo, c2lo))
  caps_hi = jnp.maximum(side_hi, jnp.maximum(c1hi, c2hi))

  # nested selects only (unsupported / invalid types fall through to an empty interval)
  lo = jnp.where(is_box, box_lo, jnp.where(is_cyl, side_lo, jnp.where(is_caps, caps_lo, jnp.where(is_sph, c1lo, _INF))))
  hi = jnp.where(is_box, box_hi, jnp.where(is_cyl, side_hi, jnp.where(is_caps, caps_hi, jnp.where(is_sph, c1hi, -_INF))))
  return jnp.where(is_plane, _plane_dist(size, lp, lv), _first_crossing(lo, hi))


def _local_origin(geoms: Geoms, origin):
  """Origin in each geom frame: mat^T (o - pos), three [G] arrays (no matmul: exact f32)."""
  d = origin[None, :] - geoms.pos  # [G, 3]
  m = geoms.mat
  return tuple(m[:, 0, j] * d[:, 0] + m[:, 1, j] * d[:, 1] + m[:, 2, j] * d[:, 2] for j in range(3))


def _min_with_id(dist, ids, axis):
  """Lexicographic (dist, id) minimum along ``axis`` in one variadic reduction."""

  def comp(a, b):
    da, ia = a
    db, ib = b
    take_a = jnp.where(da < db, True, jnp.where(da == db, ia < ib, False))
    return jnp.where(take_a, da, db), jnp.where(take_a, ia, ib)

  init = (jnp.array(_INF, dist.dtype), jnp.array(jnp.iinfo(jnp.int32).max, jnp.int32))
  return lax.reduce((dist, ids), init, comp, (axis,))


def raycast(
    geoms: Geoms,
    origin: jax.Array,
    dirs: jax.Array,
    method: str = "dense",
    static_types: Sequence[int] | np.ndarray | None = None,
):
  """Casts ``R`` rays from one origin against ``G`` geoms.

  Args:
    geoms: a single (unbatched) :class:`Geoms` with G entries.
    origin: [3] ray origin (world frame).
    dirs: [R, 3] unit ray directions (world frame).
    method: ``"dense"`` evaluates all (ray, geom) pairs as [R, G] elementwise arrays and
      reduces over geoms in one variadic reduction (XLA fuses this into one kernel);
      ``"scan"`` runs a ``lax.scan`` over geoms carrying the running nearest hit ([R]
      arrays only). Results are identical.
    static_types: optional static (Python / numpy) sequence of the G geom types. When given
      (dense method only) each type group is evaluated with only its own formula instead of
      all formulas + select, which is ~2-3x less arithmetic. The caller guarantees that it
      equals ``geoms.type`` (typical: a fixed obstacle layout whose poses vary per env);
      ``geoms.type`` is then ignored.

  Returns:
    ``(dist [R] f32, geom_id [R] int32)``: distance to the nearest hit (``inf`` on a miss)
    and the index of the hit geom into ``geoms`` (``-1`` on a miss).

  Use :func:`raycast_batch` (or ``jax.vmap``) for many environments.
  """
  origin = jnp.asarray(origin, jnp.float32)
  dirs = jnp.asarray(dirs, jnp.float32)
  n_geoms = geoms.type.shape[-1]
  n_rays = dirs.shape[0]
  if n_geoms == 0:
    return jnp.full((n_rays,), _INF, jnp.float32), jnp.full((n_rays,), -1, jnp.int32)
  lp = _local_origin(geoms, origin)  # 3 x [G]
  m = geoms.mat
  size = (geoms.size[:, 0], geoms.size[:, 1], geoms.size[:, 2])

  if static_types is not None:
    if method != "dense":
      raise ValueError("static_types requires method='dense'")
    types = np.asarray(static_types, dtype=np.int64).reshape(-1)
    if types.shape[0] != n_geoms:
      raise ValueError(f"static_types has {types.shape[0]} entries for {n_geoms} geoms")
    d0, d1, d2 = dirs[:, 0:1], dirs[:, 1:2], dirs[:, 2:3]
    dists, idss = [], []
    for t in np.unique(types):
      if int(t) not in SUPPORTED_TYPES:
        continue  # never hit
      idx = np.nonzero(types == t)[0]
      mt = m[idx]
      lv = tuple(d0 * mt[None, :, 0, j] + d1 * mt[None, :, 1, j] + d2 * mt[None, :, 2, j] for j in range(3))
      dt = intersect_type(int(t), tuple(x[idx][None, :] for x in size), tuple(p[idx][None, :] for p in lp), lv)
      dists.append(jnp.where(geoms.valid[idx][None, :], dt, _INF))
      idss.append(idx)
    if not dists:
      return jnp.full((n_rays,), _INF, jnp.float32), jnp.full((n_rays,), -1, jnp.int32)
    dist = jnp.concatenate(dists, axis=1)
    ids = jnp.broadcast_to(jnp.asarray(np.concatenate(idss), jnp.int32)[None, :], dist.shape)
    best, best_id = _min_with_id(dist, ids, axis=1)
  elif method == "dense":
    gtype = jnp.where(geoms.valid, geoms.type, -1)  # -1: never hit
    d0, d1, d2 = dirs[:, 0:1], dirs[:, 1:2], dirs[:, 2:3]  # [R, 1]
    lv = tuple(d0 * m[None, :, 0, j] + d1 * m[None, :, 1, j] + d2 * m[None, :, 2, j] for j in range(3))
    dist = intersect_local(
        gtype[None, :],
        tuple(s[None, :] for s in size),
        tuple(p[None, :] for p in lp),
        lv,
    )  # [R, G]
    ids = jnp.broadcast_to(jnp.arange(n_geoms, dtype=jnp.int32)[None, :], dist.shape)
    best, best_id = _min_with_id(dist, ids, axis=1)
  elif method == "scan":
    gtype = geoms.type
    d0, d1, d2 = dirs[:, 0], dirs[:, 1], dirs[:, 2]

    def body(carry, g):
      best, best_id = carry
      gt, ok, mg, s, p, gid = g
      lv = tuple(d0 * mg[0, j] + d1 * mg[1, j] + d2 * mg[2, j] for j in range(3))
      dist = jnp.where(ok, intersect_local(gt, (s[0], s[1], s[2]), (p[0], p[1], p[2]), lv), _INF)
      better = dist < best  # strict: ties keep the lower index
      return (jnp.where(better, dist, best), jnp.where(better, gid, best_id)), None

    init = (jnp.full((n_rays,), _INF, jnp.float32), jnp.full((n_rays,), -1, jnp.int32))
    xs = (gtype, geoms.valid, m, geoms.size, jnp.stack(lp, axis=-1), jnp.arange(n_geoms, dtype=jnp.int32))
    (best, best_id), _ = lax.scan(body, init, xs)
  else:
    raise ValueError(f"unknown raycast method {method!r} (use 'dense' or 'scan')")

  hit = jnp.isfinite(best)
  return jnp.where(hit, best, _INF), jnp.where(hit, best_id, -1).astype(jnp.int32)


def raycast_batch(
    geoms: Geoms,
    origins: jax.Array,
    dirs: jax.Array,
    method: str = "dense",
    static_types: Sequence[int] | np.ndarray | None = None,
):
  """``raycast`` vmapped over a leading env axis.

  Args:
    geoms: batched :class:`Geoms` ([E, G] leading axes).
    origins: [E, 3].
    dirs: [E, R, 3] per-env directions, or [R, 3] shared by all envs.
    method, static_types: as in :func:`raycast` (``static_types`` shared by all envs).

  Returns:
    ``(dist [E, R], geom_id [E, R])``.
  """
  dirs_axis = 0 if jnp.ndim(dirs) == 3 else None
  fn = lambda g, o, d: raycast(g, o, d, method=method, static_types=static_types)  # noqa: E731
  return jax.vmap(fn, in_axes=(0, 0, dirs_axis))(geoms, origins, dirs)


def rotate(mat: jax.Array, vecs: jax.Array) -> jax.Array:
  """``vecs @ mat.T`` ([N, 3] by a 3x3 ``mat``) written elementwise.

  Avoids ``jnp.matmul``, whose default precision on GPU/TPU may be TF32/bf16 (1e-3 errors).
  """
  return (
      vecs[..., 0:1] * mat[:, 0] + vecs[..., 1:2] * mat[:, 1] + vecs[..., 2:3] * mat[:, 2]
  )


def rotate_inv(mat: jax.Array, vecs: jax.Array) -> jax.Array:
  """``vecs @ mat`` (i.e. ``mat.T @ v`` per row), elementwise like :func:`rotate`."""
  return (
      vecs[..., 0:1] * mat[0, :] + vecs[..., 1:2] * mat[1, :] + vecs[..., 2:3] * mat[2, :]
  )
