"""Robot-obstacle geometry: the one definition of ``D_obs`` and its normal.

``D_obs`` is the 3D distance from the robot's *vertical body axis* to the nearest
obstacle surface. The axis is the vertical segment through the pelvis' xy
position from ``z = axis_z[0]`` (feet) to ``z = axis_z[1]`` (head). Because every
obstacle is vertical (boxes rotate about z only; see :mod:`shc.envs.obstacles`),
the distance splits exactly into a horizontal part and a vertical interval gap:

    D = sqrt(max(0, d_xy(core) - r_disc)^2 + gap_z^2) - r_round

with, per kind, the horizontal core (box: rectangle; others: a point), a disc
radius (cylinder), the vertical half extent and a rounding radius (capsule,
sphere). A platform hanging at chest height in the robot's path is therefore at
horizontal distance, as it should be, while the same platform above the head
(or a 2D height map's blind spot) is not ignored either.

Every reward, cost, metric and privileged observation uses these functions.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from shc.envs import obstacles as obs_lib

FAR = 1.0e3  # distance reported for inactive slots


def _shape_terms(o: obs_lib.Obstacles):
    """Per-slot (rect half xy [K,2], disc radius, z half extent, rounding radius)."""
    k, s = o.kind, o.size
    is_box, is_cap = k == obs_lib.BOX, k == obs_lib.CAPSULE
    is_cyl, is_sph = k == obs_lib.CYLINDER, k == obs_lib.SPHERE
    rect = jnp.where(is_box[:, None], s[:, :2], 0.0)
    r_disc = jnp.where(is_cyl, s[:, 0], 0.0)
    hz = jnp.where(is_box, s[:, 2], jnp.where(is_cap | is_cyl, s[:, 1], 0.0))
    r_round = jnp.where(is_cap | is_sph, s[:, 0], 0.0)
    return rect, r_disc, hz, r_round


def segment_distance(p_xy: jax.Array, z0: jax.Array, z1: jax.Array,
                     o: obs_lib.Obstacles):
    """Distance from a vertical segment to every obstacle.

    Args:
      p_xy: f32 [2] xy of the segment.
      z0, z1: f32 [] bottom and top of the segment (z0 <= z1; equal for a point).
      o: layout with K slots.

    Returns:
      dist: f32 [K] signed surface distance (negative inside a rounded shape,
        0 inside boxes/cylinders); ``FAR`` for inactive slots.
      normal: f32 [K, 3] unit vector from the obstacle's closest point towards the
        segment (``eta`` in the paper: the outward obstacle normal).
      closest: f32 [K, 3] closest point on the obstacle surface (``o_k``).
    """
    rect, r_disc, hz, r_round = _shape_terms(o)
    c, s = jnp.cos(o.yaw), jnp.sin(o.yaw)
    d = p_xy[None, :] - o.pos[:, :2]
    q = jnp.stack([c * d[:, 0] + s * d[:, 1], -s * d[:, 0] + c * d[:, 1]], -1)
    dv = q - jnp.clip(q, -rect, rect)
    exy = jnp.linalg.norm(dv, axis=-1)
    # Direction in the slot frame: away from the core; inside a box, away from centre.
    qn = jnp.linalg.norm(q, axis=-1)
    fallback = jnp.where(qn[:, None] > 1e-9, q / jnp.maximum(qn, 1e-9)[:, None],
                         jnp.array([1.0, 0.0]))
    n_loc = jnp.where(exy[:, None] > 1e-9, dv / jnp.maximum(exy, 1e-9)[:, None], fallback)
    n_xy = jnp.stack([c * n_loc[:, 0] - s * n_loc[:, 1], s * n_loc[:, 0] + c * n_loc[:, 1]], -1)
    e = jnp.maximum(exy - r_disc, 0.0)
    top, bot = o.pos[:, 2] + hz, o.pos[:, 2] - hz
    gap_up = z0 - top  # > 0: segment above the obstacle
    gap_dn = bot - z1  # > 0: segment below the obstacle
    dz = jnp.where(gap_up > 0, gap_up, jnp.where(gap_dn > 0, -gap_dn, 0.0))
    core = jnp.sqrt(e ** 2 + dz ** 2)
    dist = core - r_round
    vec = jnp.concatenate([e[:, None] * n_xy, dz[:, None]], -1)
    normal = jnp.where(core[:, None] > 1e-9, vec / jnp.maximum(core, 1e-9)[:, None],
                       jnp.concatenate([n_xy, jnp.zeros_like(dz)[:, None]], -1))
    z_star = jnp.clip(o.pos[:, 2], z0, z1)
    seg_pt = jnp.concatenate([jnp.broadcast_to(p_xy, (o.pos.shape[0], 2)), z_star[:, None]], -1)
    closest = seg_pt - dist[:, None] * normal
    dist = jnp.where(o.active, dist, FAR)
    return dist, normal, closest


def nearest(dist, normal, closest):
    """Picks the nearest slot: returns (D_obs [], eta [3], o [3], index [])."""
    i = jnp.argmin(dist)
    return dist[i], normal[i], closest[i], i


def point_distance_normal(points: jax.Array, o: obs_lib.Obstacles):
    """Signed distance of points [P, 3] to every obstacle, f32 [P, K] (FAR if inactive),
    and the obstacle normals [P, K, 3]."""
    return jax.vmap(lambda p: segment_distance(p[:2], p[2], p[2], o)[:2])(points)


_GOLDEN = (5.0 ** 0.5 - 1.0) / 2.0


def segment_min_distance(a: jax.Array, b: jax.Array, o: obs_lib.Obstacles,
                         iters: int = 10) -> jax.Array:
    """Smallest signed distance from the segment [a, b] (any direction) to every obstacle.

    Args:
      a, b: f32 [3] end points (equal for a point).
      o: layout with K slots.
      iters: golden-section steps.
    Returns: f32 [K], as :func:`point_distance_normal`'s distance (``FAR`` if inactive).

    Along the segment ``t -> D(a + t (b - a))`` is convex for every kind (the distance to a
    convex core, minus a rounding radius; 0 inside boxes and cylinders), so a
    golden-section search finds its minimum: after ``iters`` steps the bracket holding it
    is ``0.618^iters`` of the segment (10: 1.3 mm of a 0.165 m foot capsule), and since a
    distance changes by at most a metre per metre moved, the value returned exceeds the
    minimum by less than that length. ``iters + 4`` point distances per slot.
    """
    def one(slot):  # one slot's fields, without the K axis
        single = jax.tree.map(lambda x: x[None], slot)

        def f(t):
            p = a + t * (b - a)
            return segment_distance(p[:2], p[2], p[2], single)[0][0]

        x1, x2 = 1.0 - _GOLDEN, _GOLDEN
        init = (jnp.float32(0.0), jnp.float32(1.0), jnp.float32(x1), jnp.float32(x2),
                f(x1), f(x2))

        def body(_, c):
            lo, hi, x1, x2, f1, f2 = c
            left = f1 < f2  # the minimum lies in [lo, x2]
            lo, hi = jnp.where(left, lo, x1), jnp.where(left, x2, hi)
            new_x = jnp.where(left, hi - _GOLDEN * (hi - lo), lo + _GOLDEN * (hi - lo))
            fn = f(new_x)
            return (lo, hi, jnp.where(left, new_x, x2), jnp.where(left, x1, new_x),
                    jnp.where(left, fn, f2), jnp.where(left, f1, fn))

        c = jax.lax.fori_loop(0, iters, body, init, unroll=True)  # no loop in the compiled step
        return jnp.minimum(jnp.minimum(c[4], c[5]), jnp.minimum(f(0.0), f(1.0)))

    return jax.vmap(one)(o)


def half_plane_distance(p_xy, z0, z1, u, o: obs_lib.Obstacles):
    """Distance from the vertical segment (``p_xy``, z in [z0, z1]) to each obstacle's
    part in the vertical half-plane leaving it in horizontal direction ``u``.

    The half-plane holds the points ``(p_xy + s u, z)``, ``s >= 0``. An obstacle's
    cross-section there is exact for every kind: a box or cylinder gives the interval
    ``[s_in, s_out] x [bottom, top]`` (ray against the rectangle / disc footprint), so
    the distance is ``sqrt(s_in^2 + gap_z^2)``; a capsule or sphere gives its core segment
    at ``s_c`` (the core's projection on ``u``) thickened by ``r' = sqrt(r^2 - e^2)``
    (``e``: the core's distance from the plane), so ``sqrt(s_c^2 + gap_z^2) - r'``
    (the chord at ``s = 0`` when ``s_c < 0``).

    Args:
      p_xy: f32 [2]; z0, z1: f32 [] (z0 <= z1); u: f32 [2] unit direction (world).
      o: layout with K slots.
    Returns: f32 [K]: the distance, ``inf`` where the half-plane misses the obstacle
      or the slot is inactive.
    """
    rect, r_disc, hz, r_round = _shape_terms(o)
    is_box = o.kind == obs_lib.BOX
    c, s = jnp.cos(o.yaw), jnp.sin(o.yaw)
    d = p_xy[None, :] - o.pos[:, :2]
    q = jnp.stack([c * d[:, 0] + s * d[:, 1], -s * d[:, 0] + c * d[:, 1]], -1)  # [K, 2]
    ul = jnp.stack([c * u[0] + s * u[1], -s * u[0] + c * u[1]], -1)  # [K, 2]
    top, bot = o.pos[:, 2] + hz, o.pos[:, 2] - hz
    gap_z = jnp.maximum(jnp.maximum(z0 - top, bot - z1), 0.0)
    # Box: the ray p + s u (s >= 0) against the rectangle |x| <= rect (slab test).
    small = jnp.abs(ul) < 1e-9
    inv = 1.0 / jnp.where(small, 1.0, ul)
    t1, t2 = (-rect - q) * inv, (rect - q) * inv
    inside_slab = jnp.abs(q) <= rect
    lo = jnp.where(small, jnp.where(inside_slab, -jnp.inf, jnp.inf), jnp.minimum(t1, t2))
    hi = jnp.where(small, jnp.where(inside_slab, jnp.inf, -jnp.inf), jnp.maximum(t1, t2))
    s_in = jnp.maximum(jnp.max(lo, axis=-1), 0.0)
    box_hit = s_in <= jnp.min(hi, axis=-1)
    box_d = jnp.sqrt(s_in ** 2 + gap_z ** 2)
    # Discs: the core's projection s_c on u and its distance e from the plane.
    s_c = -jnp.sum(q * ul, axis=-1)
    e = jnp.abs(q[:, 0] * ul[:, 1] - q[:, 1] * ul[:, 0])
    half = jnp.sqrt(jnp.maximum(r_disc ** 2 - e ** 2, 0.0))  # cylinder chord half-length
    cyl_hit = (e <= r_disc) & (s_c + half >= 0.0)
    cyl_d = jnp.sqrt(jnp.maximum(s_c - half, 0.0) ** 2 + gap_z ** 2)
    r_sec = jnp.sqrt(jnp.maximum(r_round ** 2 - e ** 2, 0.0))  # rounded cross-section radius
    chord = jnp.sqrt(jnp.maximum(r_sec ** 2 - s_c ** 2, 0.0))  # its extent at s = 0
    gap_chord = jnp.maximum(jnp.maximum(z0 - (top + chord), (bot - chord) - z1), 0.0)
    round_hit = (e <= r_round) & (s_c + r_sec >= 0.0)
    round_d = jnp.where(s_c >= 0.0, jnp.sqrt(s_c ** 2 + gap_z ** 2) - r_sec, gap_chord)
    is_round = r_round > 0.0
    hit = jnp.where(is_box, box_hit, jnp.where(is_round, round_hit, cyl_hit)) & o.active
    dist = jnp.where(is_box, box_d, jnp.where(is_round, round_d, cyl_d))
    return jnp.where(hit, dist, jnp.inf)


def sector_observation(p_xy, z0, z1, yaw, vel_xy, dist, closest, o: obs_lib.Obstacles,
                       num_sectors: int = 8, max_range: float = 5.0):
    """Nearest obstacle distance and relative velocity in ``num_sectors`` directions.

    Sector ``j`` is the wedge of bearings within half a sector width of ``yaw + j *
    width`` (sector 0 straight ahead, counter-clockwise), extended vertically. Its
    distance is that from the robot's axis (``p_xy``, z in [z0, z1]; the same axis as
    ``dist``) to the nearest obstacle point in the wedge: an obstacle whose closest point
    lies in the wedge counts with ``dist``; any other obstacle that reaches into the
    wedge is nearest on one of the wedge's two boundary half-planes
    (:func:`half_plane_distance`), since the obstacles and the wedge are convex. A long
    wall ahead therefore also shows in the +-45 degree sectors it spans.

    Args:
      dist, closest: :func:`segment_distance` of the same axis and layout ([K], [K, 3]).
    Returns: f32 [num_sectors, 3]: (distance clipped to max_range, relative
      velocity x, y in the heading frame of the obstacle that is nearest in the
      sector; max_range and zero velocity where no obstacle is within max_range).
    """
    rel = closest[:, :2] - p_xy[None]
    bearing = jnp.arctan2(rel[:, 1], rel[:, 0]) - yaw
    width = 2 * jnp.pi / num_sectors
    sector = jnp.floor(jnp.mod(bearing + width / 2, 2 * jnp.pi) / width).astype(jnp.int32)
    sector = jnp.clip(sector, 0, num_sectors - 1)
    in_sec = (sector[:, None] == jnp.arange(num_sectors)[None]) & o.active[:, None]
    d = jnp.where(in_sec, dist[:, None], jnp.inf)  # [K, S]
    # Boundary j lies between sectors j and j + 1 (bearing yaw + (j + 1/2) width).
    ang = yaw + (jnp.arange(num_sectors) + 0.5) * width
    u = jnp.stack([jnp.cos(ang), jnp.sin(ang)], -1)  # [S, 2]
    edge = jax.vmap(lambda uj: half_plane_distance(p_xy, z0, z1, uj, o), out_axes=1)(u)
    d = jnp.minimum(d, jnp.minimum(edge, jnp.roll(edge, 1, axis=1)))  # [K, S]
    idx = jnp.argmin(d, axis=0)
    dmin = jnp.min(d, axis=0)
    has = jnp.isfinite(dmin) & (dmin < max_range)
    c, s = jnp.cos(yaw), jnp.sin(yaw)
    rv = o.vel[idx, :2] - vel_xy[None]
    rv = jnp.stack([c * rv[:, 0] + s * rv[:, 1], -s * rv[:, 0] + c * rv[:, 1]], -1)
    out_d = jnp.where(has, jnp.clip(dmin, 0.0, max_range), max_range)
    out_v = jnp.where(has[:, None], rv, 0.0)
    return jnp.concatenate([out_d[:, None], out_v], -1)


def segment_segment_distance(p1, q1, p2, q2):
    """Closest distance between 3D segments [p1, q1] and [p2, q2] (any may be a point)."""
    d1, d2, r = q1 - p1, q2 - p2, p1 - p2
    a, e, f = jnp.dot(d1, d1), jnp.dot(d2, d2), jnp.dot(d2, r)
    c, b = jnp.dot(d1, r), jnp.dot(d1, d2)
    eps = 1e-12
    denom = a * e - b * b
    s = jnp.where(denom > eps, jnp.clip((b * f - c * e) / jnp.maximum(denom, eps), 0.0, 1.0), 0.0)
    # The second segment a point (e = 0): the first's closest point to it, s = clamp(-c / a).
    s = jnp.where(e > eps, s, jnp.clip(-c / jnp.maximum(a, eps), 0.0, 1.0))
    s = jnp.where(a > eps, s, 0.0)
    t = jnp.where(e > eps, (b * s + f) / jnp.maximum(e, eps), 0.0)
    # Re-clamp t, then recompute s for the clamped t (Ericson, Real-Time Collision Detection 5.1.9).
    t_cl = jnp.clip(t, 0.0, 1.0)
    s_new = jnp.where(a > eps, jnp.clip((t_cl * b - c) / jnp.maximum(a, eps), 0.0, 1.0), 0.0)
    s = jnp.where((t < 0.0) | (t > 1.0), s_new, s)
    t = t_cl
    c1, c2 = p1 + s * d1, p2 + t * d2
    return jnp.linalg.norm(c1 - c2)


def geom_segments(xpos, xmat, axis, half_len):
    """Core segments of robot collision geoms.

    Args:
      xpos: f32 [G, 3] geom centres; xmat: f32 [G, 3, 3] geom frames.
      axis: i32 [G] local axis of the core segment (2: capsule z, 0: box x).
      half_len: f32 [G] half length (0 for spheres).
    Returns: (a [G, 3], b [G, 3]) segment end points.
    """
    ax = jnp.take_along_axis(xmat, axis[:, None, None].repeat(3, 1), axis=2)[..., 0]
    return xpos - half_len[:, None] * ax, xpos + half_len[:, None] * ax
