"""Obstacle layouts: pure functions from a key to (obstacles, start, goal).

``training_layout`` is the randomized training distribution: obstacles of every
kind scattered around the straight path from start to goal (static boxes,
suspended platforms, pillars, hanging spheres, and people walking across or
against the path), with a ``difficulty`` in [0, 1] that scales how many slots
are used and how fast people walk, plus a share of obstacle-free joystick
episodes. :mod:`shc.envs.curriculum` keeps a per-env difficulty for it.

Evaluation scenarios (the paper's Sec. V) are generators ``key -> Layout`` in
:data:`SCENARIOS` (``make_layout(name, key, slot_kinds)``): ``suspended``,
``narrow``, ``cluttered``, ``dynamic`` and ``ablation``. Every generator is a pure
JAX function of the key (jit/vmap-able; the same key gives the same layout),
fills the env's fixed obstacle slots (``slot_kinds``), and lays the course out
along +x from a start near the origin (start yaw: towards the goal +- a small
random angle). Each has a time limit (:data:`TIME_LIMIT_S`). The generator
docstrings give every dimension; all lengths are metres, speeds m/s, heights
from the floor. :func:`free_path_exists` is the (host-side, test-time) clearance
check: a grid search for a collision-free path of a disc between start and
goal, using the env's ``D_obs`` (:mod:`shc.envs.geometry`) from the robot axis.
"""

from __future__ import annotations

import zlib

import jax
import jax.numpy as jnp
import ml_collections
import numpy as np
from flax import struct

from shc.envs import geometry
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
    # No obstacle within this D_obs of the start or the goal at t = 0: the evaluation
    # scenarios' START_CLEAR. Until the twenty-fourth session 1.2 m from the obstacles'
    # centres, which left 2.6 % of the level-1 obstacle episodes starting inside the
    # distance cost (D_obs < 0.8 m), 46 % inside 1.2 m (8.0 obstacles on average; now 7.6).
    c.clear_radius = 1.0
    c.human_speed = (0.4, 1.2)
    c.dynamic_prob = 0.6
    c.suspended_prob = 0.25
    # > 0: keep a random lane from start to goal (two waypoints at 1/3 and 2/3 of the way,
    # up to lane_lateral m off the straight line) free of the static obstacles, each
    # pushed lane_half_width m (plus its footprint radius) off it or dropped, as the
    # cluttered course does; walking people are left as drawn. 0 (default): no lane, so
    # some dense layouts have no way through (bench.layout_feasibility, training/README).
    c.lane_half_width = 0.0
    c.lane_lateral = 1.0
    return c


def _u(key, lo, hi, shape=()):
    return jax.random.uniform(key, shape, minval=lo, maxval=hi)


def random_obstacles(key, slot_kinds, start_xy, goal_xy, cfg, difficulty):
    """Obstacles around the segment start -> goal (see module doc)."""
    o = obs_lib.empty(slot_kinds)
    k = len(slot_kinds)
    # One key per drawn quantity: with JAX's partitionable threefry, fold_in(key, i) is
    # split(key, n)[i], and one key used for two draws ties them (e.g. a sphere's radius
    # would fix its height).
    ks = jax.random.split(key, 19)
    kind = o.kind
    path = goal_xy - start_xy
    length = jnp.linalg.norm(path)
    along = path / jnp.maximum(length, 1e-6)
    perp = jnp.array([-along[1], along[0]])
    t = _u(ks[0], 0.15, 0.9, (k,)) * length
    lat = cfg.lateral_std * jax.random.normal(ks[1], (k,))
    xy = start_xy[None] + t[:, None] * along[None] + lat[:, None] * perp[None]

    is_box, is_cap = kind == obs_lib.BOX, kind == obs_lib.CAPSULE
    is_cyl = kind == obs_lib.CYLINDER  # everything else is a sphere
    # Boxes: standing blocks/walls, or suspended platforms (bottom between knee and head).
    bx = _u(ks[2], 0.1, 0.5, (k, 2))
    suspended = jax.random.bernoulli(ks[3], cfg.suspended_prob, (k,)) & is_box
    bz_stand = _u(ks[4], 0.3, 1.0, (k,))
    bz_thin = _u(ks[5], 0.05, 0.15, (k,))
    bottom = _u(ks[6], 0.6, 1.1, (k,))
    box_hz = jnp.where(suspended, bz_thin, bz_stand)
    box_z = jnp.where(suspended, bottom + bz_thin, bz_stand)
    # People: capsules standing on the floor.
    r_cap = _u(ks[7], 0.2, 0.3, (k,))
    hl_cap = _u(ks[8], 0.45, 0.6, (k,))
    # Pillars and hanging spheres.
    r_cyl = _u(ks[9], 0.1, 0.4, (k,))
    hz_cyl = _u(ks[10], 0.5, 1.0, (k,))
    r_sph = _u(ks[11], 0.1, 0.3, (k,))
    z_sph = _u(ks[12], 0.4, 1.5, (k,))

    size = jnp.where(is_box[:, None], jnp.concatenate([bx, box_hz[:, None]], -1),
           jnp.where(is_cap[:, None], jnp.stack([r_cap, hl_cap, jnp.zeros(k)], -1),
           jnp.where(is_cyl[:, None], jnp.stack([r_cyl, hz_cyl, jnp.zeros(k)], -1),
                     jnp.stack([r_sph, jnp.zeros(k), jnp.zeros(k)], -1))))
    z = jnp.where(is_box, box_z, jnp.where(is_cap, hl_cap + r_cap,
                  jnp.where(is_cyl, hz_cyl, z_sph)))
    pos = jnp.concatenate([xy, z[:, None]], -1)
    yaw = _u(ks[13], -jnp.pi, jnp.pi, (k,))

    # People walk across or against the path at a difficulty-scaled speed.
    moving = jax.random.bernoulli(ks[14], cfg.dynamic_prob, (k,)) & is_cap
    heading = _u(ks[15], -jnp.pi, jnp.pi, (k,))
    speed = _u(ks[16], cfg.human_speed[0], cfg.human_speed[1], (k,))
    speed = speed * jnp.clip(difficulty, 0.0, 1.0)
    vel = jnp.stack([jnp.cos(heading), jnp.sin(heading), jnp.zeros(k)], -1) * speed[:, None]
    vel = jnp.where(moving[:, None], vel, 0.0)
    # Start moving agents back along their heading so they cross the path mid-episode.
    pos = pos - jnp.where(moving[:, None], vel * 3.0, 0.0)

    active = jax.random.bernoulli(ks[17],
                                  cfg.fill_prob * jnp.clip(difficulty, 0.0, 1.0), (k,))
    if float(cfg.lane_half_width) > 0:  # a config constant: the program has it or not
        k_lane, k_side = jax.random.split(ks[18])
        off = _u(k_lane, -float(cfg.lane_lateral), float(cfg.lane_lateral), (2,))
        lane = jnp.stack([start_xy, start_xy + length / 3 * along + off[0] * perp,
                          start_xy + 2 * length / 3 * along + off[1] * perp, goal_xy])
        side = jnp.where(jax.random.bernoulli(k_side, 0.5, (k,)), 1.0, -1.0)
        cleared = _keep_lane_clear(side, o.replace(pos=pos, size=size, active=active), lane,
                                   float(cfg.lane_half_width))
        pos = jnp.where(moving[:, None], pos, cleared.pos)
        active = jnp.where(moving, active, cleared.active)
    o = o.replace(pos=pos, yaw=yaw, size=size, vel=vel, active=active, human=is_cap)
    # By D_obs, as the evaluation scenarios clear them (_finish), not the distance to an
    # obstacle's centre: a 1 m wall centred 1.2 m away put a start 0.5 m from its face.
    return o.replace(active=_clear_of_ends(o, start_xy, goal_xy, cfg.clear_radius))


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


BLOCK_RADIUS = 0.35  # m: the G1's collision geoms reach 0.28 m from its base axis (hands)


def path_blocked(layout: Layout, radius: float = BLOCK_RADIUS,
                 num_points: int = 65) -> jax.Array:
    """Whether the straight start -> goal segment passes within ``radius`` (``D_obs`` from
    the robot axis, feet to head) of an active *static* obstacle at t = 0 (bool []; False
    for a joystick episode). A robot that follows the goal rule without looking collides on
    such a layout, so the success rate of these episodes is the part of the curriculum's
    success that obstacle avoidance earns (blind, it is ~0; the curriculum's own level
    settles where a blind tracker succeeds in 2/3 of the goal episodes)."""
    s = jnp.linspace(0.0, 1.0, num_points)
    start = layout.start[:2]
    pts = start[None] + s[:, None] * (layout.goal - start)[None]
    o = layout.obstacles
    static = o.replace(active=o.active & (jnp.linalg.norm(o.vel, axis=-1) == 0.0))
    d = jax.vmap(lambda p: jnp.min(axis_distance(p, static)))(pts)
    return (jnp.min(d) < radius) & ~jnp.asarray(layout.joystick, bool)


JOYSTICK_TIME_S = 20.0  # the gait check: flat-ground joystick episodes of this length


def joystick_layout(key, slot_kinds=obs_lib.DEFAULT_SLOTS) -> Layout:
    """An obstacle-free joystick episode (the env samples and resamples the commands
    from its ``cmd_*`` params; no goal): random heading at the origin. Used by
    ``shc.evaluate --joystick`` for the gait goal (no falls, velocity tracking)."""
    yaw = _u(key, -jnp.pi, jnp.pi)
    o = obs_lib.empty(tuple(slot_kinds))
    return Layout(obstacles=o, start=jnp.array([0.0, 0.0, yaw]), goal=jnp.zeros(2),
                  joystick=jnp.array(True))


def joystick_keys(seed: int, num_trials: int) -> jax.Array:
    """Per-trial keys of the joystick check (a stream unrelated to the scenarios')."""
    base = jax.random.fold_in(jax.random.PRNGKey(seed), zlib.crc32(b"joystick") & 0x7FFFFFFF)
    return jax.vmap(lambda i: jax.random.fold_in(base, i))(jnp.arange(num_trials))


# ======================================================================================
# Evaluation scenarios
# ======================================================================================
#
# Conventions shared by the generators: the course runs along +x; ``_u`` draws
# uniform numbers; per-slot arrays have one row per slot of ``slot_kinds`` and a
# slot's role inside its kind is its *rank* (0 for the first box, 1 for the
# second, ...), a static numpy array, so shapes never depend on the key.

ROBOT_AXIS_Z = (0.0, 1.3)  # the env's default robot axis (feet to head) for D_obs


def axis_distance(xy: jax.Array, o: obs_lib.Obstacles) -> jax.Array:
    """``D_obs`` of every slot from a robot axis (``ROBOT_AXIS_Z``) standing at ``xy``
    [2], f32 [K] (``geometry.FAR`` for an inactive slot)."""
    z0, z1 = jnp.asarray(ROBOT_AXIS_Z[0]), jnp.asarray(ROBOT_AXIS_Z[1])
    return geometry.segment_distance(xy, z0, z1, o)[0]


def _clear_of_ends(o: obs_lib.Obstacles, start_xy, goal_xy, radius) -> jax.Array:
    """``o.active`` without the slots within ``radius`` (D_obs) of the start or the goal."""
    return (o.active & (axis_distance(start_xy, o) > radius)
            & (axis_distance(goal_xy, o) > radius))
START_CLEAR = 1.0  # no obstacle within this D_obs (robot axis) of start or goal at t = 0
NOMINAL_ROBOT_SPEED = 0.8  # evaluation goal speed; crossing agents are timed with it

SCENARIO_TITLES = {
    "suspended": "(a) Suspended Obstacle",
    "narrow": "(b) Narrow Passage",
    "cluttered": "(c) Cluttered Static Course",
    "dynamic": "(d) Dynamic Agents",
    "ablation": "Ablation course (6 m, random static obstacles)",
}
TIME_LIMIT_S = {"suspended": 20.0, "narrow": 25.0, "cluttered": 25.0, "dynamic": 25.0,
                "ablation": 20.0}


def _ranks(slot_kinds):
    """Static (kind [K], rank of each slot within its kind [K], count per kind)."""
    kinds = np.asarray(slot_kinds, np.int32)
    rank = np.zeros(len(kinds), np.int32)
    count = {}
    for i, k in enumerate(slot_kinds):
        rank[i] = count.get(k, 0)
        count[k] = rank[i] + 1
    return kinds, rank, count


class _Draw:
    """All of a layout's random numbers from two ``uniform`` calls (a scalar block and a
    per-slot block): one small threefry program instead of dozens, which keeps the
    generators cheap to compile. Values are consumed in a fixed order."""

    def __init__(self, key, num_slots, n_scalar=32, n_rows=24):
        k1, k2 = jax.random.split(key)
        self._s = jax.random.uniform(k1, (n_scalar,))
        self._v = jax.random.uniform(k2, (n_rows, num_slots))
        self._i = self._j = 0

    def u(self, lo, hi):
        """A scalar ~ U(lo, hi)."""
        x = self._s[self._i]
        self._i += 1
        return lo + (hi - lo) * x

    def sign(self):
        return jnp.where(self.u(0.0, 1.0) < 0.5, 1.0, -1.0)

    def row(self, lo=0.0, hi=1.0):
        """One value ~ U(lo, hi) per slot, f32 [K]."""
        x = self._v[self._j]
        self._j += 1
        return lo + (hi - lo) * x

    def signs(self):
        return jnp.where(self.row() < 0.5, 1.0, -1.0)

    def normal_row(self):
        return jax.scipy.special.ndtri(jnp.clip(self.row(), 1e-6, 1.0 - 1e-6))


def _require(scenario, count, kind, n):
    if count.get(kind, 0) < n:
        raise ValueError(f"scenario {scenario!r} needs {n} {obs_lib.KIND_NAMES[kind]} slot(s); "
                         f"slot_kinds has {count.get(kind, 0)}")


def _rot(a):
    c, s = jnp.cos(a), jnp.sin(a)
    return jnp.array([[c, -s], [s, c]])


def _start_pose(draw, start_xy, goal_xy, yaw_jitter):
    d = goal_xy - start_xy
    yaw = jnp.arctan2(d[1], d[0]) + draw.u(-yaw_jitter, yaw_jitter)
    return jnp.array([start_xy[0], start_xy[1], yaw])


def footprint_radius(o: obs_lib.Obstacles) -> jax.Array:
    """Radius of a circle around each slot's horizontal footprint, f32 [K] (box:
    half diagonal; round shapes: radius)."""
    return jnp.where(o.kind == obs_lib.BOX, jnp.linalg.norm(o.size[:, :2], axis=-1), o.size[:, 0])


def _finish(o: obs_lib.Obstacles, start_xy, goal_xy) -> obs_lib.Obstacles:
    """Drops slots within START_CLEAR (D_obs from the robot axis) of the start or the goal
    at t = 0; parks unused slots."""
    active = _clear_of_ends(o, start_xy, goal_xy, START_CLEAR)
    park = jnp.asarray(obs_lib.PARK_POS, jnp.float32)
    return o.replace(active=active, pos=jnp.where(active[:, None], o.pos, park),
                     vel=jnp.where(active[:, None], o.vel, 0.0))


def suspended(key, slot_kinds=obs_lib.DEFAULT_SLOTS) -> Layout:
    """Suspended Obstacle: a thin platform hanging across the straight path.

    * Start: (0, U(-0.2, 0.2)); goal: (U(5.5, 6.5), U(-0.3, 0.3)); start yaw towards
      the goal +- U(0.2) rad.
    * Platform (one box slot): centre on the start-goal line at U(2.5, 3.5) m from the
      start, lateral offset U(-0.1, 0.1) m, yaw = path direction + U(-0.2, 0.2) rad;
      width across the path U(0.8, 1.5) m, depth along it U(0.6, 1.2) m, thickness
      U(0.08, 0.2) m; **underside** at U(0.6, 1.15) m (below head height 1.25 m;
      at its lowest about hip height: in the `knees_bent` pose the hip pitch joints are
      at ~0.65 m, the knees at ~0.33 m), so the top is at most 1.35 m. Nothing else in the
      scene: it hangs in the air (no supports), so a 2D height map sees free
      floor, and the robot must walk *around* it (about 0.4-0.75 m beside the path
      plus the robot's half width); the floor on either side is free.
    * Time limit: 20 s.
    """
    kinds, rank, count = _ranks(slot_kinds)
    _require("suspended", count, obs_lib.BOX, 1)
    dr = _Draw(key, len(slot_kinds))
    start = jnp.array([0.0, dr.u(-0.2, 0.2)])
    goal = jnp.array([dr.u(5.5, 6.5), dr.u(-0.3, 0.3)])
    path = goal - start
    along = path / jnp.linalg.norm(path)
    perp = jnp.array([-along[1], along[0]])
    centre = start + dr.u(2.5, 3.5) * along + dr.u(-0.1, 0.1) * perp
    width, depth = dr.u(0.8, 1.5), dr.u(0.6, 1.2)
    thick, bottom = dr.u(0.08, 0.2), dr.u(0.6, 1.15)
    yaw = jnp.arctan2(along[1], along[0]) + dr.u(-0.2, 0.2)
    o = obs_lib.empty(slot_kinds)
    sel = jnp.asarray((kinds == obs_lib.BOX) & (rank == 0))
    o = o.replace(
        pos=jnp.where(sel[:, None], jnp.array([centre[0], centre[1], bottom + thick / 2]), o.pos),
        size=jnp.where(sel[:, None], jnp.array([depth / 2, width / 2, thick / 2]), o.size),
        yaw=jnp.where(sel, yaw, o.yaw), active=sel)
    o = _finish(o, start, goal)
    return Layout(obstacles=o, start=_start_pose(dr, start, goal, 0.2), goal=goal,
                  joystick=jnp.array(False))


def narrow(key, slot_kinds=obs_lib.DEFAULT_SLOTS) -> Layout:
    """Narrow Passage: a walled corridor with an offset entrance.

    * Start: (0, 0); start yaw towards the goal +- U(0.2) rad.
    * Corridor (4 box slots): clear width U(1.0, 1.4) m between the inner wall faces,
      length U(2.5, 4.0) m, entrance at x = U(1.8, 2.5) m; its axis is **offset
      laterally** from the start by U(1.2, 1.8) m (random side) and turned by
      U(-0.1, 0.1) rad, so the straight line from the start to the goal runs into a
      wing or a wall in every trial: the robot has to step sideways into the corridor.
      (Until 2026-12-18 the offset was U(0.3, 0.8) m and that line entered the corridor
      0.1-0.25 m off its axis: walking straight, blind, fitted through in 13 of the 30
      trials for a 0.25 m body radius.) Walls: 2 boxes as long as the corridor, thickness U(0.1,
      0.2) m, height U(1.4, 2.0) m. Entrance wings: 2 boxes (same thickness and
      height) perpendicular to the axis at the entrance, each U(11.0, 12.0) m long,
      running outwards from the inner faces (their outer ends 11.5-12.7 m from the
      axis), so the corridor is the way through: a way around a wing is over 25 m
      long (25.9-28.9 m on the first 40 trial layouts, against 6.0-7.9 m through the
      corridor), more than the time limit allows at 1 m/s. (Until 2026-12-18 the
      wings were U(2.0, 3.0) m and a detour of 8.5-11.3 m fitted the limit.)
    * Goal: beyond the exit, U(1.0, 1.5) m past it along the axis, U(-0.2, 0.2) m off it.
    * Time limit: 25 s.
    """
    kinds, rank, count = _ranks(slot_kinds)
    _require("narrow", count, obs_lib.BOX, 4)
    dr = _Draw(key, len(slot_kinds))
    width, length = dr.u(1.0, 1.4), dr.u(2.5, 4.0)
    x0 = dr.u(1.8, 2.5)
    offset = dr.sign() * dr.u(1.2, 1.8)
    angle = dr.u(-0.1, 0.1)
    t = dr.u(0.05, 0.1)  # half thickness
    hz = dr.u(0.7, 1.0)  # half height
    wing = jnp.stack([dr.u(11.0, 12.0), dr.u(11.0, 12.0)])
    origin = jnp.array([x0, offset])
    rot = _rot(angle)
    # Corridor frame: x along the axis from the entrance, y across it.
    w2 = width / 2
    local = jnp.array([[length / 2, w2 + t], [length / 2, -(w2 + t)],
                       [t, w2 + wing[0] / 2], [t, -(w2 + wing[1] / 2)]])
    half = jnp.array([[length / 2, t], [length / 2, t], [t, wing[0] / 2], [t, wing[1] / 2]])
    centres = origin[None] + local @ rot.T
    goal = origin + rot @ jnp.array([length + dr.u(1.0, 1.5), dr.u(-0.2, 0.2)])
    start = jnp.zeros(2)

    o = obs_lib.empty(slot_kinds)
    is_wall = (kinds == obs_lib.BOX) & (rank < 4)
    r = np.minimum(rank, 3)
    sel = jnp.asarray(is_wall)
    pos = jnp.concatenate([centres[r], jnp.full((len(r), 1), hz)], -1)
    size = jnp.concatenate([half[r], jnp.full((len(r), 1), hz)], -1)
    o = o.replace(pos=jnp.where(sel[:, None], pos, o.pos),
                  size=jnp.where(sel[:, None], size, o.size),
                  yaw=jnp.where(sel, angle, o.yaw), active=sel)
    o = _finish(o, start, goal)
    return Layout(obstacles=o, start=_start_pose(dr, start, goal, 0.2), goal=goal,
                  joystick=jnp.array(False))


LANE_HALF_WIDTH = 0.5  # cluttered / ablation: free lane of 1.0 m (a 0.8 m path + margin)


def _polyline_closest(p, pts):
    """Closest point to ``p`` [2] on the polyline ``pts`` [M, 2]: (point [2], distance)."""
    a, b = pts[:-1], pts[1:]
    ab = b - a
    t = jnp.clip(jnp.sum((p[None] - a) * ab, -1) / jnp.maximum(jnp.sum(ab * ab, -1), 1e-9),
                 0.0, 1.0)
    q = a + t[:, None] * ab
    d = jnp.linalg.norm(p[None] - q, axis=-1)
    i = jnp.argmin(d)
    return q[i], d[i]


def _keep_lane_clear(side, o: obs_lib.Obstacles, lane, half_width):
    """Pushes every footprint at least ``half_width`` away from the polyline ``lane``
    (3 projection passes, away from its closest lane point); slots that still
    intrude are dropped. Afterwards a disc of radius < ``half_width`` can follow
    the lane from end to end."""
    r = footprint_radius(o)
    need = half_width + r + 0.02
    # A slot sitting exactly on the lane is pushed to a random side (``side`` [K], +-1).

    def push(xy, need_k, side_k):
        for _ in range(3):
            q, d = _polyline_closest(xy, lane)
            away = jnp.where(d > 1e-6, (xy - q) / jnp.maximum(d, 1e-6), jnp.array([0.0, side_k]))
            xy = jnp.where(d < need_k, q + need_k * away, xy)
        _, d = _polyline_closest(xy, lane)
        return xy, d >= need_k - 1e-4

    xy, ok = jax.vmap(push)(o.pos[:, :2], need, side)
    return o.replace(pos=o.pos.at[:, :2].set(xy), active=o.active & ok)


def _pillar_course(key, slot_kinds, length, goal_lat, lane_lat, region_lat, fill_prob,
                   box_half, round_radius, pole_radius, height, lateral_std=None):
    """Static pillars (boxes, cylinders, capsule poles) on a course of ``length`` m along
    +x with a guaranteed free lane (see :func:`cluttered`)."""
    kinds, _, _ = _ranks(slot_kinds)
    dr = _Draw(key, len(slot_kinds))
    k = len(slot_kinds)
    start = jnp.zeros(2)
    goal = jnp.array([length, dr.u(-goal_lat, goal_lat)])
    # The lane: start -> two random waypoints -> goal.
    wy = jnp.stack([dr.u(-lane_lat, lane_lat), dr.u(-lane_lat, lane_lat)])
    lane = jnp.stack([start, jnp.array([length / 3, wy[0]]),
                      jnp.array([2 * length / 3, wy[1]]), goal])
    x = dr.row(1.0, length - 1.0)
    if lateral_std is None:
        y = dr.row(-region_lat, region_lat)
    else:
        y = jnp.clip(lateral_std * dr.normal_row(), -region_lat, region_lat)
    is_box, is_cap = kinds == obs_lib.BOX, kinds == obs_lib.CAPSULE
    is_cyl = kinds == obs_lib.CYLINDER
    h = dr.row(height[0], height[1])
    bxy = jnp.stack([dr.row(box_half[0], box_half[1]), dr.row(box_half[0], box_half[1])], -1)
    r_cyl = dr.row(round_radius[0], round_radius[1])
    r_cap = dr.row(pole_radius[0], pole_radius[1])
    zeros = jnp.zeros(k)
    size = jnp.where(jnp.asarray(is_box)[:, None], jnp.concatenate([bxy, h[:, None] / 2], -1),
           jnp.where(jnp.asarray(is_cyl)[:, None], jnp.stack([r_cyl, h / 2, zeros], -1),
                     jnp.stack([r_cap, jnp.maximum(h / 2 - r_cap, 0.05), zeros], -1)))
    pos = jnp.stack([x, y, h / 2], -1)
    yaw = dr.row(-jnp.pi, jnp.pi)
    active = (dr.row() < fill_prob) & jnp.asarray(is_box | is_cyl | is_cap)
    o = obs_lib.empty(slot_kinds).replace(pos=pos, size=size, yaw=yaw, active=active)
    o = _keep_lane_clear(dr.signs(), o, lane, LANE_HALF_WIDTH)
    o = _finish(o, start, goal)
    return Layout(obstacles=o, start=_start_pose(dr, start, goal, 0.2), goal=goal,
                  joystick=jnp.array(False))


def cluttered(key, slot_kinds=obs_lib.DEFAULT_SLOTS) -> Layout:
    """Cluttered Static Course: a dense field of static pillars of mixed shapes.

    * Start: (0, 0); goal: (6.0, U(-0.3, 0.3)); start yaw towards the goal +- U(0.2).
    * Pillars: every box, cylinder and capsule slot (14 with the default slots) is
      used with probability 0.85, uniform in x in [1, 5] m and |y| <= 1.75 m, yaw
      U(-pi, pi), standing on the floor, height U(1.2, 2.0) m. Boxes: half sides
      U(0.1, 0.3) m; cylinders: radius U(0.1, 0.3) m; capsules (poles, not people):
      radius U(0.08, 0.2) m. Spheres are unused.
    * Always passable: a random lane (start -> (2, U(-1, 1)) -> (4, U(-1, 1)) ->
      goal) is kept free: every footprint is pushed at least LANE_HALF_WIDTH = 0.5 m
      (plus its circumscribed radius) off it, or dropped. A path 1.0 m wide therefore
      always exists (checked by :func:`free_path_exists` for a 0.4 m disc).
      Footprints within 1.0 m of the start or goal are dropped.
    * Time limit: 25 s.
    """
    return _pillar_course(key, slot_kinds, length=6.0, goal_lat=0.3, lane_lat=1.0,
                          region_lat=1.75, fill_prob=0.85, box_half=(0.1, 0.3),
                          round_radius=(0.1, 0.3), pole_radius=(0.08, 0.2), height=(1.2, 2.0))


def ablation(key, slot_kinds=obs_lib.DEFAULT_SLOTS) -> Layout:
    """Ablation course (the paper's Table II / Fig. 3): a 6 m task space with random static
    obstacles.

    * Start: (0, 0); goal: (6.0, U(-0.2, 0.2)); start yaw towards the goal +- U(0.2).
    * Obstacles: every box, cylinder and capsule slot used with probability 0.45
      (about 6 of 14 with the default slots), x uniform in [1, 5] m, y ~ N(0, 0.6)
      clipped to |y| <= 1.5 m (so most stand near the straight path), height
      U(0.6, 1.6) m. Boxes: half sides U(0.15, 0.5) m (blocks); cylinders: radius
      U(0.15, 0.4) m; capsules (poles): radius U(0.1, 0.25) m.
    * Always passable: the same free-lane construction as :func:`cluttered` with lane
      waypoints at y = U(-0.8, 0.8).
    * Time limit: 20 s.
    """
    return _pillar_course(key, slot_kinds, length=6.0, goal_lat=0.2, lane_lat=0.8,
                          region_lat=1.5, fill_prob=0.45, box_half=(0.15, 0.5),
                          round_radius=(0.15, 0.4), pole_radius=(0.1, 0.25), height=(0.6, 1.6),
                          lateral_std=0.6)


CROSS, ONCOMING, BEHIND = 0, 1, 2


def dynamic(key, slot_kinds=obs_lib.DEFAULT_SLOTS) -> Layout:
    """Dynamic Agents: people walking across, against and along the robot's path.

    * Start: (0, 0); goal: (U(5.5, 6.5), U(-0.3, 0.3)); start yaw towards the goal +-
      U(0.2). No static obstacles.
    * People (capsule slots, ``human=True``, standing on the floor): U{3..6} of them
      (at most the number of capsule slots), radius U(0.2, 0.3) m, height U(1.5, 1.85)
      m, walking at constant velocity for the whole episode. Each has a role:

      - *crossing* (perpendicular to the path +- 0.3 rad, from a random side) at
        U(0.4, 1.2) m/s, timed to cross the path where a robot walking at 0.8 m/s
        would be after U(1.5, 6) s;
      - *oncoming* (against the path +- 0.15 rad) at U(0.4, 1.2) m/s, starting U(1.2,
        2.5) m beyond the goal, U(-0.5, 0.5) m off the path;
      - *from behind* (along the path +- 0.05 rad) at U(1.0, 1.2) m/s, faster than the
        robot, starting U(1.5, 3.0) m behind the start, U(-0.4, 0.4) m off the path.

      The first person approaches from behind in half of the trials (else crosses);
      the others cross (60 %) or come towards the robot (40 %).
      People within 1.0 m of the start or goal at t = 0 are dropped.
    * Time limit: 25 s.
    """
    kinds, rank, count = _ranks(slot_kinds)
    _require("dynamic", count, obs_lib.CAPSULE, 1)
    dr = _Draw(key, len(slot_kinds))
    k = len(slot_kinds)
    start = jnp.zeros(2)
    goal = jnp.array([dr.u(5.5, 6.5), dr.u(-0.3, 0.3)])
    path = goal - start
    length = jnp.linalg.norm(path)
    along = path / length
    perp = jnp.array([-along[1], along[0]])
    heading0 = jnp.arctan2(along[1], along[0])
    rank_j = jnp.asarray(rank)
    is_cap = jnp.asarray(kinds == obs_lib.CAPSULE)
    n_people = jnp.minimum(jnp.floor(dr.u(3.0, 7.0)), 6.0).astype(jnp.int32)
    behind_first = dr.u(0.0, 1.0) < 0.5
    role = jnp.where(dr.row() < 0.6, CROSS, ONCOMING)
    role = jnp.where(rank_j == 0, jnp.where(behind_first, BEHIND, CROSS), role)

    speed = jnp.where(role == BEHIND, dr.row(1.0, 1.2), dr.row(0.4, 1.2))
    side = dr.signs()
    # Crossing: at the meeting time t_c the person is on the path where the robot would be.
    t_c = dr.row(1.5, 6.0)
    s_meet = jnp.minimum(NOMINAL_ROBOT_SPEED * t_c, 0.85 * length)
    h_cross = heading0 - side * jnp.pi / 2 + dr.row(-0.3, 0.3)
    meet = start[None] + s_meet[:, None] * along[None]
    d_cross = jnp.stack([jnp.cos(h_cross), jnp.sin(h_cross)], -1)
    p_cross = meet - d_cross * (speed * t_c)[:, None]
    # Oncoming: from beyond the goal towards the start.
    h_on = heading0 + jnp.pi + dr.row(-0.15, 0.15)
    p_on = (start[None] + (length + dr.row(1.2, 2.5))[:, None] * along[None]
            + dr.row(-0.5, 0.5)[:, None] * perp[None])
    # From behind: overtaking along the path.
    h_be = heading0 + dr.row(-0.05, 0.05)
    p_be = (start[None] - dr.row(1.5, 3.0)[:, None] * along[None]
            + dr.row(-0.4, 0.4)[:, None] * perp[None])

    xy = jnp.where((role == CROSS)[:, None], p_cross, jnp.where((role == ONCOMING)[:, None],
                                                                 p_on, p_be))
    heading = jnp.where(role == CROSS, h_cross, jnp.where(role == ONCOMING, h_on, h_be))
    vel = jnp.stack([jnp.cos(heading), jnp.sin(heading), jnp.zeros(k)], -1) * speed[:, None]
    radius = dr.row(0.2, 0.3)
    height = dr.row(1.5, 1.85)
    size = jnp.stack([radius, height / 2 - radius, jnp.zeros(k)], -1)
    pos = jnp.concatenate([xy, height[:, None] / 2], -1)
    active = is_cap & (rank_j < n_people)
    o = obs_lib.empty(slot_kinds)
    o = o.replace(pos=jnp.where(is_cap[:, None], pos, o.pos),
                  size=jnp.where(is_cap[:, None], size, o.size),
                  vel=jnp.where(active[:, None], vel, 0.0), yaw=jnp.where(is_cap, heading, o.yaw),
                  active=active, human=is_cap)
    o = _finish(o, start, goal)
    return Layout(obstacles=o, start=_start_pose(dr, start, goal, 0.2), goal=goal,
                  joystick=jnp.array(False))


SCENARIOS = {"suspended": suspended, "narrow": narrow, "cluttered": cluttered,
             "dynamic": dynamic, "ablation": ablation}
PAPER_SCENARIOS = ("suspended", "narrow", "cluttered", "dynamic")  # Table III (success rates)


def _check_name(name: str) -> None:
    if name not in SCENARIOS:
        raise ValueError(f"unknown scenario {name!r}; known scenarios: {', '.join(SCENARIOS)}")


def make_layout(name: str, key, slot_kinds=obs_lib.DEFAULT_SLOTS) -> Layout:
    """The layout of scenario ``name`` for ``key`` (raises ValueError for unknown names)."""
    _check_name(name)
    return SCENARIOS[name](key, tuple(slot_kinds))


def time_limit_steps(name: str, ctrl_dt: float) -> int:
    """The scenario's time limit in control steps."""
    _check_name(name)
    return int(round(TIME_LIMIT_S[name] / ctrl_dt))


def trial_keys(name: str, seed: int, num_trials: int) -> jax.Array:
    """Per-trial keys of a scenario: the same (name, seed) give the same keys (and hence
    layouts) in every run and for every policy; scenarios get unrelated streams."""
    _check_name(name)
    base = jax.random.fold_in(jax.random.PRNGKey(seed), zlib.crc32(name.encode()) & 0x7FFFFFFF)
    return jax.vmap(lambda i: jax.random.fold_in(base, i))(jnp.arange(num_trials))


def make_layouts(name: str, keys, slot_kinds=obs_lib.DEFAULT_SLOTS) -> Layout:
    """Layouts for a batch of keys [N] (leading axis N on every leaf)."""
    _check_name(name)
    return _batched(name, tuple(slot_kinds))(keys)


_BATCHED = {}


def _batched(name, slot_kinds):
    fn = _BATCHED.get((name, slot_kinds))
    if fn is None:
        fn = jax.jit(jax.vmap(lambda k: SCENARIOS[name](k, slot_kinds)))
        _BATCHED[(name, slot_kinds)] = fn
    return fn


# ------------------------------------------------------------------ clearance check
_GRID_DIST = {}


def _grid_distance_fn(axis_z):
    fn = _GRID_DIST.get(axis_z)
    if fn is None:
        z0, z1 = jnp.asarray(axis_z[0]), jnp.asarray(axis_z[1])

        def dist(points, o):
            d = jax.vmap(lambda p: geometry.segment_distance(p, z0, z1, o)[0])(points)
            return jnp.min(d, axis=-1)

        fn = jax.jit(dist)
        _GRID_DIST[axis_z] = fn
    return fn


def clearance_grid(layout: Layout, resolution: float = 0.05, margin_x: float = 1.0,
                   margin_y: float = 3.0, axis_z=ROBOT_AXIS_Z):
    """D_obs (from the robot axis, :func:`shc.envs.geometry.segment_distance`) on a grid
    over the course: returns (xs [nx], ys [ny], distance [ny, nx]). The grid spans the
    start-goal box grown by ``margin_x`` along x and ``margin_y`` along y; obstacles
    are taken at their t = 0 positions."""
    s, g = np.asarray(layout.start[:2]), np.asarray(layout.goal)
    xs = np.arange(min(s[0], g[0]) - margin_x, max(s[0], g[0]) + margin_x + 1e-9, resolution)
    ys = np.arange(min(s[1], g[1]) - margin_y, max(s[1], g[1]) + margin_y + 1e-9, resolution)
    gx, gy = np.meshgrid(xs, ys)
    pts = np.stack([gx.ravel(), gy.ravel()], -1).astype(np.float32)
    # Pad to a power of two so every layout reuses one compiled program.
    n = len(pts)
    padded = np.zeros((1 << max(10, (n - 1).bit_length()), 2), np.float32)
    padded[:n] = pts
    o = jax.tree.map(np.asarray, layout.obstacles)
    d = np.asarray(_grid_distance_fn(tuple(axis_z))(padded, o))[:n]
    return xs, ys, d.reshape(gy.shape)


def free_path_exists(layout: Layout, radius: float = 0.4, resolution: float = 0.05,
                     axis_z=ROBOT_AXIS_Z, **grid_kw) -> bool:
    """Whether a disc of ``radius`` (centred on the robot axis) can move from the start to
    the goal without touching an obstacle (D_obs >= radius everywhere on the way),
    by a 4-connected flood fill on a :func:`clearance_grid` (host-side numpy/scipy;
    for tests and layout sanity checks, not inside jit)."""
    from scipy import ndimage

    xs, ys, d = clearance_grid(layout, resolution=resolution, axis_z=axis_z, **grid_kw)
    free = d >= radius
    labels, _ = ndimage.label(free)

    def cell(p):
        return int(np.argmin(np.abs(ys - p[1]))), int(np.argmin(np.abs(xs - p[0])))

    a, b = cell(np.asarray(layout.start[:2])), cell(np.asarray(layout.goal))
    return bool(free[a] and free[b] and labels[a] == labels[b])
