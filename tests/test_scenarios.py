"""Evaluation scenarios and the training curriculum (no MJX physics)."""

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from shc.envs import curriculum, geometry, scenarios
from shc.envs import obstacles as obs_lib

NAMES = tuple(scenarios.SCENARIOS)
NUM_KEYS = 50


@pytest.fixture(scope="module")
def layouts():
    """50 layouts per scenario (one batched, jitted generator call each), as numpy."""
    return {n: jax.device_get(scenarios.make_layouts(n, scenarios.trial_keys(n, 0, NUM_KEYS)))
            for n in NAMES}


def _one(batch, i):
    return jax.tree.map(lambda x: x[i], batch)


def test_registry_and_unknown_names_fail_clearly():
    assert set(NAMES) == {"suspended", "narrow", "cluttered", "dynamic", "ablation"}
    for fn in (lambda: scenarios.make_layout("stairs", jax.random.PRNGKey(0)),
               lambda: scenarios.time_limit_steps("stairs", 0.02),
               lambda: scenarios.trial_keys("stairs", 0, 2)):
        with pytest.raises(ValueError, match=r"unknown scenario 'stairs'.*suspended.*ablation"):
            fn()
    for n in NAMES:
        assert 20.0 <= scenarios.TIME_LIMIT_S[n] <= 30.0
        assert scenarios.time_limit_steps(n, 0.02) == round(scenarios.TIME_LIMIT_S[n] * 50)


def test_missing_slots_fail_clearly():
    with pytest.raises(ValueError, match=r"'narrow' needs 4 box"):
        scenarios.make_layout("narrow", jax.random.PRNGKey(0), (obs_lib.BOX,) * 2)
    with pytest.raises(ValueError, match=r"'dynamic' needs 1 capsule"):
        scenarios.make_layout("dynamic", jax.random.PRNGKey(0), (obs_lib.BOX,) * 4)


def test_layouts_are_deterministic_per_key(layouts):
    # One key alone (not batched, not jitted) gives the batched layout of that key.
    key = scenarios.trial_keys("suspended", 0, 3)[2]
    a = jax.device_get(scenarios.make_layout("suspended", key))
    for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(_one(layouts["suspended"], 2))):
        np.testing.assert_allclose(x, y, rtol=1e-5, atol=1e-5)
    for n in NAMES:
        # The same keys in another order: the same layouts, in that order.
        keys = scenarios.trial_keys(n, 0, NUM_KEYS)[::-1]
        b = jax.device_get(scenarios.make_layouts(n, keys))
        for x, y in zip(jax.tree.leaves(b), jax.tree.leaves(layouts[n])):
            np.testing.assert_allclose(x, y[::-1], rtol=1e-5, atol=1e-5)
        # Other keys, other layouts; other seeds, other keys.
        assert not np.allclose(layouts[n].goal[0], layouts[n].goal[1])
        assert not np.array_equal(scenarios.trial_keys(n, 0, 1), scenarios.trial_keys(n, 1, 1))
        # Slot arrays are the env's: fixed kinds, DEFAULT_SLOTS order.
        np.testing.assert_array_equal(layouts[n].obstacles.kind[0], obs_lib.DEFAULT_SLOTS)
        assert not layouts[n].joystick.any()


def test_layouts_are_always_passable(layouts):
    """A grid search finds a free path for a 0.4 m disc (a 0.8 m wide path) from start to
    goal in every one of 50 layouts per scenario (obstacles at t = 0)."""
    for n in NAMES:
        bad = [i for i in range(NUM_KEYS)
               if not scenarios.free_path_exists(_one(layouts[n], i), radius=0.4)]
        assert not bad, f"{n}: no free path in trials {bad}"


def _with_box(o, k, centre, half, yaw=0.0):
    """``o`` with slot ``k`` an active box at ``centre`` [3] of half sizes ``half`` [3]."""
    return o.replace(pos=o.pos.at[k].set(jnp.asarray(centre, jnp.float32)),
                     size=o.size.at[k].set(jnp.asarray(half, jnp.float32)),
                     yaw=o.yaw.at[k].set(yaw), active=o.active.at[k].set(True))


def test_clearance_check_detects_a_blocked_course():
    lay = scenarios.make_layout("narrow", jax.random.PRNGKey(3))
    o = lay.obstacles
    # A wall across the corridor's exit blocks the only way through.
    i = int(np.flatnonzero(np.asarray(o.kind) == obs_lib.BOX)[4])
    g = np.asarray(lay.goal)
    o = _with_box(o, i, [g[0] - 0.8, g[1], 0.8], [0.1, 6.0, 0.8])
    assert scenarios.free_path_exists(lay, radius=0.4)
    assert not scenarios.free_path_exists(lay.replace(obstacles=o), radius=0.4)


def test_narrow_corridor_is_the_way_through():
    """Plugging the corridor leaves no way to the goal within 10 m of the start-goal box
    on either side (the wings reach 11.5 m or more from the axis), for every one of 8
    trial layouts; open, the way through the corridor is there."""
    lays = scenarios.make_layouts("narrow", scenarios.trial_keys("narrow", 0, 8))
    for i in range(8):
        lay = _one(lays, i)
        o = lay.obstacles
        walls = np.asarray(o.pos[:2, :2])
        width = np.linalg.norm(walls[0] - walls[1]) - 2 * float(o.size[0, 1])
        mid = walls.mean(0)
        k = int(np.flatnonzero(np.asarray(o.kind) == obs_lib.BOX)[4])  # a free box slot
        plug = _with_box(o, k, [mid[0], mid[1], 0.8], [0.1, width / 2 + 0.05, 0.8], o.yaw[0])
        kw = dict(radius=0.4, resolution=0.1, margin_x=2.0, margin_y=10.0)
        assert scenarios.free_path_exists(lay, **kw), i
        assert not scenarios.free_path_exists(lay.replace(obstacles=plug), **kw), i


def test_narrow_straight_line_runs_into_the_walls(layouts):
    """The corridor's entrance is offset far enough that the straight start-goal line
    touches a wing or a wall (robot axis 0-1.3 m) in every one of the 50 layouts: a
    walk that does not step sideways cannot pass (with the old 0.3-0.8 m offset 13 of
    the first 30 lines kept 0.25 m away, a body radius)."""
    s = jnp.linspace(0.0, 1.0, 400)[:, None]
    for i in range(NUM_KEYS):
        lay = _one(layouts["narrow"], i)
        start, goal = jnp.asarray(lay.start[:2]), jnp.asarray(lay.goal)
        o = jax.tree.map(jnp.asarray, lay.obstacles)
        pts = start + (goal - start) * s
        d = jax.vmap(lambda p: jnp.min(geometry.segment_distance(
            p, jnp.asarray(0.0), jnp.asarray(1.3), o)[0]))(pts)
        assert float(jnp.min(d)) < 0.05, i


def test_layout_feasibility_counts_blocked_layouts():
    """bench.layout_feasibility's shares against layouts whose answer is known: a narrow
    course as generated (passable for a 0.4 m disc, as the test above asserts) and the
    same course with its exit walled off (not passable), so one of two is free; an
    obstacle-free level-0 training batch is always free; and the level-1 batch's active
    counts are the generator's own."""
    from bench import layout_feasibility as lf

    lay = scenarios.make_layout("narrow", jax.random.PRNGKey(3))
    o = lay.obstacles
    i = int(np.flatnonzero(np.asarray(o.kind) == obs_lib.BOX)[4])
    g = np.asarray(lay.goal)
    blocked = lay.replace(obstacles=o.replace(
        pos=o.pos.at[i].set(jnp.array([g[0] - 0.8, g[1], 0.8])),
        size=o.size.at[i].set(jnp.array([0.1, 6.0, 0.8])), yaw=o.yaw.at[i].set(0.0),
        active=o.active.at[i].set(True)))
    pair = jax.device_get(jax.tree.map(lambda a, b: jnp.stack([a, b]), lay, blocked))
    row = lf.passability(pair, [0.4])
    assert row["layouts"] == 2 and row["free"] == {"0.4": 0.5}
    assert row["active_mean"] == pytest.approx(np.asarray(pair.obstacles.active).sum(-1).mean())

    row0 = lf.passability(lf.goal_layouts(0.0, 3, seed=0), [0.3, 0.8])
    assert row0["active_mean"] == 0 and row0["free"] == {"0.3": 1.0, "0.8": 1.0}
    b1 = lf.goal_layouts(1.0, 3, seed=0)
    assert not np.asarray(b1.joystick).any()
    most = int(np.asarray(b1.obstacles.active).sum(-1).max())
    assert most > 0 and lf.passability(b1, [0.4])["active_max"] == most
    with pytest.raises(ValueError, match=r"--levels must be curriculum difficulties"):
        lf.check_levels([0.5, 1.5])
    with pytest.raises(ValueError, match=r"--radii must be positive"):
        lf.check_radii([0.0])


def test_training_lane_keeps_a_way_through_the_static_obstacles():
    """``env.layout.lane_half_width`` > 0: every level-1 layout of static obstacles lets a
    0.4 m disc through (several do not without the lane, same keys), the walking people
    are exactly those drawn without it, and the other slots' draws are kept (the lane
    only moves or drops static slots)."""
    from bench import layout_feasibility as lf

    base = scenarios.default_training_config()
    assert base.lane_half_width == 0.0  # off by default: the training distribution as before
    static = base.copy_and_resolve_references()
    static.dynamic_prob = 0.0
    lane = static.copy_and_resolve_references()
    lane.lane_half_width = 0.5
    n = 30
    without, with_lane = lf.goal_layouts(1.0, n, 0, static), lf.goal_layouts(1.0, n, 0, lane)
    blocked = [i for i in range(n) if not scenarios.free_path_exists(_one(without, i), 0.4)]
    assert blocked  # the check below is not vacuous for these keys
    assert all(scenarios.free_path_exists(_one(with_lane, i), 0.4) for i in range(n))
    for x, y in ((without.goal, with_lane.goal), (without.start, with_lane.start),
                 (without.obstacles.size, with_lane.obstacles.size)):
        np.testing.assert_array_equal(x, y)

    people = base.copy_and_resolve_references()
    people.dynamic_prob = 1.0
    people_lane = people.copy_and_resolve_references()
    people_lane.lane_half_width = 0.5
    a, b = lf.goal_layouts(1.0, 8, 1, people), lf.goal_layouts(1.0, 8, 1, people_lane)
    moving = np.linalg.norm(np.asarray(a.obstacles.vel), axis=-1) > 0
    assert moving.any()
    np.testing.assert_array_equal(np.asarray(a.obstacles.pos)[moving],
                                  np.asarray(b.obstacles.pos)[moving])
    np.testing.assert_array_equal(np.asarray(a.obstacles.active)[moving],
                                  np.asarray(b.obstacles.active)[moving])


@jax.jit
def _start_goal_clear(batch):
    o = batch.obstacles
    z0, z1 = jnp.asarray(0.0), jnp.asarray(1.3)
    ds = jax.vmap(lambda p, oo: geometry.segment_distance(p, z0, z1, oo)[0])(
        batch.start[:, :2], o)
    dg = jax.vmap(lambda p, oo: geometry.segment_distance(p, z0, z1, oo)[0])(batch.goal, o)
    return jnp.min(ds), jnp.min(dg)


def test_scenario_dimensions(layouts):
    for n in NAMES:
        ds, dg = (float(x) for x in _start_goal_clear(layouts[n]))
        assert ds > scenarios.START_CLEAR and dg > scenarios.START_CLEAR, n
        act = layouts[n].obstacles.active
        assert np.all(np.abs(layouts[n].obstacles.pos[act][:, :2]) < 50), n

    # Suspended: one box, underside in (0.55, 1.25) m, 0.8-1.5 m across, on the straight path.
    L = layouts["suspended"]
    o = L.obstacles
    assert np.all(o.active.sum(1) == 1)
    i = o.active
    bottom = o.pos[i][:, 2] - o.size[i][:, 2]
    assert np.all((bottom > 0.55) & (bottom < 1.25))
    assert np.all((2 * o.size[i][:, 1] >= 0.8) & (2 * o.size[i][:, 1] <= 1.5))
    # The straight start-goal line crosses the footprint (D_obs 0 somewhere on it).
    frac = jnp.linspace(0.0, 1.0, 400)

    @jax.jit
    def line_min(start, goal, oo):
        pts = start[None] + frac[:, None] * (goal - start)[None]
        return jnp.min(jax.vmap(lambda p: geometry.segment_distance(
            p, jnp.asarray(0.0), jnp.asarray(1.3), oo)[0])(pts))

    d = np.asarray(jax.vmap(line_min)(jnp.asarray(L.start[:, :2]), jnp.asarray(L.goal), o))
    assert np.all(d < 1e-3)
    assert np.all((np.linalg.norm(L.goal - L.start[:, :2], axis=-1) > 5.0)
                  & (np.linalg.norm(L.goal - L.start[:, :2], axis=-1) < 7.0))

    # Narrow: 4 walls; corridor 1.0-1.4 m wide, 2.5-4 m long, axis 0.3-0.8 m off the start.
    o = layouts["narrow"].obstacles
    assert np.all(o.active.sum(1) == 4)
    walls = o.pos[:, :2, :2]  # the two long walls are box slots 0 and 1
    half_t = o.size[:, 0, 1]
    gap = np.linalg.norm(walls[:, 0] - walls[:, 1], axis=-1) - 2 * half_t
    assert np.all((gap > 1.0 - 1e-4) & (gap < 1.4 + 1e-4))
    length = 2 * o.size[:, 0, 0]
    assert np.all((length >= 2.5) & (length <= 4.0))
    axis_y = walls.mean(1)[:, 1] - layouts["narrow"].start[:, 1]
    # (axis turned by <= 0.1 rad about the entrance: its centre moves <= 0.2 m sideways)
    assert np.all((np.abs(axis_y) > 1.2 - 0.21) & (np.abs(axis_y) < 1.8 + 0.21))
    assert np.any(axis_y > 0) and np.any(axis_y < 0)
    assert np.all(layouts["narrow"].goal[:, 0] > (walls[:, 0, 0] + o.size[:, 0, 0]))
    # Entrance wings (box slots 2, 3): their outer ends 11.5-12.7 m from the axis, so
    # that a way around the corridor is longer than the time limit allows.
    wing_c, wing_half = o.pos[:, 2:4, :2], o.size[:, 2:4, 1]
    axis_c = walls.mean(1)
    d_axis = np.abs(np.einsum("nkd,nd->nk", wing_c - axis_c[:, None], np.stack(
        [-np.sin(o.yaw[:, 0]), np.cos(o.yaw[:, 0])], -1)))
    outer = d_axis + wing_half
    assert np.all((outer > 11.5 - 1e-3) & (outer < 12.7 + 1e-3)), outer.min()

    # Cluttered: dense, mixed static pillars.
    o = layouts["cluttered"].obstacles
    assert o.active.sum(1).mean() >= 10
    for kind in (obs_lib.BOX, obs_lib.CYLINDER, obs_lib.CAPSULE):
        assert np.any(o.active & (o.kind == kind))
    assert np.all(np.abs(o.vel) == 0) and not np.any(o.human & o.active)

    # Dynamic: people on the floor, 0.2-0.3 m radius, 0.4-1.2 m/s, some from behind.
    L = layouts["dynamic"]
    o = L.obstacles
    a = o.active
    assert np.all(o.kind[a] == obs_lib.CAPSULE) and np.all(o.human[a])
    assert np.all(a.sum(1) >= 2)
    r = o.size[a][:, 0]
    assert np.all((r >= 0.2) & (r <= 0.3))
    np.testing.assert_allclose(o.pos[a][:, 2] - o.size[a][:, 1] - r, 0.0, atol=1e-5)
    speed = np.linalg.norm(o.vel[a], axis=-1)
    assert np.all((speed >= 0.4 - 1e-5) & (speed <= 1.2 + 1e-5))
    along = L.goal - L.start[:, :2]
    along /= np.linalg.norm(along, axis=-1, keepdims=True)
    rel = o.pos[..., :2] - L.start[:, None, :2]
    behind = a & (np.sum(rel * along[:, None], -1) < 0) & (
        np.sum(o.vel[..., :2] * along[:, None], -1) > 0.9)
    oncoming = a & (np.sum(o.vel[..., :2] * along[:, None], -1) < -0.3)
    crossing = a & (np.abs(np.sum(o.vel[..., :2] * along[:, None], -1))
                    < 0.5 * np.linalg.norm(o.vel[..., :2], axis=-1))
    n_behind = behind.any(1).sum()
    assert 5 < n_behind < NUM_KEYS - 5  # "in some trials"
    assert oncoming.any() and crossing.any()

    # Ablation: the 6 m course with random static obstacles.
    L = layouts["ablation"]
    np.testing.assert_allclose(L.goal[:, 0] - L.start[:, 0], 6.0)
    assert 3 <= L.obstacles.active.sum(1).mean() <= 9
    assert np.all(L.obstacles.vel == 0)


def test_training_layout_api_unchanged():
    cfg = scenarios.default_training_config()
    lay = scenarios.training_layout(jax.random.PRNGKey(0), obs_lib.DEFAULT_SLOTS, cfg, 1.0)
    assert lay.obstacles.pos.shape == (len(obs_lib.DEFAULT_SLOTS), 3)
    o = scenarios.random_obstacles(jax.random.PRNGKey(1), obs_lib.DEFAULT_SLOTS, jnp.zeros(2),
                                   jnp.array([5.0, 0.0]), cfg, 0.0)
    assert not bool(o.active.any())  # difficulty 0: no obstacles


def test_training_layouts_clear_start_and_goal_by_d_obs():
    """No active obstacle within ``clear_radius`` of D_obs (from the robot's axis, as
    the evaluation scenarios measure it) of the start or the goal, over 512 layouts at
    difficulty 1 (from the obstacle centres, a 1 m wall put the start 0.5 m from its
    face)."""
    cfg = scenarios.default_training_config()
    keys = jax.random.split(jax.random.PRNGKey(12), 512)
    batch = jax.jit(jax.vmap(lambda k: scenarios.training_layout(
        k, obs_lib.DEFAULT_SLOTS, cfg, 1.0)))(keys)
    ds, dg = (float(x) for x in _start_goal_clear(batch))
    assert ds > cfg.clear_radius and dg > cfg.clear_radius, (ds, dg)
    assert float(batch.obstacles.active.sum(1).mean()) > 2  # the layouts are not emptied


def test_training_obstacle_draws_are_independent():
    """Every drawn quantity has a key of its own: a sphere's radius does not fix its
    height, a capsule's radius its length, a pillar's radius its height, a box's size
    whether it is used (one key shared by two draws made these correlations 1.0)."""
    cfg = scenarios.default_training_config()
    slots = obs_lib.DEFAULT_SLOTS
    keys = jax.random.split(jax.random.PRNGKey(11), 2000)
    o = jax.jit(jax.vmap(lambda k: scenarios.random_obstacles(
        k, slots, jnp.zeros(2), jnp.array([6.0, 0.0]), cfg, 1.0)))(keys)
    size, pos, active = (np.asarray(x) for x in (o.size, o.pos, o.active))
    kinds = np.asarray(slots)

    def first(kind):
        return int(np.flatnonzero(kinds == kind)[0])

    sph, cap, cyl, box = (first(k) for k in (obs_lib.SPHERE, obs_lib.CAPSULE,
                                              obs_lib.CYLINDER, obs_lib.BOX))
    pairs = {"sphere radius / height": (size[:, sph, 0], pos[:, sph, 2]),
             "capsule radius / half-length": (size[:, cap, 0], size[:, cap, 1]),
             "pillar radius / half-height": (size[:, cyl, 0], size[:, cyl, 1]),
             "box half-x / used": (size[:, box, 0], active[:, box].astype(float))}
    for name, (a, b) in pairs.items():
        assert abs(np.corrcoef(a, b)[0, 1]) < 0.1, (name, np.corrcoef(a, b)[0, 1])


# ----------------------------------------------------------------------- curriculum
def test_curriculum_settings_are_checked():
    """Swapped bounds, negative steps and an EMA outside (0, 1] are refused by name."""
    for key, value, msg in (("min_level", 0.8, "min_level <= max_level"),
                            ("max_level", 1.5, "max_level <= 1"),
                            ("step_down", -0.1, "step_down must be >= 0"),
                            ("ema", 0.0, "ema must lie in")):
        cfg = curriculum.default_config()
        if key == "min_level":
            cfg.max_level = 0.2
        cfg[key] = value
        with pytest.raises(ValueError, match=msg):
            curriculum.init(4, cfg)
    curriculum.init(4, curriculum.default_config())


def test_curriculum_rises_with_success_and_falls_with_failure():
    cfg = curriculum.default_config()
    cfg.init_level = 0.5
    s = curriculum.init(4, cfg)
    np.testing.assert_allclose(curriculum.levels(s), 0.5)
    done = jnp.array([1.0, 1.0, 1.0, 0.0])
    succ = jnp.array([1.0, 0.0, 0.0, 1.0])  # env 3 is not done: ignored
    fail = jnp.array([0.0, 1.0, 0.0, 1.0])
    upd = jax.jit(functools.partial(curriculum.update, cfg=cfg))
    s1 = upd(s, done, succ, fail)
    np.testing.assert_allclose(curriculum.levels(s1),
                               [0.5 + cfg.step_up, 0.5 - cfg.step_down, 0.5, 0.5], atol=1e-6)
    np.testing.assert_array_equal(s1.episodes, [1, 1, 1, 0])
    for _ in range(40):
        s1 = upd(s1, jnp.ones(4), jnp.array([1.0, 0, 0, 0]), jnp.array([0.0, 1, 0, 0]))
    lv = np.asarray(curriculum.levels(s1))
    assert lv[0] == cfg.max_level and lv[1] == cfg.min_level and lv.dtype == np.float32
    summ = curriculum.summary(s1, cfg.ema)
    assert summ["curriculum/level_max"] == 1.0
    # bias-corrected success: env 0 always succeeded (1), the others never (0)
    assert float(summ["curriculum/success_rate"]) == pytest.approx(0.25, rel=1e-5)


def test_curriculum_levels_drive_per_env_training_difficulty():
    from shc.envs import nav

    s = curriculum.init(4, curriculum.default_config())
    s = s.replace(level=jnp.array([0.0, 0.0, 1.0, 1.0]))
    p = curriculum.apply(nav.EnvParams(), s)
    axes = curriculum.params_axes(p)
    assert axes.difficulty == 0 and axes.friction is None
    cfg = scenarios.default_training_config()
    cfg.joystick_prob = 0.0

    def layout(params, key):
        return scenarios.training_layout(key, obs_lib.DEFAULT_SLOTS, cfg, params.difficulty)

    keys = jax.random.split(jax.random.PRNGKey(0), 4)
    lay = jax.jit(jax.vmap(layout, in_axes=(axes, 0)))(p, keys)
    n = np.asarray(lay.obstacles.active.sum(1))
    assert n[0] == 0 and n[1] == 0 and n[2] > 0 and n[3] > 0
