"""The G1 navigation environment: model, geometry, rewards/costs, physics, resets."""


import dataclasses
import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

from conftest import nominal_params, step_quantities
from shc.envs import geometry, nav, robot, rewards
from shc.envs import obstacles as obs_lib


# ----------------------------------------------------------------------------- model
def test_model_loads_with_and_without_meshes():
    lean, info = robot.compile_scene(strip_meshes=True)
    full, _ = robot.compile_scene(strip_meshes=False, contacts="menagerie")
    assert lean.nmesh == 0 and full.nmesh > 0
    assert lean.nu == full.nu == 29 and lean.nq == full.nq == 36
    assert lean.npair == 6 and full.npair == 49
    # Stripping meshes leaves the dynamics alone (mesh geoms have density 0).
    np.testing.assert_allclose(lean.body_mass, full.body_mass)
    # Obstacle slots: mocap, no contacts, parked.
    for g in info.obstacle_geom_ids:
        assert lean.geom_contype[g] == 0 and lean.geom_conaffinity[g] == 0
    assert np.all(lean.body_mocapid[info.obstacle_body_ids] >= 0)
    np.testing.assert_allclose(lean.body_pos[info.obstacle_body_ids], [robot.PARK_POS] * 16)


def test_missing_model_names_the_variable(tmp_path, monkeypatch):
    monkeypatch.setenv("MENAGERIE_ROOT", str(tmp_path))
    with pytest.raises(robot.ModelNotFoundError, match="MENAGERIE_ROOT"):
        robot.compile_scene()


def test_lidar_site_is_mounted_upside_down():
    m, info = robot.compile_scene()
    d = mujoco.MjData(m)
    mujoco.mj_resetDataKeyframe(m, d, m.key("home").id)
    mujoco.mj_forward(m, d)
    torso = d.xmat[info.torso_body_id].reshape(3, 3)
    site = d.site_xmat[info.lidar_site_id].reshape(3, 3)
    rel = torso.T @ site  # site frame in the torso frame
    # URDF rpy = Rz(yaw) Ry(pitch) Rx(roll): roll pi turns the sensor z axis down, the
    # 0.0511 rad pitch then tilts it about the torso y axis.
    np.testing.assert_allclose(rel[:, 2], [-np.sin(0.0511), 0.0, -np.cos(0.0511)], atol=1e-6)
    np.testing.assert_allclose(rel[:, 1], [0.0, -1.0, 0.0], atol=1e-6)
    np.testing.assert_allclose(m.site_pos[info.lidar_site_id], robot.LIDAR_MOUNT_POS)


def test_unknown_config_values_fail_clearly():
    cfg = nav.default_config()
    cfg.costs = ("cbf", "nope")
    with pytest.raises(ValueError, match="nope"):
        nav.NavEnv(cfg)
    cfg = nav.default_config()
    cfg.slots = ("box", "pyramid")
    with pytest.raises(ValueError, match="pyramid"):
        nav.NavEnv(cfg)
    for bad in (0.0, 1.5):
        cfg = nav.default_config()
        cfg.base_acc_ema = bad
        with pytest.raises(ValueError, match="base_acc_ema"):
            nav.NavEnv(cfg)


def test_lidar_self_occlusion_is_a_config_key(g1_env):
    """``env.lidar.self_occlusion`` (README) is a key of every G1 variant's config, so the
    command line can set it; on, the robot's links but the torso's occlude."""
    from configs import g1 as g1_configs
    from shc.envs import lidar_obs
    from shc.lidar import sensor

    for variant in ("p3o_cbf", "p3o", "ppo_shaping", "ppo_lag", "locomotion", "smoke"):
        assert g1_configs.get_config(variant).env.lidar.self_occlusion is False, variant
    cfg = sensor.default_config()
    cfg.n_rays, cfg.self_occlusion = 128, True
    lo = lidar_obs.LidarObs(cfg, g1_env)
    m, info = g1_env.mj_model, g1_env.info
    ids, robot_ids = (set(np.asarray(x).tolist()) for x in (lo.occluder_ids,
                                                             info.robot_geom_ids))
    assert ids and ids < robot_ids  # the torso's geoms do not occlude
    assert all(m.geom_bodyid[g] != info.torso_body_id for g in ids)
    cfg.self_occlusion = False
    assert lidar_obs.LidarObs(cfg, g1_env).occluder_ids is None


# -------------------------------------------------------------------------- geometry
def _layout(kind, pos, size, yaw=0.0, vel=(0.0, 0.0, 0.0), human=False):
    o = obs_lib.empty((kind,))
    return o.replace(pos=jnp.array([pos], jnp.float32), size=jnp.array([size], jnp.float32),
                     yaw=jnp.array([yaw], jnp.float32), vel=jnp.array([vel], jnp.float32),
                     active=jnp.array([True]), human=jnp.array([human]))


_MJ = robot.MJ_GEOM_TYPE


def test_d_obs_matches_mujoco_geom_distance():
    """D_obs from the robot axis equals MuJoCo's mj_geomDistance to a thin capsule axis."""
    rng = np.random.default_rng(0)
    z0, z1, r_axis = 0.0, 1.3, 1e-4
    fn = jax.jit(lambda p, o: geometry.segment_distance(p, jnp.asarray(z0), jnp.asarray(z1), o))
    for trial in range(40):
        kind = int(rng.integers(4))
        size = {obs_lib.BOX: rng.uniform(0.05, 0.6, 3),
                obs_lib.CAPSULE: [rng.uniform(0.1, 0.4), rng.uniform(0.1, 0.8), 0.0],
                obs_lib.CYLINDER: [rng.uniform(0.1, 0.4), rng.uniform(0.1, 0.8), 0.0],
                obs_lib.SPHERE: [rng.uniform(0.1, 0.4), 0.0, 0.0]}[kind]
        pos = [rng.uniform(-2, 2), rng.uniform(-2, 2), rng.uniform(-0.5, 2.5)]
        yaw = rng.uniform(-np.pi, np.pi)
        p_xy = rng.uniform(-1, 1, 2)
        spec = mujoco.MjSpec()
        spec.worldbody.add_geom(type=mujoco.mjtGeom.mjGEOM_CAPSULE,
                                size=[r_axis, (z1 - z0) / 2, 0],
                                pos=[p_xy[0], p_xy[1], (z0 + z1) / 2])
        q = obs_lib.yaw_quat(jnp.asarray(yaw))
        spec.worldbody.add_geom(type=_MJ[kind], size=list(size), pos=pos, quat=list(np.asarray(q)))
        m = spec.compile()
        d = mujoco.MjData(m)
        mujoco.mj_forward(m, d)
        ref = mujoco.mj_geomDistance(m, d, 0, 1, 50.0, np.zeros(6)) + r_axis
        dist, normal, closest = fn(jnp.asarray(p_xy, jnp.float32), _layout(kind, pos, size, yaw))
        if ref > 1e-3:  # outside: exact distance, normal and closest point
            assert abs(float(dist[0]) - ref) < 2e-4, (trial, kind, float(dist[0]), ref)
            np.testing.assert_allclose(np.linalg.norm(normal[0]), 1.0, atol=1e-5)
            # The closest point lies on the obstacle surface: its distance is ~0.
            pt = np.asarray(closest[0])
            spec2 = mujoco.MjSpec()
            spec2.worldbody.add_geom(type=mujoco.mjtGeom.mjGEOM_SPHERE, size=[1e-4, 0, 0], pos=pt)
            spec2.worldbody.add_geom(type=_MJ[kind], size=list(size), pos=pos,
                                     quat=list(np.asarray(q)))
            m2 = spec2.compile()
            d2 = mujoco.MjData(m2)
            mujoco.mj_forward(m2, d2)
            assert abs(mujoco.mj_geomDistance(m2, d2, 0, 1, 50.0, np.zeros(6))) < 1e-3
        else:
            assert float(dist[0]) < 1e-3


def test_suspended_platform_counts_at_horizontal_distance():
    # A platform hanging at chest height 1 m ahead: D_obs is the horizontal gap.
    o = _layout(obs_lib.BOX, (1.5, 0.0, 1.0), (0.5, 1.0, 0.05))
    d, n, _ = geometry.segment_distance(jnp.zeros(2), jnp.asarray(0.0), jnp.asarray(1.3), o)
    np.testing.assert_allclose(d[0], 1.0, atol=1e-6)
    np.testing.assert_allclose(n[0], [-1.0, 0.0, 0.0], atol=1e-6)
    # Above the head it is further, in 3D.
    o = _layout(obs_lib.BOX, (1.5, 0.0, 1.8), (0.5, 1.0, 0.05))
    d, _, _ = geometry.segment_distance(jnp.zeros(2), jnp.asarray(0.0), jnp.asarray(1.3), o)
    np.testing.assert_allclose(d[0], np.hypot(1.0, 0.45), atol=1e-6)


def test_sector_observation():
    o = obs_lib.empty((obs_lib.CYLINDER, obs_lib.CYLINDER)).replace(
        pos=jnp.array([[2.0, 0.0, 0.5], [0.0, -3.0, 0.5]]),
        size=jnp.array([[0.5, 0.5, 0.0], [0.5, 0.5, 0.0]]),
        vel=jnp.array([[-1.0, 0.0, 0.0], [0.0, 0.0, 0.0]]),
        active=jnp.array([True, True]))
    dist, _, closest = geometry.segment_distance(jnp.zeros(2), jnp.asarray(0.0),
                                                 jnp.asarray(1.3), o)
    z0, z1 = jnp.asarray(0.0), jnp.asarray(1.3)
    s = geometry.sector_observation(jnp.zeros(2), z0, z1, jnp.asarray(0.0), jnp.zeros(2), dist,
                                    closest, o)
    np.testing.assert_allclose(s[0], [1.5, -1.0, 0.0], atol=1e-5)  # ahead, approaching
    np.testing.assert_allclose(s[6], [2.5, 0.0, 0.0], atol=1e-5)  # to the right (-y)
    assert np.all(np.asarray(s[[1, 2, 3, 4, 5, 7], 0]) == 5.0)
    # Rotating the robot by +90 degrees moves the obstacle ahead to the right sector.
    s = geometry.sector_observation(jnp.zeros(2), z0, z1, jnp.asarray(np.pi / 2), jnp.zeros(2),
                                    dist, closest, o)
    np.testing.assert_allclose(s[6, 0], 1.5, atol=1e-5)
    np.testing.assert_allclose(s[4, 0], 2.5, atol=1e-5)
    # Walking along its heading (+y) at 0.5 m/s: velocities relative to the robot, in
    # its heading frame (x ahead, y left).
    s = geometry.sector_observation(jnp.zeros(2), z0, z1, jnp.asarray(np.pi / 2),
                                    jnp.array([0.0, 0.5]), dist, closest, o)
    np.testing.assert_allclose(s[6], [1.5, -0.5, 1.0], atol=1e-5)  # world (-1, -0.5)
    np.testing.assert_allclose(s[4], [2.5, -0.5, 0.0], atol=1e-5)  # static, behind


def _obstacle_points(kind, pos, yaw, size, h=0.01):
    """Points filling one obstacle's volume on a grid of spacing ~h (test reference)."""
    def axis(half):
        return np.linspace(-half, half, max(int(np.ceil(2 * half / h)) + 1, 2))
    if kind == obs_lib.BOX:
        x, y, z = np.meshgrid(axis(size[0]), axis(size[1]), axis(size[2]), indexing="ij")
        c, s = np.cos(yaw), np.sin(yaw)
        local = np.stack([x.ravel(), y.ravel(), z.ravel()], -1)
        return pos + local @ np.array([[c, s, 0], [-s, c, 0], [0, 0, 1]])
    r = size[0]
    hz = 0.0 if kind == obs_lib.SPHERE else size[1]
    x, y, z = np.meshgrid(axis(r), axis(r), axis(hz + (0 if kind == obs_lib.CYLINDER else r)),
                          indexing="ij")
    p = np.stack([x.ravel(), y.ravel(), z.ravel()], -1)
    if kind == obs_lib.CYLINDER:
        keep = np.hypot(p[:, 0], p[:, 1]) <= r
    else:  # capsule / sphere: within r of the core segment z in [-hz, hz]
        dz = np.maximum(np.abs(p[:, 2]) - hz, 0.0)
        keep = np.hypot(np.hypot(p[:, 0], p[:, 1]), dz) <= r
    return pos + p[keep]


def test_sector_observation_is_the_nearest_point_in_each_wedge():
    """Against brute force over points filling each obstacle: per 45-degree wedge of
    bearings, the smallest distance from the robot's axis to an obstacle point in it.
    A wall ahead spans three sectors (its closest point lies in one only); a sphere
    above the head, a suspended capsule, a pillar and a rotated box are seen in theirs."""
    kinds = (obs_lib.BOX, obs_lib.BOX, obs_lib.CYLINDER, obs_lib.CAPSULE, obs_lib.SPHERE)
    o = obs_lib.empty(kinds).replace(
        pos=jnp.array([[1.4, 0.2, 0.9], [-1.2, -1.0, 0.5], [-0.3, 1.6, 0.6],
                       [-1.5, 0.9, 1.6], [-0.1, -1.1, 1.75]]),
        yaw=jnp.array([0.25, 0.7, 0.0, 0.0, 0.0]),
        size=jnp.array([[0.1, 2.0, 0.9], [0.4, 0.15, 0.5], [0.25, 0.6, 0.0],
                        [0.15, 0.3, 0.0], [0.3, 0.0, 0.0]]),
        vel=jnp.array([[0.0, 0.3, 0.0], [0.0, 0.0, 0.0], [0.0, 0.0, 0.0],
                       [0.5, 0.0, 0.0], [0.0, 0.0, 0.0]]),
        active=jnp.ones(5, bool))
    p_xy, z0, z1, yaw = np.array([0.1, -0.05]), 0.0, 1.3, 0.1
    dist, _, closest = geometry.segment_distance(jnp.asarray(p_xy), jnp.asarray(z0),
                                                 jnp.asarray(z1), o)
    got = np.asarray(geometry.sector_observation(
        jnp.asarray(p_xy), jnp.asarray(z0), jnp.asarray(z1), jnp.asarray(yaw), jnp.zeros(2),
        dist, closest, o, max_range=5.0))
    width = 2 * np.pi / 8
    ref, owner = np.full(8, np.inf), np.full(8, -1)
    for k in range(5):
        pts = _obstacle_points(kinds[k], np.asarray(o.pos[k]), float(o.yaw[k]),
                               np.asarray(o.size[k]))
        rel = pts[:, :2] - p_xy
        gap = np.maximum(np.maximum(z0 - pts[:, 2], pts[:, 2] - z1), 0.0)
        d = np.hypot(np.linalg.norm(rel, axis=1), gap)
        sec = np.floor(np.mod(np.arctan2(rel[:, 1], rel[:, 0]) - yaw + width / 2, 2 * np.pi)
                       / width).astype(int) % 8
        for j in range(8):
            if np.any(sec == j) and d[sec == j].min() < ref[j]:
                ref[j], owner[j] = d[sec == j].min(), k
    ref = np.minimum(ref, 5.0)
    np.testing.assert_allclose(got[:, 0], ref, atol=0.015)  # the grid spacing
    assert owner[0] == owner[1] == owner[7] == 0, owner  # the wall spans three sectors
    assert np.all(ref < 5.0)
    c, s = np.cos(yaw), np.sin(yaw)
    for j in range(8):  # the nearest obstacle's velocity, in the heading frame
        v = np.asarray(o.vel[owner[j], :2])
        np.testing.assert_allclose(got[j, 1:], [c * v[0] + s * v[1], -s * v[0] + c * v[1]],
                                   atol=1e-6)


def test_segment_segment_distance_against_mujoco():
    rng = np.random.default_rng(1)
    f = jax.jit(geometry.segment_segment_distance)
    for _ in range(30):
        p = rng.uniform(-0.5, 0.5, (4, 3))
        spec = mujoco.MjSpec()
        for a, b in ((p[0], p[1]), (p[2], p[3])):
            spec.worldbody.add_geom(type=mujoco.mjtGeom.mjGEOM_CAPSULE, size=[0.01, 0, 0],
                                    fromto=list(a) + list(b))
        m = spec.compile()
        d = mujoco.MjData(m)
        mujoco.mj_forward(m, d)
        ref = mujoco.mj_geomDistance(m, d, 0, 1, 10.0, np.zeros(6)) + 0.02
        got = float(f(*map(jnp.asarray, p.astype(np.float32))))
        if ref > 1e-3:
            assert abs(got - ref) < 1e-4, (got, ref)


def test_segment_segment_distance_with_a_point_against_mujoco():
    """Either segment a point (a sphere's core): against MuJoCo's sphere-capsule distance."""
    rng = np.random.default_rng(2)
    f = jax.jit(geometry.segment_segment_distance)
    # The case that was wrong: segment (0,0,0)-(1,0,0), point (0.5,1,0) -> 1.0 (was 1.118).
    seg, pt = (jnp.zeros(3), jnp.array([1.0, 0, 0])), jnp.array([0.5, 1.0, 0])
    np.testing.assert_allclose(float(f(*seg, pt, pt)), 1.0, atol=1e-6)
    np.testing.assert_allclose(float(f(pt, pt, *seg)), 1.0, atol=1e-6)
    for _ in range(20):
        p = rng.uniform(-0.5, 0.5, (3, 3))
        spec = mujoco.MjSpec()
        spec.worldbody.add_geom(type=mujoco.mjtGeom.mjGEOM_CAPSULE, size=[0.01, 0, 0],
                                fromto=list(p[0]) + list(p[1]))
        spec.worldbody.add_geom(type=mujoco.mjtGeom.mjGEOM_SPHERE, size=[0.01, 0, 0],
                                pos=list(p[2]))
        m = spec.compile()
        d = mujoco.MjData(m)
        mujoco.mj_forward(m, d)
        ref = mujoco.mj_geomDistance(m, d, 0, 1, 10.0, np.zeros(6)) + 0.02
        a, b, c = map(jnp.asarray, p.astype(np.float32))
        if ref > 1e-3:
            assert abs(float(f(a, b, c, c)) - ref) < 1e-4, (float(f(a, b, c, c)), ref)
            assert abs(float(f(c, c, a, b)) - ref) < 1e-4, (float(f(c, c, a, b)), ref)


def test_link_contact_force_per_geom(g1_env):
    """k * depth per sample point: 3 points for a capsule along a wall, 1 for a sphere."""
    env, k, depth = g1_env, g1_env.cfg.link_stiffness, 0.01
    half, radius = np.asarray(env._geom_half), np.asarray(env._geom_radius)
    for i, points in ((int(np.argmin(half)), 1), (int(np.argmax(half)), 3)):
        assert (half[i] == 0) == (points == 1)  # the G1 has both: pelvis/head spheres
        seg_a = np.full((half.size, 3), 100.0, np.float32)
        seg_a[:, 0] += 3 * np.arange(half.size)  # far apart, far from the wall
        seg_b = seg_a.copy()
        seg_a[i], seg_b[i] = (0.0, -half[i], 1.0), (0.0, half[i], 1.0)
        o = obs_lib.empty()  # slot 0 a box; its face at x = radius - depth
        o = o.replace(pos=o.pos.at[0].set(jnp.array([radius[i] - depth + 0.5, 0.0, 1.0])),
                      size=o.size.at[0].set(jnp.array([0.5, 2.0, 2.0])),
                      active=o.active.at[0].set(True))
        force, hit = env._link_contacts(jnp.asarray(seg_a), jnp.asarray(seg_b), o)
        force = np.asarray(force)
        assert bool(hit)
        np.testing.assert_allclose(np.abs(force[i]), [points * k * depth, 0, 0], rtol=1e-3,
                                   atol=1e-3)
        assert np.all(np.delete(force, i, axis=0) == 0.0)


def test_link_contact_sees_a_box_edge_between_sample_points(g1_env):
    """A square pillar's vertical edge 1 cm past the core line of a horizontal foot
    capsule, midway between its middle and end sample points: MuJoCo's
    ``mj_geomDistance`` gives 3 cm of penetration, so it is a contact (three samples
    alone saw none)."""
    env = g1_env
    names = [mujoco.mj_id2name(env.mj_model, mujoco.mjtObj.mjOBJ_GEOM, int(g))
             for g in env.info.robot_geom_ids]
    i = names.index("left_foot2_collision")
    h, r = float(env._geom_half[i]), float(env._geom_radius[i])  # 0.0825, 0.02
    n_geoms = len(names)
    seg_a = np.full((n_geoms, 3), 100.0, np.float32)
    seg_a[:, 0] += 3 * np.arange(n_geoms)  # the other geoms far apart, far from the pillar
    seg_b = seg_a.copy()
    seg_a[i], seg_b[i] = (-h, 0.0, 0.5), (h, 0.0, 0.5)
    apex = np.array([h / 2, -0.01, 0.5])
    centre = apex + [0.0, 0.1 * np.sqrt(2), 0.0]  # a 0.2 m square turned 45 degrees
    o = obs_lib.empty()
    o = o.replace(pos=o.pos.at[0].set(jnp.asarray(centre, jnp.float32)),
                  size=o.size.at[0].set(jnp.array([0.1, 0.1, 1.0])),
                  yaw=o.yaw.at[0].set(np.pi / 4), active=o.active.at[0].set(True))
    spec = mujoco.MjSpec()
    spec.worldbody.add_geom(type=mujoco.mjtGeom.mjGEOM_CAPSULE, size=[r, 0, 0],
                            fromto=[-h, 0, 0.5, h, 0, 0.5])
    spec.worldbody.add_geom(type=mujoco.mjtGeom.mjGEOM_BOX, size=[0.1, 0.1, 1.0],
                            pos=list(centre), quat=[np.cos(np.pi / 8), 0, 0, np.sin(np.pi / 8)])
    m = spec.compile()
    d = mujoco.MjData(m)
    mujoco.mj_forward(m, d)
    assert -mujoco.mj_geomDistance(m, d, 0, 1, 1.0, None) == pytest.approx(0.03, abs=1e-3)
    _, hit = env._link_contacts(jnp.asarray(seg_a), jnp.asarray(seg_b), o)
    assert bool(hit)
    # moved 4 cm away (the edge 1 cm outside the capsule's surface): no contact
    o = o.replace(pos=o.pos.at[0, 1].add(0.04))
    _, hit = env._link_contacts(jnp.asarray(seg_a), jnp.asarray(seg_b), o)
    assert not bool(hit)


def test_foot_box_core_against_mujoco_box_distance(g1_env):
    """The foot box (half sizes 0.09 x 0.03 x 0.008) as its core capsule, against MuJoCo's
    box-box ``mj_geomDistance`` to tall pillars of any size, yaw and direction whose gap
    to the box is -1 to 3 cm: never nearer than the box (no contact the box does not
    have), and at most 12.4 mm farther (the footprint's rounded corners). The 2 cm capsule
    it was reached 2 cm past the toe and heel and missed 1 cm of each side."""
    env = g1_env
    names = [mujoco.mj_id2name(env.mj_model, mujoco.mjtObj.mjOBJ_GEOM, int(g))
             for g in env.info.robot_geom_ids]
    i = names.index("left_foot_box_collision")
    box = env.mj_model.geom_size[env.info.robot_geom_ids[i]]
    h, r = float(env._geom_half[i]), float(env._geom_radius[i])
    assert (h, r) == pytest.approx((box[0] - box[1], box[1]))
    a, b = jnp.array([-h, 0.0, 0.0]), jnp.array([h, 0.0, 0.0])
    dist = jax.jit(lambda o: geometry.segment_min_distance(a, b, o)[0] - r)
    rng = np.random.default_rng(4)
    errs = []
    for _ in range(60):
        yaw, ang = rng.uniform(0, np.pi), rng.uniform(0, 2 * np.pi)
        size = np.array([*rng.uniform(0.05, 0.3, 2), 1.0])
        spec = mujoco.MjSpec()
        spec.worldbody.add_geom(type=mujoco.mjtGeom.mjGEOM_BOX, size=list(box))
        spec.worldbody.add_body(mocap=True).add_geom(type=mujoco.mjtGeom.mjGEOM_BOX,
                                                     size=list(size))
        m = spec.compile()
        d = mujoco.MjData(m)
        d.mocap_quat[0] = [np.cos(yaw / 2), 0, 0, np.sin(yaw / 2)]

        def gap(t):
            d.mocap_pos[0] = t * np.array([np.cos(ang), np.sin(ang), 0.0])
            mujoco.mj_forward(m, d)
            return mujoco.mj_geomDistance(m, d, 0, 1, 1.0, None)

        target, lo, hi = rng.uniform(-0.01, 0.03), 0.0, 2.0
        for _ in range(30):  # the centre distance at which the gap is the target
            lo, hi = ((lo + hi) / 2, hi) if gap((lo + hi) / 2) < target else (lo, (lo + hi) / 2)
        true = gap(hi)
        o = obs_lib.empty()
        o = o.replace(pos=o.pos.at[0].set(jnp.asarray(d.mocap_pos[0], jnp.float32)),
                      size=o.size.at[0].set(jnp.asarray(size, jnp.float32)),
                      yaw=o.yaw.at[0].set(yaw), active=o.active.at[0].set(True))
        errs.append(float(dist(o)) - true)
    errs = np.array(errs)
    assert errs.min() > -1.5e-3, errs.min()  # the golden-section bound: 1.3 mm
    assert errs.max() < 0.0124 + 1.5e-3, errs.max()
    assert np.mean(np.abs(errs)) < 0.008


def test_self_collision_pairs_against_mujoco(g1_env):
    """Each self-collision pair's distance from the core segments, against MuJoCo's
    ``mj_geomDistance`` of the real geoms on random leg and arm poses: exact for capsule
    and sphere pairs, and within the foot box's bounds (13.2 mm short at a corner of its
    top or sole, 22 mm past them, per foot box of the pair)."""
    env = g1_env
    m = env.mj_model
    d = mujoco.MjData(m)
    ids = np.asarray(env.info.robot_geom_ids)
    pairs = np.asarray(env._self_pairs)
    radius = np.asarray(env._geom_radius)
    is_box = m.geom_type[ids] == mujoco.mjtGeom.mjGEOM_BOX
    seg_fn = jax.jit(lambda xpos, xmat: geometry.geom_segments(
        xpos, xmat, env._geom_axis, env._geom_half))
    dist_fn = jax.jit(jax.vmap(geometry.segment_segment_distance))
    rng = np.random.default_rng(5)
    lo, hi = env.info.joint_lower, env.info.joint_upper
    errs = {0: [], 1: [], 2: []}  # pairs with 0, 1 or 2 foot boxes
    for _ in range(150):
        d.qpos[:] = env.info.default_qpos
        d.qpos[7:] = rng.uniform(lo, hi)
        mujoco.mj_kinematics(m, d)
        a, b = seg_fn(jnp.asarray(d.geom_xpos[ids]),
                      jnp.asarray(d.geom_xmat[ids].reshape(-1, 3, 3)))
        i, j = pairs[:, 0], pairs[:, 1]
        got = np.asarray(dist_fn(a[i], b[i], a[j], b[j])) - radius[i] - radius[j]
        for k, (gi, gj) in enumerate(zip(ids[i], ids[j])):
            true = mujoco.mj_geomDistance(m, d, int(gi), int(gj), 0.5, None)
            if true < 0.3:  # the bounds hold at any distance (the shapes' Hausdorff bound)
                errs[int(is_box[i[k]]) + int(is_box[j[k]])].append(got[k] - true)
    errs = {n: np.array(e) for n, e in errs.items()}
    assert errs[0].size > 50 and errs[1].size > 20 and errs[2].size > 10, errs
    assert np.abs(errs[0]).max() < 1e-3, np.abs(errs[0]).max()
    for n in (1, 2):  # each box adds its own bounds
        assert errs[n].min() > -0.0221 * n and errs[n].max() < 0.0133 * n, (n, errs[n])


def test_segment_min_distance_against_dense_sampling():
    """The golden-section minimum along a segment equals the minimum over 2,001 points of
    the segment (``point_distance_normal``) for every kind, within 1 mm, on random
    layouts and segments of any direction."""
    def layout(key):
        k1, k2, k3, k4 = jax.random.split(key, 4)
        o = obs_lib.empty()
        k = o.num_slots
        pos = jax.random.uniform(k1, (k, 3), minval=jnp.array([-1.0, -1.0, 0.0]),
                                 maxval=jnp.array([1.0, 1.0, 1.2]))
        return o.replace(pos=pos, size=jax.random.uniform(k2, (k, 3), minval=0.05, maxval=0.5),
                         yaw=jax.random.uniform(k3, (k,), minval=-3.0, maxval=3.0),
                         active=jax.random.bernoulli(k4, 0.8, (k,)))

    t = jnp.linspace(0.0, 1.0, 2001)

    @jax.jit
    def both(key):
        k1, k2, k3 = jax.random.split(key, 3)
        o = layout(k1)
        a = jax.random.uniform(k2, (3,), minval=jnp.array([-1.0, -1.0, 0.0]),
                               maxval=jnp.array([1.0, 1.0, 1.2]))
        u = jax.random.normal(k3, (3,))
        b = a + 0.4 * u / jnp.linalg.norm(u)
        dense = jnp.min(geometry.point_distance_normal(a + t[:, None] * (b - a), o)[0], 0)
        return geometry.segment_min_distance(a, b, o), dense, o.active

    errs = []
    for key in jax.random.split(jax.random.PRNGKey(3), 40):
        got, dense, active = both(key)
        near = np.asarray(active) & (np.asarray(dense) < 0.5)
        errs.append(np.abs(np.asarray(got - dense))[near])
    errs = np.concatenate(errs)
    assert errs.size > 100 and errs.max() < 1e-3, (errs.size, errs.max())
    assert not bool(jnp.any(geometry.segment_min_distance(
        jnp.zeros(3), jnp.ones(3), obs_lib.empty()) < geometry.FAR))  # inactive slots


# ------------------------------------------------------------------ rewards and costs
_quantities = step_quantities


SETTINGS = rewards.RewardSettings()


def test_walking_at_a_wall_is_penalized_before_the_distance_is_violated():
    """A robot walking straight at a wall 1.1 m away at 1 m/s."""
    wall = _layout(obs_lib.BOX, (1.1 + 0.2, 0.0, 0.5), (0.2, 2.0, 0.5))
    d, n, _ = geometry.segment_distance(jnp.zeros(2), jnp.asarray(0.0), jnp.asarray(1.3), wall)
    v = jnp.array([1.0, 0.0, 0.0])
    q = _quantities(d_obs=d[0], eta=n[0], base_vel_world=v, rel_vel=v,
                    base_acc_world=jnp.array([0.5, 0.0, 0.0]))
    assert float(rewards.approach_velocity(q, SETTINGS)) == pytest.approx(1.0, abs=1e-6)
    assert float(rewards.approach_acceleration(q, SETTINGS)) == pytest.approx(0.5, abs=1e-6)
    assert float(rewards.tangential_avoidance(q, SETTINGS)) == pytest.approx(0.0, abs=1e-6)
    # G_D = gamma (D - D_min) / dt + eta.u = 0.05 * 0.3 / 0.02 - 1 = -0.25 -> cost 0.25.
    assert float(rewards.cost_cbf(q, SETTINGS)) == pytest.approx(0.25, abs=1e-5)
    assert float(rewards.cost_distance(q, SETTINGS)) == 0.0
    # Walking tangentially along the wall: no approach penalty, no CBF cost.
    v = jnp.array([0.0, 1.0, 0.0])
    q = _quantities(d_obs=d[0], eta=n[0], base_vel_world=v, rel_vel=v)
    assert float(rewards.approach_velocity(q, SETTINGS)) == 0.0
    assert float(rewards.cost_cbf(q, SETTINGS)) == 0.0
    assert float(rewards.tangential_avoidance(q, SETTINGS)) == pytest.approx(1.0)
    # Inside the safety margin the distance cost fires.
    q = _quantities(d_obs=0.7, eta=n[0])
    assert float(rewards.cost_distance(q, SETTINGS)) == 1.0
    # Standing still at 0.7 m still violates the barrier: G_D = 0.05 * -0.1 / 0.02 < 0.
    assert float(rewards.cost_cbf(q, SETTINGS)) == pytest.approx(0.25, abs=1e-5)


# The paper's reward table (weights as printed; the approach terms are penalties: the
# table's ``-max(0, .)`` with weight -1.0 would reward approaching, see rewards.py).
PAPER_WEIGHTS = dict(
    tracking_lin_vel=2.0, tracking_ang_vel=0.5, lin_vel_z=-3e-4, link_collision=-0.02,
    torques=-1e-6, dof_vel=-1e-6, dof_acc=-2.5e-7, action_rate=-5e-3,
    action_smoothness=-1e-5, proxemic_comfort=1.5, approach_velocity=-1.0,
    approach_acceleration=-1.0, tangential_avoidance=1.0)


def test_default_weights_are_the_papers_and_approaching_costs_reward():
    scales = rewards.default_scales()
    for name, w in PAPER_WEIGHTS.items():
        assert scales[name] == w, name
    assert set(rewards.TASK + rewards.AUXILIARY + rewards.COMFORT) == set(PAPER_WEIGHTS)
    # With the default weights (no clip), walking at a wall 1.1 m away earns less than
    # walking along it at the same speed, and accelerating at it less still.
    p = rewards.RewardSettings(only_positive=False)
    comfort = {n: scales[n] for n in rewards.COMFORT}
    eta = jnp.array([-1.0, 0.0, 0.0])  # the wall is at +x
    def reward(v, a):
        q = _quantities(d_obs=1.1, d_human=1e3, eta=eta, base_vel_world=jnp.asarray(v),
                        base_acc_world=jnp.asarray(a))
        return float(rewards.compute(q, p, comfort, ())[0])
    along = reward([0.0, 1.0, 0.0], [0.0, 0.0, 0.0])
    at = reward([1.0, 0.0, 0.0], [0.0, 0.0, 0.0])
    at_accelerating = reward([1.0, 0.0, 0.0], [0.5, 0.0, 0.0])
    # along: tangential 1; at: tangential 0, approach velocity 1 -> 0.02 * (1 - 0 - 1 + ...)
    assert along == pytest.approx(0.02 * 1.0)
    assert at == pytest.approx(0.02 * -1.0)
    assert at_accelerating == pytest.approx(0.02 * -1.5)
    # Walking away from it is not penalized.
    assert reward([-1.0, 0.0, 0.0], [-0.5, 0.0, 0.0]) == pytest.approx(0.02 * 1.0)


def test_proxemic_comfort_is_not_gated_by_the_comfort_range():
    """The paper's Gaussian around d_social = 1.2 m falls off on its own beyond it."""
    eta, v = jnp.array([-1.0, 0.0, 0.0]), jnp.array([1.0, 0.0, 0.0])
    q = _quantities(d_human=2.0, d_obs=2.0, eta=eta, base_vel_world=v)
    assert SETTINGS.comfort_range < 2.0
    assert float(rewards.proxemic_comfort(q, SETTINGS)) == pytest.approx(
        np.exp(-SETTINGS.alpha_p * (2.0 - SETTINGS.d_social) ** 2))
    assert float(rewards.approach_velocity(q, SETTINGS)) == 0.0  # gated
    # proxemic_closer_only: the near side only (1 beyond d_social), 0 without a person
    closer = dataclasses.replace(SETTINGS, proxemic_closer_only=True)
    assert float(rewards.proxemic_comfort(q, closer)) == 1.0
    q1 = _quantities(d_human=1.0, d_obs=1.0, eta=eta, base_vel_world=v)
    assert float(rewards.proxemic_comfort(q1, closer)) == pytest.approx(
        np.exp(-SETTINGS.alpha_p * 0.2 ** 2))
    assert float(rewards.proxemic_comfort(q1, closer)) == pytest.approx(
        float(rewards.proxemic_comfort(q1, SETTINGS)))
    q_none = _quantities(d_human=geometry.FAR, d_obs=2.0, eta=eta, base_vel_world=v)
    assert float(rewards.proxemic_comfort(q_none, closer)) == 0.0


def test_moving_obstacle_uses_relative_velocity_for_the_cbf():
    # A person walking at the standing robot at 1 m/s from 1.1 m: CBF cost, no approach
    # penalty (the robot itself does not move).
    q = _quantities(d_obs=1.1, eta=jnp.array([-1.0, 0.0, 0.0]),
                    rel_vel=jnp.array([1.0, 0.0, 0.0]))
    assert float(rewards.cost_cbf(q, SETTINGS)) == pytest.approx(0.25, abs=1e-5)
    assert float(rewards.approach_velocity(q, SETTINGS)) == 0.0


def test_task_and_comfort_terms_by_hand():
    q = _quantities(base_lin_vel=jnp.array([0.5, 0.1, 0.0]), command=jnp.array([1.0, 0.0, 0.2]),
                    base_ang_vel=jnp.array([0.0, 0.0, 0.1]), d_human=1.7, d_obs=1.7)
    assert float(rewards.tracking_lin_vel(q, SETTINGS)) == pytest.approx(np.exp(-4 * 0.26))
    assert float(rewards.tracking_ang_vel(q, SETTINGS)) == pytest.approx(np.exp(-4 * 0.01))
    assert float(rewards.proxemic_comfort(q, SETTINGS)) == pytest.approx(np.exp(-2 * 0.25))
    assert float(rewards.proxemic_comfort(_quantities(), SETTINGS)) == 0.0  # nobody there
    a, b, c = jnp.full(29, 0.1), jnp.full(29, 0.3), jnp.full(29, 0.2)
    q = _quantities(action=a, last_action=b, last_last_action=c)
    assert float(rewards.action_rate(q, SETTINGS)) == pytest.approx(29 * 0.04)
    assert float(rewards.action_smoothness(q, SETTINGS)) == pytest.approx(29 * 0.09, rel=1e-5)  # (0.2 - 0.6 + 0.1)^2


def test_joint_limit_and_self_collision_costs():
    q = _quantities(qpos=jnp.zeros(29).at[3].set(1.5).at[7].set(-2.0),
                    self_collision=jnp.asarray(True))
    assert float(rewards.cost_joint_limit(q, SETTINGS)) == 2.0
    assert float(rewards.cost_self_collision(q, SETTINGS)) == 1.0
    assert float(rewards.cost_failure(q, SETTINGS)) == 0.0
    assert float(rewards.cost_failure(_quantities(terminated=jnp.asarray(True)), SETTINGS)) == 1.0


def test_goal_command_stays_inside_the_joystick_ranges():
    """The goal rule by hand: straight ahead it asks for ``speed``; a goal at 90 degrees
    (left) asks for the lateral bound 0.5 m/s, not 0.8; a goal behind at 150 degrees for
    the velocity along that direction scaled until vx = -0.6; the yaw term saturates."""
    from shc.envs import commands
    from shc.envs.nav import EnvParams

    p = EnvParams()
    np.testing.assert_allclose(commands.GOAL_LIN_X, p.cmd_lin_x)
    np.testing.assert_allclose(commands.GOAL_LIN_Y, p.cmd_lin_y)
    z, o = jnp.zeros(2), jnp.zeros(())

    def cmd(goal, speed=0.8):
        return np.asarray(commands.goal_command(z, o, jnp.asarray(goal, jnp.float32), speed))

    np.testing.assert_allclose(cmd([5.0, 0.0]), [0.8, 0.0, 0.0], atol=1e-6)
    np.testing.assert_allclose(cmd([0.0, 5.0]), [0.0, 0.5, 1.0], atol=1e-6)
    a = np.deg2rad(150.0)
    d = np.array([np.cos(a), np.sin(a)])
    np.testing.assert_allclose(cmd(5 * d), [-0.6, -0.6 * np.tan(a), 1.0], atol=1e-6)
    # 30 degrees at 0.8 m/s: (0.693, 0.4) is inside the box, unchanged.
    b = np.deg2rad(30.0)
    np.testing.assert_allclose(cmd(5 * np.array([np.cos(b), np.sin(b)])),
                               [0.8 * np.cos(b), 0.4, 1.5 * b], atol=1e-6)
    # Near the goal the ramp applies first (0.5 m away: half speed), then the box.
    np.testing.assert_allclose(cmd([0.0, -0.5]), [0.0, -0.4, -1.0], atol=1e-6)


def test_reward_is_weighted_sum_times_dt():
    """r = ctrl_dt * sum scale * term, costs in the order asked: standing still at a zero
    command (tracking terms 1), tilted gravity (0.6, 0, -0.8): orientation 0.36; an
    obstacle 0.5 m away, approached at 1 m/s: distance cost 1, CBF cost by hand."""
    q = _quantities(command=jnp.array([0.0, 0.0, 0.0]), gravity=jnp.array([0.6, 0.0, -0.8]),
                    d_obs=0.5, eta=jnp.array([-1.0, 0.0, 0.0]), rel_vel=[1.0, 0.0, 0.0])
    scales = {"tracking_lin_vel": 2.0, "tracking_ang_vel": 0.5, "orientation": -2.0}
    r, c, terms = rewards.compute(q, SETTINGS, scales, ("distance", "cbf"))
    assert float(terms["orientation"]) == pytest.approx(0.36, rel=1e-5)
    assert float(r) == pytest.approx(0.02 * (2.0 + 0.5 - 2.0 * 0.36), rel=1e-5)
    cbf = -(SETTINGS.cbf_gamma * (0.5 - SETTINGS.cbf_d_min) / 0.02 - 1.0)  # 1.75
    np.testing.assert_allclose(np.asarray(c), [1.0, cbf], rtol=1e-5)
    assert set(terms) == set(scales)


def test_only_positive_clips_the_terms_but_not_termination_or_shaping():
    # command 0 and standing: tracking terms 1 each; tilted gravity (0.6, 0, -0.8):
    # orientation = 0.36; a fall (terminated).
    q = _quantities(gravity=jnp.array([0.6, 0.0, -0.8]), terminated=jnp.asarray(True))
    scales = {"tracking_lin_vel": 2.0, "tracking_ang_vel": 0.5, "orientation": -10.0,
              "termination": -20.0}
    body = 2.0 + 0.5 - 10.0 * 0.36                                       # -1.1 < 0
    clipped, _, _ = rewards.compute(q, SETTINGS, scales, ())
    assert float(clipped) == pytest.approx(0.02 * (0.0 - 20.0))
    raw, _, _ = rewards.compute(q, dataclasses.replace(SETTINGS, only_positive=False),
                                scales, ())
    assert float(raw) == pytest.approx(0.02 * (body - 20.0))
    # a positive sum is not touched; the shaping penalty is added after the clip
    q2 = _quantities(d_obs=jnp.asarray(0.3))
    s2 = {"tracking_lin_vel": 2.0, "proximity": -10.0}
    r2, _, terms = rewards.compute(q2, SETTINGS, s2, ())
    assert float(terms["proximity"]) > 0
    assert float(r2) == pytest.approx(0.02 * (2.0 - 10.0 * float(terms["proximity"])))
    assert "only_positive" in nav.default_config().reward


def test_variant_switches_select_terms():
    cfg = nav.default_config()
    cfg.comfort_rewards = False
    env = nav.NavEnv.__new__(nav.NavEnv)
    env.cfg = cfg
    scales = env._reward_scales()
    assert not set(rewards.COMFORT) & set(scales)
    assert not set(rewards.SHAPING) & set(scales)
    cfg.reward_shaping = True
    assert set(rewards.SHAPING) <= set(env._reward_scales())


# ------------------------------------------------------------------- the environment
def test_reset_step_shapes_and_determinism(g1_env, g1_fns):
    reset, step = g1_fns
    p = g1_env.default_params()
    keys = jax.random.split(jax.random.PRNGKey(0), 2)
    s1, s2 = reset(p, keys), reset(p, keys)
    for a, b in zip(jax.tree.leaves(s1), jax.tree.leaves(s2)):
        np.testing.assert_array_equal(a, b)
    spec = g1_env.observation_spec
    assert set(s1.obs) == set(spec)
    for k, (shape, _) in spec.items():
        assert s1.obs[k].shape == (2,) + tuple(shape)
    assert spec["proprio"][0] == (10, 129)
    assert s1.cost.shape == (2, len(g1_env.cost_names))
    # The reset's feet stand in contact with no air time (the first frame measures no
    # contact force; taken as lift-off, both feet "touched down" on the first step).
    assert np.all(np.asarray(s1.info.last_contact))
    np.testing.assert_array_equal(s1.info.feet_air_time, 0.0)
    act = 0.1 * jax.random.normal(jax.random.PRNGKey(1), (2, 29))
    t1, t2 = step(p, s1, act), step(p, s2, act)
    for a, b in zip(jax.tree.leaves(t1), jax.tree.leaves(t2)):
        np.testing.assert_array_equal(a, b)
    assert set(t1.metrics) == set(s1.metrics)  # Brax needs the same metric keys
    for leaf in jax.tree.leaves(t1.obs):
        assert np.all(np.isfinite(leaf))
    # The newest history frame is the current one; the action slot holds the action.
    np.testing.assert_allclose(t1.obs["proprio"][:, -1, 87:116], act, atol=1e-6)
    np.testing.assert_array_equal(t1.obs["proprio"][:, -2], s1.obs["proprio"][:, -1])
    # ... and the command slot the command the next action is asked to follow.
    np.testing.assert_allclose(t1.obs["proprio"][:, -1, -3:], t1.info.command, atol=1e-6)
    # One more step: the frames shift by one (oldest first), the actions in their slots.
    act2 = -0.5 * act
    u = step(p, t1, act2)
    np.testing.assert_array_equal(u.obs["proprio"][:, -2], t1.obs["proprio"][:, -1])
    np.testing.assert_array_equal(u.obs["proprio"][:, :-2], s1.obs["proprio"][:, 2:])
    np.testing.assert_allclose(u.obs["proprio"][:, -2:, 87:116],
                               np.stack([act, act2], 1), atol=1e-6)


def test_reset_observation_is_noisy_like_every_other(g1_env, g1_fns):
    reset, _ = g1_fns
    keys = jax.random.split(jax.random.PRNGKey(4), 2)
    clean = reset(nominal_params(g1_env), keys).obs["proprio"]
    noisy = reset(nominal_params(g1_env).replace(noise_level=jnp.array(1.0)), keys)
    noisy = noisy.obs["proprio"]
    assert not np.allclose(clean, noisy)
    for h in (clean, noisy):  # the first frame fills the whole history
        np.testing.assert_array_equal(h, np.broadcast_to(h[:, -1:], h.shape))
    # within the noise scales (joint positions: noise_joint_pos)
    jp = nominal_params(g1_env).noise_joint_pos
    assert np.max(np.abs(noisy[:, -1, :29] - clean[:, -1, :29])) <= float(jp) + 1e-6


def test_a_fall_in_a_joystick_episode_leaves_the_obstacle_level(g1_env):
    from shc.envs import curriculum as cur_lib

    cur = g1_env.init_curriculum(2).replace(level=jnp.full(2, 0.5))
    one, zero = jnp.ones((1, 2)), jnp.zeros((1, 2))
    metrics = {"success": zero, "collision": zero, "fall": one,
               "joystick": jnp.array([[1.0, 0.0]])}  # env 0: joystick, env 1: goal episode
    lv = np.asarray(cur_lib.levels(g1_env.update_curriculum(cur, one, metrics)))
    cfg = g1_env.cfg.curriculum
    assert cfg.step_down > 0 and cfg.min_level < 0.5 - cfg.step_down
    np.testing.assert_allclose(lv, [0.5, 0.5 - cfg.step_down], atol=1e-6)
    # ... also where time-outs move the level: with step_timeout = -0.02 a goal episode's
    # time-out lowers it, a joystick episode's time-out holds it
    import copy
    import types

    cur_cfg = copy.deepcopy(cfg)
    with cur_cfg.unlocked():
        cur_cfg.step_timeout = -0.02
    host = types.SimpleNamespace(cfg=types.SimpleNamespace(curriculum=cur_cfg))
    metrics = dict(metrics, fall=zero)  # both time out
    lv = np.asarray(cur_lib.levels(nav.NavEnv.update_curriculum(host, cur, one, metrics)))
    np.testing.assert_allclose(lv, [0.5, 0.48], atol=1e-6)


def test_time_out_goal_reach_push_and_command_resampling(g1_env, g1_fns):
    """The step that reaches episode_length truncates (a time-out, no success); one that
    ends within goal_radius of the goal truncates as a success; a push kicks the base
    at every push_interval-th step (not at the first); a joystick command is resampled
    at every cmd_resample-th step, and kept in between; an interval of 0 means never."""
    reset, step = g1_fns
    p = nominal_params(g1_env)
    s = reset(p, jax.random.split(jax.random.PRNGKey(3), 2))
    a = jnp.zeros((2, 29))
    full = lambda v, dt=jnp.int32: jnp.full((2,), v, dt)  # noqa: E731

    def at(**kw):
        return s.replace(info=s.info.replace(**kw))

    far = s.data.qpos[:, :2] + 50.0
    t = step(p, at(step=full(g1_env.cfg.episode_length - 1), goal=far,
                   goal_directed=full(True, bool)), a)
    assert np.all(t.done == 1) and np.all(t.truncated == 1)
    assert np.all(t.metrics["timeout"] == 1) and np.all(t.metrics["success"] == 0)
    t = step(p, at(goal=s.data.qpos[:, :2], goal_directed=full(True, bool)), a)
    assert np.all(t.done == 1) and np.all(t.truncated == 1)
    assert np.all(t.metrics["success"] == 1) and np.all(t.metrics["timeout"] == 0)
    t = step(p, at(goal=far, goal_directed=full(True, bool)), a)
    assert np.all(t.done == 0)
    # pushes: none at step 0, one at step 3 of push_interval 3
    pushed = p.replace(push_interval=jnp.array(3), push_vel=jnp.array(1.0))
    never = pushed.replace(push_interval=jnp.array(0))
    v = {k: np.asarray(step(q, at(step=full(i)), a).data.qvel[:, :2])
         for k, (q, i) in {"none": (p, 3), "first": (pushed, 0), "push": (pushed, 3),
                           "between": (pushed, 4), "never": (never, 3)}.items()}
    np.testing.assert_allclose(v["first"], v["none"], atol=1e-6)
    np.testing.assert_allclose(v["between"], v["none"], atol=1e-6)
    np.testing.assert_allclose(v["never"], v["none"], atol=1e-6)
    assert np.max(np.abs(v["push"] - v["none"])) > 0.05
    # joystick commands: resampled when (step + 1) % cmd_resample == 0
    joy = p.replace(cmd_resample=jnp.array(5))
    cmd0 = np.asarray(s.info.command)
    kept = step(joy, at(step=full(2), goal_directed=full(False, bool)), a).info.command
    new = step(joy, at(step=full(4), goal_directed=full(False, bool)), a).info.command
    np.testing.assert_array_equal(np.asarray(kept), cmd0)
    assert not np.allclose(np.asarray(new), cmd0)
    fixed = p.replace(cmd_resample=jnp.array(0))
    for i in (0, 4):
        same = step(fixed, at(step=full(i), goal_directed=full(False, bool)), a).info.command
        np.testing.assert_array_equal(np.asarray(same), cmd0)


def test_reset_draws_a_fresh_layout_each_episode(g1_env, g1_fns):
    reset, _ = g1_fns
    p = g1_env.default_params()
    a = reset(p, jax.random.split(jax.random.PRNGKey(0), 2))
    b = reset(p, jax.random.split(jax.random.PRNGKey(1), 2))
    assert not np.allclose(a.info.obstacles.pos, b.info.obstacles.pos)
    assert not np.allclose(a.info.goal, b.info.goal)
    assert not np.allclose(a.info.sys.body_mass, b.info.sys.body_mass)


def test_mjx_rollout_agrees_with_c_mujoco(g1_env, g1_fns):
    """Same scene, same actions: MJX (f32) and mj_step (f64) over 0.2 s (50 substeps).

    Tolerance: base position 2e-3 m, base orientation and joints 1e-2 (the light
    wrist joints with 3 solver iterations are the most sensitive: ~8e-3 seen).
    """
    reset, step = g1_fns
    p = nominal_params(g1_env)
    s = reset(p, jax.random.split(jax.random.PRNGKey(3), 2))
    m = g1_env.mj_model
    d = mujoco.MjData(m)
    d.qpos[:] = np.asarray(s.data.qpos[0], np.float64)
    d.qvel[:] = 0.0
    d.mocap_pos[:] = np.asarray(s.data.mocap_pos[0])
    actions = 0.2 * np.asarray(jax.random.normal(jax.random.PRNGKey(4), (10, 2, 29)))
    for t in range(10):
        s = step(p, s, jnp.asarray(actions[t], jnp.float32))
        d.ctrl[:] = g1_env.info.default_qpos[7:] + g1_env.cfg.action_scale * actions[t, 0]
        for _ in range(g1_env.n_substeps):
            mujoco.mj_step(m, d)
    q = np.asarray(s.data.qpos[0])
    np.testing.assert_allclose(q[:3], d.qpos[:3], atol=2e-3)
    np.testing.assert_allclose(q[3:], d.qpos[3:], atol=1e-2)
    assert np.abs(q[7:] - d.qpos[7:]).mean() < 2e-3
    # ... and the robot did move: the comparison is not of two resting states.
    assert np.abs(d.qpos[7:] - g1_env.info.default_qpos[7:]).max() > 0.05


def test_poses_after_a_step_and_refresh_poses(g1_env, g1_fns):
    """After a step the env's poses are a substep behind the new qpos (mjx.step computes
    them before it integrates; env.refresh_kinematics=False, the default);
    NavEnv.refresh_poses (refresh_kinematics=True) puts the LiDAR mount and the link geoms
    where C MuJoCo's mj_kinematics puts them for that qpos."""
    reset, step = g1_fns
    assert not g1_env.cfg.refresh_kinematics
    p = nominal_params(g1_env)
    s = reset(p, jax.random.split(jax.random.PRNGKey(5), 2))
    actions = 0.3 * jax.random.normal(jax.random.PRNGKey(6), (3, 2, 29))
    for t in range(3):
        s = step(p, s, actions[t])
    m = g1_env.mj_model
    d = mujoco.MjData(m)
    d.qpos[:] = np.asarray(s.data.qpos[0], np.float64)
    d.mocap_pos[:] = np.asarray(s.data.mocap_pos[0])
    mujoco.mj_kinematics(m, d)
    geoms = np.asarray(g1_env.info.robot_geom_ids)
    stale = np.abs(np.asarray(s.data.geom_xpos[0, geoms]) - d.geom_xpos[geoms]).max()
    assert stale > 2e-4, stale  # the base moved that much in the last substep
    mx = g1_env._model(jax.tree.map(lambda a: a[0], s.info.sys))
    fresh = jax.jit(g1_env.refresh_poses)(mx, jax.tree.map(lambda a: a[0], s.data))
    np.testing.assert_allclose(np.asarray(fresh.site_xpos), d.site_xpos, atol=2e-5)
    np.testing.assert_allclose(np.asarray(fresh.geom_xpos[geoms]), d.geom_xpos[geoms],
                               atol=2e-5)


def test_nan_in_one_env_is_reset_and_counted(g1_env, g1_fns):
    reset, step = g1_fns
    p = g1_env.default_params()
    s = reset(p, jax.random.split(jax.random.PRNGKey(5), 2))
    s = s.replace(data=s.data.replace(qvel=s.data.qvel.at[0, 10].set(jnp.nan)))
    t = step(p, s, jnp.zeros((2, 29)))
    assert float(t.done[0]) == 1.0 and float(t.metrics["nan_reset"][0]) == 1.0
    assert float(t.done[1]) == 0.0 and float(t.metrics["nan_reset"][1]) == 0.0
    for leaf in jax.tree.leaves((t.obs, t.reward, t.cost, t.data.qpos)):
        assert np.all(np.isfinite(leaf))
    assert float(t.reward[0]) == 0.0 and np.all(np.asarray(t.cost[0]) == 0.0)


def test_joystick_metrics_split_the_falls_by_episode_type(g1_env, g1_fns):
    reset, step = g1_fns
    p = nominal_params(g1_env)
    s = reset(p, jax.random.split(jax.random.PRNGKey(7), 2))
    # Both robots lying on their side (tilted 90 degrees: a fall); env 0 in a joystick
    # episode, env 1 goal-directed.
    qpos = s.data.qpos.at[:, 3:7].set(jnp.array([np.cos(np.pi / 4), np.sin(np.pi / 4), 0, 0]))
    s = s.replace(data=s.data.replace(qpos=qpos),
                  info=s.info.replace(goal_directed=jnp.array([False, True])))
    t = step(p, s, jnp.zeros((2, 29)))
    np.testing.assert_array_equal(t.metrics["fall"], [1.0, 1.0])
    np.testing.assert_array_equal(t.metrics["joystick"], [1.0, 0.0])
    np.testing.assert_array_equal(t.metrics["joystick_fall"], [1.0, 0.0])
    np.testing.assert_array_equal(t.done, [1.0, 1.0])
    # a fall is a failure in either kind of episode (it must not be a way out of the costs)
    np.testing.assert_array_equal(t.metrics["cost/failure"], [1.0, 1.0])


def test_walking_into_an_obstacle_terminates(g1_env, g1_fns):
    reset, step = g1_fns
    p = nominal_params(g1_env)
    s = reset(p, jax.random.split(jax.random.PRNGKey(6), 2))
    # Put a pillar through the robot of env 0 and an empty layout on env 1.
    o = s.info.obstacles
    pos = o.pos.at[0, 12].set(jnp.array([s.data.qpos[0, 0], s.data.qpos[0, 1], 0.8]))
    active = jnp.zeros_like(o.active).at[0, 12].set(True)
    s = s.replace(info=s.info.replace(obstacles=o.replace(pos=pos, active=active,
                                                          vel=jnp.zeros_like(o.vel))))
    t = step(p, s, jnp.zeros((2, 29)))
    assert float(t.metrics["collision"][0]) == 1.0 and float(t.done[0]) == 1.0
    assert float(t.truncated[0]) == 0.0
    assert float(t.metrics["collision"][1]) == 0.0
    assert float(t.metrics["cost/distance"][0]) == 1.0
    np.testing.assert_array_equal(t.metrics["cost/failure"], [1.0, 0.0])


def test_cbf_cost_of_a_pillar_moving_at_a_standing_robot(g1_env, g1_fns):
    """The env's LDCBF cost uses the velocity relative to the obstacle: a round pillar
    1 m from each robot, static for env 0 and coming at 1 m/s for env 1. By hand from
    the stepped state (cylinder: D = |xy - c| - r, eta = (xy - c) / |xy - c|):
    max(0, -(gamma (D - D_min) / dt + eta . (v - v_o)))."""
    reset, step = g1_fns
    p = nominal_params(g1_env)
    s = reset(p, jax.random.split(jax.random.PRNGKey(8), 2))
    o = s.info.obstacles
    assert int(o.kind[0, 12]) == obs_lib.CYLINDER
    r = float(o.size[0, 12, 0])
    centre = s.data.qpos[:, :2] + jnp.array([1.0 + r, 0.0])
    pos = o.pos.at[:, 12].set(jnp.concatenate([centre, jnp.full((2, 1), 0.8)], -1))
    vel = jnp.zeros_like(o.vel).at[1, 12].set(jnp.array([-1.0, 0.0, 0.0]))
    active = jnp.zeros_like(o.active).at[:, 12].set(True)
    s = s.replace(info=s.info.replace(obstacles=o.replace(
        pos=pos, active=active, vel=vel, size=o.size.at[:, 12].set(o.size[0, 12]))))
    t = step(p, s, jnp.zeros((2, 29)))
    st = g1_env.reward_settings
    cost = np.asarray(t.cost[:, g1_env.cost_names.index("cbf")], np.float64)
    c = np.asarray(t.info.obstacles.pos[:, 12, :2], np.float64)  # moved 2 cm for env 1
    rel = np.asarray(t.data.qpos[:, :2], np.float64) - c
    d = np.linalg.norm(rel, axis=1) - r
    eta = rel / np.linalg.norm(rel, axis=1, keepdims=True)
    u = np.asarray(t.data.qvel[:, :2], np.float64) - np.asarray(vel[:, 12, :2])
    g = st.cbf_gamma * (d - st.cbf_d_min) / st.ctrl_dt + np.sum(eta * u, axis=1)
    np.testing.assert_allclose(cost, np.maximum(0.0, -g), atol=2e-3)
    assert cost[0] == 0.0 and cost[1] > 0.4  # static: safe; approaching at 1 m/s: not


def _approach_acceleration_rollout(env, reset, step, steps=6):
    """A round pillar 1.0 m ahead of each robot (inside comfort_range), small random
    actions: the world velocities [steps + 1, envs, 3] (reset first), the logged
    approach_acceleration terms [steps, envs], base xy [steps, envs, 2], pillar xy."""
    p = nominal_params(env)
    s = reset(p, jax.random.split(jax.random.PRNGKey(8), 2))
    o = s.info.obstacles
    centre = s.data.qpos[:, :2] + jnp.array([1.2, 0.0])  # radius 0.2: 1.0 m to the surface
    pos = o.pos.at[:, 12].set(jnp.concatenate([centre, jnp.full((2, 1), 0.8)], -1))
    active = jnp.zeros_like(o.active).at[:, 12].set(True)
    s = s.replace(info=s.info.replace(obstacles=o.replace(pos=pos, active=active,
                                                          vel=jnp.zeros_like(o.vel))))
    acts = 0.3 * jax.random.normal(jax.random.PRNGKey(9), (steps, 2, 29))
    vel, term, xy = [np.asarray(s.data.qvel[:, :3])], [], []
    for t in range(steps):
        s = step(p, s, acts[t])
        assert not np.any(np.asarray(s.done))
        vel.append(np.asarray(s.data.qvel[:, :3]))
        term.append(np.asarray(s.metrics["reward/approach_acceleration"]))
        xy.append(np.asarray(s.data.qpos[:, :2]))
    return (np.array(vel, np.float64), np.array(term, np.float64), np.array(xy, np.float64),
            np.asarray(centre, np.float64))


def _expected_approach_acceleration(vel, xy, centre, ema, dt):
    """max(0, -a_k . eta) with a_k the per-step difference of the EMA of the velocity
    (ema = 1: the raw velocity) and eta the unit vector from the pillar's axis to the
    robot's (the closest points lie level: the robot axis is within the pillar's height)."""
    smooth = [vel[0]]
    for v in vel[1:]:
        smooth.append(ema * v + (1.0 - ema) * smooth[-1])
    smooth = np.array(smooth)
    acc = (smooth[1:] - smooth[:-1]) / dt                   # [steps, envs, 3]
    eta = xy - centre
    eta /= np.linalg.norm(eta, axis=-1, keepdims=True)
    return np.maximum(0.0, -np.sum(acc[..., :2] * eta, -1))


def test_approach_acceleration_is_the_raw_or_smoothed_velocity_difference(g1_env, g1_fns):
    """env.base_acc_ema: 1 (default) the one-step finite difference of the base's world
    velocity; 0.25 the difference of its moving average, by hand from the velocities."""
    dt = g1_env.cfg.ctrl_dt
    vel, term, xy, centre = _approach_acceleration_rollout(g1_env, *g1_fns)
    raw = _expected_approach_acceleration(vel, xy, centre, 1.0, dt)
    np.testing.assert_allclose(term, raw, rtol=1e-3, atol=1e-3)
    assert raw.max() > 0.5  # the robots did accelerate towards the pillar
    cfg = nav.default_config()
    cfg.base_acc_ema = 0.25
    env = nav.NavEnv(cfg)
    fns = (jax.jit(jax.vmap(env.reset, in_axes=(None, 0))),
           jax.jit(jax.vmap(env.step, in_axes=(None, 0, 0))))
    vel_s, term_s, xy_s, centre_s = _approach_acceleration_rollout(env, *fns)
    # The same physics, only a_k differs; the two compiled programs round differently,
    # which the contacts amplify to ~1e-3 m/s within the 6 steps on some layouts.
    np.testing.assert_allclose(vel_s, vel, atol=2e-3)
    smooth = _expected_approach_acceleration(vel_s, xy_s, centre_s, 0.25, dt)
    np.testing.assert_allclose(term_s, smooth, rtol=1e-3, atol=1e-3)
    assert np.abs(smooth - raw).max() > 0.25  # ... and it does differ


def test_brax_adapter_runs_with_brax_wrappers(g1_env):
    from brax.envs.wrappers import training as brax_wrappers
    from shc.envs import toy
    from shc.envs.brax_env import BraxNavEnv

    # The G1 behind Brax's training wrappers: sizes, and the wrapped reset / step traced
    # (not compiled: that was a 60-s G1 compile; the G1 step itself runs in the tests above).
    benv = BraxNavEnv(g1_env, nominal_params(g1_env))
    assert benv.observation_size == 10 * 129 and benv.action_size == 29
    wrapped = brax_wrappers.wrap(benv, episode_length=5, action_repeat=1)
    keys = jax.random.split(jax.random.PRNGKey(0), 2)
    s0 = jax.eval_shape(wrapped.reset, keys)
    s1 = jax.eval_shape(wrapped.step, s0, jax.ShapeDtypeStruct((2, 29), jnp.float32))
    assert s0.obs.shape == s1.obs.shape == (2, 1290) and s1.done.shape == (2,)
    assert set(s1.metrics) == set(s0.metrics)
    with pytest.raises(ValueError, match="lidar"):
        BraxNavEnv(g1_env, obs_keys=("lidar",))
    # The adapter run by the wrappers, on the toy env (same env protocol): Brax's time
    # limit truncates at step 5, its auto-reset puts back the first state, then counts anew.
    tenv = toy.ToyEnv()
    twrapped = brax_wrappers.wrap(BraxNavEnv(tenv), episode_length=5, action_repeat=1)
    state = first = jax.jit(twrapped.reset)(keys)
    step = jax.jit(twrapped.step)
    up = jnp.tile(jnp.array([0.0, 1.0]), (2, 1))  # 0.1 m a step sideways: nothing ends it
    for i in range(4):
        state = step(state, up)
        assert not np.any(np.asarray(state.done)), i
    np.testing.assert_allclose(state.pipeline_state.pos - first.pipeline_state.pos,
                               [[0.0, 0.4], [0.0, 0.4]], atol=1e-6)
    state = step(state, up)  # step 5: the time limit
    np.testing.assert_array_equal(state.done, [1.0, 1.0])
    np.testing.assert_array_equal(state.info["truncation"], [1.0, 1.0])
    np.testing.assert_array_equal(state.pipeline_state.pos, first.pipeline_state.pos)
    np.testing.assert_array_equal(state.obs, first.obs)
    state = step(state, up)
    np.testing.assert_array_equal(state.done, [0.0, 0.0])
    np.testing.assert_array_equal(state.info["steps"], [1.0, 1.0])
    np.testing.assert_allclose(state.pipeline_state.pos - first.pipeline_state.pos,
                               [[0.0, 0.1], [0.0, 0.1]], atol=1e-6)


def test_mirror_image_of_a_state_steps_to_the_mirror_image_of_its_step(g1_env, g1_fns):
    """NavEnv.mirror_spec against the env's own observation code: a state reflected in
    the world's xz plane, stepped with the mirrored action, observes the mirror of what the
    state observes after the action (in the air: the G1 model is symmetric only to
    ~0.5 mm at the feet, tests/test_mirror.py)."""
    from shc.envs import mirror

    reset, step = g1_fns
    p = nominal_params(g1_env)
    s = reset(p, jax.random.split(jax.random.PRNGKey(11), 2))
    for t in range(2):
        s = step(p, s, 0.2 * jax.random.normal(jax.random.PRNGKey(20 + t), (2, 29)))
    lift = s.data.qpos.at[:, 2].add(1.0)  # into the air: no contacts in the next step
    s = s.replace(data=s.data.replace(qpos=lift))
    spec = g1_env.mirror_spec()
    perm, sign = np.asarray(spec.action_perm), np.asarray(spec.action_sign)
    flip = jnp.asarray(mirror.REFLECT, jnp.float32)
    qv = [mirror.mirror_free_joint(q, v, perm, sign)
          for q, v in zip(np.asarray(s.data.qpos), np.asarray(s.data.qvel))]
    warm = [mirror.mirror_free_joint(q, w, perm, sign)[1]
            for q, w in zip(np.asarray(s.data.qpos), np.asarray(s.data.qacc_warmstart))]
    data_m = s.data.replace(qpos=jnp.asarray(np.stack([q for q, _ in qv]), jnp.float32),
                            qvel=jnp.asarray(np.stack([v for _, v in qv]), jnp.float32),
                            qacc_warmstart=jnp.asarray(np.stack(warm), jnp.float32),
                            mocap_pos=s.data.mocap_pos * flip)
    inf = s.info
    cmd_sign = jnp.asarray([1.0, -1.0, -1.0])
    info_m = inf.replace(
        command=inf.command * cmd_sign, goal=inf.goal * flip[:2],
        obstacles=mirror.mirror_obstacles(inf.obstacles),
        last_act=mirror.mirror_action(spec, inf.last_act),
        last_last_act=mirror.mirror_action(spec, inf.last_last_act),
        prev_qvel=mirror.mirror_action(spec, inf.prev_qvel),
        prev_base_vel=inf.prev_base_vel * flip,
        history=mirror.mirror_obs(spec, {"proprio": inf.history})["proprio"])
    s_m = s.replace(data=data_m, info=info_m,
                    obs=mirror.mirror_obs(spec, {"proprio": s.obs["proprio"]}) | {
                        "privileged": s.obs["privileged"]})
    act = 0.3 * jax.random.normal(jax.random.PRNGKey(30), (2, 29))
    t1, t1_m = step(p, s, act), step(p, s_m, mirror.mirror_action(spec, act))
    assert not np.any(np.asarray(t1.done)) and not np.any(np.asarray(t1_m.done))
    got = np.asarray(t1_m.obs["proprio"][:, -1])
    want = np.asarray(mirror.mirror_obs(spec, {"proprio": t1.obs["proprio"]})["proprio"][:, -1])
    frame = np.asarray(t1.obs["proprio"][:, -1])
    # Per block of the frame (joint positions, velocities, accelerations, action, base +
    # command): what the model's asymmetry and float32 leave (measured: 9e-5, 0.005,
    # 0.23, 0, 0.003), and, for each block, the frame far from its own mirror image.
    blocks = ((0, 29, 5e-4), (29, 58, 0.02), (58, 87, 1.0), (87, 116, 1e-6), (116, 129, 0.01))
    for lo, hi, tol in blocks:
        err = np.abs(got[:, lo:hi] - want[:, lo:hi]).max()
        assert err <= tol, (lo, hi, err)
        assert np.abs(want[:, lo:hi] - frame[:, lo:hi]).max() > 10 * tol, (lo, hi)


def test_goal_terms_by_hand():
    """goal_progress is the horizontal velocity along the goal direction (negative going
    away, 0 in joystick episodes: goal_dir 0); goal_reached is added after the clip."""
    d = jnp.array([0.6, 0.8])
    q = _quantities(base_vel_world=jnp.array([1.0, 0.5, 0.3]), goal_dir=d)
    assert float(rewards.goal_progress(q, SETTINGS)) == pytest.approx(0.6 + 0.4)
    q = _quantities(base_vel_world=jnp.array([-1.0, 0.0, 0.0]), goal_dir=d)
    assert float(rewards.goal_progress(q, SETTINGS)) == pytest.approx(-0.6)
    q = _quantities(base_vel_world=jnp.array([1.0, 0.0, 0.0]), goal_dir=jnp.zeros(2))
    assert float(rewards.goal_progress(q, SETTINGS)) == 0.0
    # a step that reaches the goal while walking away: the clipped body is 0, the bonus
    # is not clipped
    q = _quantities(base_vel_world=jnp.array([-1.0, 0.0, 0.0]), goal_dir=d, reached=True)
    r, _, terms = rewards.compute(q, SETTINGS, {"goal_progress": 1.0, "goal_reached": 50.0},
                                  ())
    assert float(terms["goal_reached"]) == 1.0
    assert float(r) == pytest.approx(SETTINGS.ctrl_dt * 50.0)
    assert rewards.default_scales()["goal_progress"] == 0.0  # off unless a config sets it
    assert rewards.default_scales()["goal_reached"] == 0.0


def test_env_logs_goal_progress_towards_its_goal_and_the_reaching_bonus():
    """In the env: goal_progress is the base's world velocity after the step along the
    unit vector from its new position to the goal (0 in a joystick episode); the step
    that ends within goal_radius logs goal_reached = 1."""
    cfg = nav.default_config()
    with cfg.unlocked():
        cfg.reward_scales.goal_progress = 1.0
        cfg.reward_scales.goal_reached = 50.0
    env = nav.NavEnv(cfg)
    assert {"goal_progress", "goal_reached"} <= set(env.reward_scales)
    reset = jax.jit(jax.vmap(env.reset, in_axes=(None, 0)))
    step = jax.jit(jax.vmap(env.step, in_axes=(None, 0, 0)))
    p = nominal_params(env)
    s = reset(p, jax.random.split(jax.random.PRNGKey(5), 2))
    xy = s.data.qpos[:, :2]
    goal = xy + jnp.array([[3.0, 4.0], [0.2, 0.1]])  # env 1 starts within goal_radius
    s = s.replace(info=s.info.replace(goal=goal, goal_directed=jnp.array([True, True]),
                                      obstacles=s.info.obstacles.replace(
                                          active=jnp.zeros_like(s.info.obstacles.active))))
    a = 0.3 * jax.random.normal(jax.random.PRNGKey(6), (2, 29))
    t = step(p, s, a)
    rel = np.asarray(goal - t.data.qpos[:, :2], np.float64)
    u = rel / np.linalg.norm(rel, axis=1, keepdims=True)
    want = np.sum(np.asarray(t.data.qvel[:, :2], np.float64) * u, axis=1)
    np.testing.assert_allclose(np.asarray(t.metrics["reward/goal_progress"]), want, atol=1e-5)
    assert np.max(np.abs(want)) > 1e-3  # the check is not 0 == 0
    np.testing.assert_array_equal(np.asarray(t.metrics["reward/goal_reached"]), [0.0, 1.0])
    assert float(t.done[1]) == 1.0 and float(t.done[0]) == 0.0
    joy = s.replace(info=s.info.replace(goal_directed=jnp.array([False, False])))
    t = step(p, joy, a)
    np.testing.assert_array_equal(np.asarray(t.metrics["reward/goal_progress"]), [0.0, 0.0])
    np.testing.assert_array_equal(np.asarray(t.metrics["reward/goal_reached"]), [0.0, 0.0])
