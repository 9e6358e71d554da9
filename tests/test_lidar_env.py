"""The LiDAR inside the environment: the point cloud agrees with MuJoCo's mj_multiRay."""

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

from shc.envs import nav
from shc.envs import obstacles as obs_lib
from shc.envs import scenarios
from shc.lidar import sensor


@pytest.fixture(scope="module")
def lidar_env():
    cfg = nav.default_config()
    cfg.lidar = sensor.default_config()
    cfg.lidar.enabled = True
    cfg.lidar.n_rays = 512
    cfg.lidar.cutoff = 10.0
    return nav.NavEnv(cfg)


def test_env_point_cloud_matches_mj_multiray(lidar_env):
    env = lidar_env
    assert env.observation_spec["lidar"] == ((512, 3), jnp.float32)
    p = env.default_params()
    p = p.replace(lidar=p.lidar.noise_free())
    # A wall, a pillar and a hanging sphere around the robot at the origin.
    o = obs_lib.empty(env.slot_kinds)
    box, cyl, sph = 0, 12, 14
    o = o.replace(
        pos=o.pos.at[box].set(jnp.array([1.5, 0.3, 0.6])).at[cyl].set(jnp.array([-1.0, 1.0, 0.8]))
        .at[sph].set(jnp.array([0.5, -1.5, 1.0])),
        size=o.size.at[box].set(jnp.array([0.2, 1.5, 0.6])).at[cyl].set(jnp.array([0.3, 0.8, 0.0]))
        .at[sph].set(jnp.array([0.4, 0.0, 0.0])),
        yaw=o.yaw.at[box].set(0.4),
        active=o.active.at[jnp.array([box, cyl, sph])].set(True))
    layout = scenarios.Layout(obstacles=o, start=jnp.array([0.0, 0.0, 0.3]),
                              goal=jnp.array([5.0, 0.0]), joystick=jnp.asarray(False))
    reset = jax.jit(env.reset_to_layout)
    s = reset(p, jax.random.PRNGKey(0), layout)
    start = int(s.info.lidar_index) - 512  # the window the first scan fired (random phase)
    pts, mask = np.asarray(s.obs["lidar"]), np.asarray(s.obs["lidar_mask"])
    # The same scene in C MuJoCo, with the obstacle sizes set on its spec before compiling:
    # MuJoCo's ray functions cull geoms by bounding volumes computed at compile time, so
    # writing model.geom_size afterwards lets rays pass through the part of a box outside
    # its compiled size (a lone enlarged box is missed so by mj_ray on mujoco 4.0.1 and
    # 4.2.0; here, writing geom_size passed on 4.1.0 and missed 80 of 512 rays on 4.2.0).
    # The spec rebuild also leaves the session's env.mj_model untouched.
    from shc.envs import robot
    cfg = env.cfg
    spec = robot.build_spec(strip_meshes=cfg.strip_meshes, contacts=cfg.contacts,
                            slot_kinds=env.slot_kinds, timestep=cfg.sim_dt)
    for i, size in enumerate(np.asarray(o.size)):
        spec.geom(f"obstacle_{i}_geom").size = [float(v) for v in size]
    m = spec.compile()
    assert m.nq == env.mj_model.nq and m.ngeom == env.mj_model.ngeom
    d = mujoco.MjData(m)
    d.qpos[:] = np.asarray(s.data.qpos)
    d.mocap_pos[:] = np.asarray(obs_lib.parked_pos(o))
    d.mocap_quat[:] = np.asarray(obs_lib.yaw_quat(o.yaw))
    mujoco.mj_forward(m, d)
    site = env.info.lidar_site_id
    origin, rot = d.site_xpos[site].copy(), d.site_xmat[site].reshape(3, 3)
    from shc.lidar import pattern as pattern_lib
    dirs = np.asarray(pattern_lib.directions(env._lidar.pattern, jnp.asarray(start), 512))
    world_dirs = (rot @ dirs.T).T
    dist = np.zeros(512)
    gid = np.zeros(512, np.int32)
    geomgroup = np.array([1, 1, 0, 0, 0, 0], np.uint8)  # floor (0) and obstacles (1)
    mujoco.mj_multiRay(m, d, origin, world_dirs.ravel(), geomgroup, 1, -1, gid, dist, None,
                       512, 40.0)
    ref_hit = (gid >= 0) & (dist <= 10.0) & (dist >= 0.1)
    np.testing.assert_array_equal(mask, ref_hit)
    r = np.linalg.norm(pts, axis=1)
    np.testing.assert_allclose(r[mask], dist[mask], atol=1e-4)
    # Points in the sensor frame map back to the C hit points in the world.
    world = origin + (rot @ pts[mask].T).T
    np.testing.assert_allclose(world, origin + world_dirs[mask] * dist[mask, None], atol=2e-4)
    # The scene's obstacles are seen, not only the floor.
    assert np.isin(gid[ref_hit], env.info.obstacle_geom_ids).sum() > 10
    # Training params: the first window starts at a random multiple of n_rays (the
    # rolling window then advanced by n_rays); evaluation's fixed phase: at row 0.
    T = env._lidar.pattern.length
    starts = [int(reset(p, jax.random.PRNGKey(k), layout).info.lidar_index) - 512
              for k in range(4)]
    assert all(st % 512 == 0 and 0 <= st < T for st in starts), starts
    assert len(set(starts)) > 1, starts
    fixed = p.replace(lidar_random_phase=jnp.array(False))
    assert int(reset(fixed, jax.random.PRNGKey(0), layout).info.lidar_index) == 512
    from shc import evaluate
    assert not bool(evaluate.eval_params(env).lidar_random_phase)
