"""The environment's LiDAR observation: the Mid-360 on the G1 torso mount.

Each control step casts the next ``n_rays`` rays of the scan pattern's rolling
window from the ``lidar`` site against the active obstacles and the ground plane
(:mod:`shc.lidar`); with ``obs_points`` set, the observation keeps the nearest return
of each group of ``n_rays / obs_points`` consecutive rays
(:func:`shc.lidar.sensor.nearest_per_group`). The robot's own body is
self-filtered by construction (it is not in the cast set); with
``self_occlusion=True`` its collision geoms (except the torso/head that carry the
sensor) block rays without returning points.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

from shc.envs import obstacles as obs_lib
from shc.envs import robot
from shc.lidar import geoms as geoms_lib
from shc.lidar import pattern as pattern_lib
from shc.lidar import sensor

_MJ_CODE = {k: int(t) for k, t in robot.MJ_GEOM_TYPE.items()}


def obstacle_geoms(o: obs_lib.Obstacles, slot_kinds) -> geoms_lib.Geoms:
    """Ground plane + obstacle slots as ray-cast geoms (inactive slots invalid).

    ``slot_kinds`` are the scene's static slot kinds (``o.kind`` may be traced).
    """
    types = jnp.asarray([int(mujoco.mjtGeom.mjGEOM_PLANE)] + [_MJ_CODE[int(k)] for k in slot_kinds],
                        jnp.int32)
    pos = jnp.concatenate([jnp.zeros((1, 3)), o.pos], 0)
    mat = jnp.concatenate([jnp.eye(3)[None], obs_lib.yaw_mat(o.yaw)], 0)
    size = jnp.concatenate([jnp.array([[0.0, 0.0, 1.0]]), o.size], 0)
    valid = jnp.concatenate([jnp.ones((1,), bool), o.active], 0)
    return geoms_lib.Geoms(type=types, pos=pos, mat=mat, size=size, valid=valid)


class LidarObs:
    def __init__(self, cfg, env):
        unknown = set(cfg.keys()) - set(sensor.default_config().keys()) - {"enabled"}
        if unknown:
            raise ValueError(f"unknown env.lidar key(s) {sorted(unknown)}")
        self.cfg = cfg
        self.n = int(cfg.n_rays)
        self.n_obs = int(cfg.get("obs_points", 0)) or self.n
        if self.n_obs <= 0 or self.n % self.n_obs:
            raise ValueError(f"env.lidar.obs_points={cfg.get('obs_points')} must divide "
                             f"env.lidar.n_rays={self.n} (0: all rays)")
        self.pattern = sensor.pattern_from_config(cfg)
        self.site = env.info.lidar_site_id
        kinds = env.slot_kinds
        self.static_types = tuple([int(mujoco.mjtGeom.mjGEOM_PLANE)] + [_MJ_CODE[k] for k in kinds])
        self.spec = {"lidar": ((self.n_obs, 3), jnp.float32),
                     "lidar_mask": ((self.n_obs,), jnp.bool_)}
        m = env.mj_model
        self.occluder_ids = None
        if cfg.get("self_occlusion", False):
            torso = env.info.torso_body_id
            ids = [g for g in env.info.robot_geom_ids if m.geom_bodyid[g] != torso]
            self.occluder_ids = np.array(ids, np.int32)
            self.occluder_types = jnp.asarray(m.geom_type[self.occluder_ids], jnp.int32)
            self.occluder_size = jnp.asarray(m.geom_size[self.occluder_ids], jnp.float32)
            self.static_types = self.static_types + tuple(int(t) for t in m.geom_type[ids])
        self._kinds = np.asarray(kinds)

    def default_params(self) -> sensor.SensorParams:
        return sensor.params_from_config(self.cfg)

    def sample_mount(self, params: sensor.SensorParams, key):
        return sensor.sample_mount_perturbation(params, key)

    def sample_phase(self, random: jax.Array, key) -> jax.Array:
        """Row of the pattern the episode's first scan window starts at (i32 []): a
        random multiple of ``n_rays`` below the table length when ``random`` (the
        sensor's scan is not synchronized with the episode), else 0."""
        windows = max(self.pattern.length // self.n, 1)
        k = jax.random.randint(key, (), 0, windows)
        return jnp.where(random, k * self.n, 0).astype(jnp.int32)

    def observe(self, params: sensor.SensorParams, key, data, info):
        g = obstacle_geoms(info.obstacles, self._kinds)
        occ = None
        if self.occluder_ids is not None:
            ids = self.occluder_ids
            occ = geoms_lib.Geoms(type=self.occluder_types, pos=data.geom_xpos[ids],
                                  mat=data.geom_xmat[ids].reshape(-1, 3, 3),
                                  size=self.occluder_size,
                                  valid=jnp.ones((len(ids),), bool))
        dirs = pattern_lib.directions(self.pattern, info.lidar_index, self.n)
        pos = data.site_xpos[self.site]
        mat = data.site_xmat[self.site].reshape(3, 3)
        pts, mask = sensor.scan(params, jax.random.fold_in(key, 7), g, pos, mat, dirs,
                                occluders=occ, mount=info.lidar_mount,
                                static_types=self.static_types)
        pts, mask = sensor.nearest_per_group(pts, mask, self.n_obs)
        nxt = pattern_lib.advance(self.pattern, info.lidar_index, self.n)
        return {"lidar": pts, "lidar_mask": mask}, info.replace(lidar_index=nxt)
