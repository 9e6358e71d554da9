"""NumPy LiDAR for C MuJoCo: the Mid-360 rolling window and the sensor model of
:mod:`shc.lidar.sensor`, ray cast with ``mujoco.mj_multiRay``.

Same model, same order of stages as ``shc.lidar.sensor.scan``: angular jitter of each
beam (isotropic tangent Gaussian), cast from the sensor origin, range noise, range
limits ``min_range <= r <= min(max_range, cutoff)`` on the noisy range, dropout;
points at the measured range along the NOMINAL direction, in the sensor frame,
zeros where invalid. An optional mount perturbation (drawn once per episode) moves
the actual sensor pose away from the nominal one. The random streams differ from
JAX's (NumPy generator), the distributions do not.

Which geoms return points: the ground plane and the obstacles (geom groups 0 and 1 of
the runner's scene), i.e. the robot is self-filtered as in the training env. With
``self_occlusion`` the robot's collision geoms (groups 3, 4) except those of the body
carrying the sensor block rays without returning points.
"""

from __future__ import annotations

import dataclasses
from typing import Mapping

import mujoco
import numpy as np


@dataclasses.dataclass(frozen=True)
class SensorModel:
    """Sensor parameters (SI units, radians) -- mirrors ``shc.lidar.SensorParams``."""
    min_range: float = 0.1
    max_range: float = 40.0
    cutoff: float = 5.0
    range_noise_std: float = 0.02
    angle_noise_std: float = float(np.deg2rad(0.15))
    dropout: float = 0.0
    mount_pos_noise: float = 0.0
    mount_rot_noise: float = 0.0

    @classmethod
    def from_config(cls, cfg: Mapping) -> "SensorModel":
        """From a ``shc.lidar.default_config()``-style mapping (angles in degrees)."""
        return cls(min_range=float(cfg.get("min_range", 0.1)),
                   max_range=float(cfg.get("max_range", 40.0)),
                   cutoff=float(cfg.get("cutoff", 5.0)),
                   range_noise_std=float(cfg.get("range_noise_std", 0.02)),
                   angle_noise_std=float(np.deg2rad(cfg.get("angle_noise_std_deg", 0.15))),
                   dropout=float(cfg.get("dropout", 0.0)),
                   mount_pos_noise=float(cfg.get("mount_pos_noise", 0.0)),
                   mount_rot_noise=float(np.deg2rad(cfg.get("mount_rot_noise_deg", 0.0))))

    def noise_free(self) -> "SensorModel":
        return dataclasses.replace(self, range_noise_std=0.0, angle_noise_std=0.0, dropout=0.0,
                                   mount_pos_noise=0.0, mount_rot_noise=0.0)


class ScanPattern:
    """A (azimuth, elevation) table read as a rolling window of ``n`` rows per step."""

    def __init__(self, table: np.ndarray, n: int):
        table = np.asarray(table, np.float32)
        if table.ndim != 2 or table.shape[1] != 2 or not len(table):
            raise ValueError(f"pattern table must be [T, 2], got {table.shape}")
        self.table, self.n, self.length = table, int(n), int(table.shape[0])
        az, el = table[:, 0], table[:, 1]
        ce = np.cos(el)
        self.dirs = np.stack([ce * np.cos(az), ce * np.sin(az), np.sin(el)], -1).astype(np.float32)

    @classmethod
    def from_config(cls, cfg: Mapping, n: int) -> "ScanPattern":
        name = cfg.get("pattern", "mid360")
        if name == "mid360":
            from shc.lidar.pattern import load_mid360_table
            return cls(load_mid360_table(), n)
        if name == "grid":
            na, ne = int(cfg.get("grid_n_azimuth", 80)), int(cfg.get("grid_n_elevation", 50))
            el0 = np.deg2rad(cfg.get("grid_elevation_min_deg", -7.0))
            el1 = np.deg2rad(cfg.get("grid_elevation_max_deg", 52.0))
            az = (np.arange(na) + 0.5) * 2 * np.pi / na
            el = np.linspace(el0, el1, ne) if ne > 1 else np.array([(el0 + el1) / 2])
            ee, aa = np.meshgrid(el, az, indexing="ij")
            return cls(np.stack([aa.ravel(), ee.ravel()], -1), n)
        raise ValueError(f"unknown lidar pattern {name!r} (use 'mid360' or 'grid')")

    def directions(self, start: int) -> np.ndarray:
        """Sensor-frame unit directions [n, 3] of the window starting at ``start``."""
        idx = (int(start) + np.arange(self.n)) % self.length
        return self.dirs[idx]

    def advance(self, start: int) -> int:
        return (int(start) + self.n) % self.length


def _rotvec_to_mat(w: np.ndarray) -> np.ndarray:
    th = float(np.linalg.norm(w))
    if th < 1e-12:
        return np.eye(3)
    k = w / th
    K = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + np.sin(th) * K + (1 - np.cos(th)) * K @ K


def sample_mount(model: SensorModel, rng: np.random.Generator):
    """Mount offset (pos [3], mat [3, 3]) in the nominal sensor frame (None if no noise)."""
    if model.mount_pos_noise <= 0 and model.mount_rot_noise <= 0:
        return None
    return (model.mount_pos_noise * rng.normal(size=3),
            _rotvec_to_mat(model.mount_rot_noise * rng.normal(size=3)))


def perturb_directions(rng: np.random.Generator, dirs: np.ndarray, std: float) -> np.ndarray:
    if std <= 0:
        return dirs
    n = rng.normal(size=dirs.shape)
    tangent = n - np.sum(n * dirs, -1, keepdims=True) * dirs
    p = dirs + std * tangent
    return p / np.linalg.norm(p, axis=-1, keepdims=True)


class MjLidar:
    """Ray casting of one scan window in a C-MuJoCo scene.

    Args:
      model: the MjModel; site_id: the sensor site; return_geoms: geom ids that return
      points (floor + obstacles); groups: geom groups cast against; exclude_body: a
      body whose geoms are ignored (-1: none).
    """

    def __init__(self, model: mujoco.MjModel, site_id: int, return_geoms, groups=(0, 1),
                 exclude_body: int = -1):
        self.m = model
        self.site = int(site_id)
        self.geomgroup = np.zeros(6, np.uint8)
        self.geomgroup[list(groups)] = 1
        self.returns = np.zeros(model.ngeom + 1, bool)  # index -1 (no hit) -> False
        self.returns[np.asarray(return_geoms, int)] = True
        self.exclude_body = int(exclude_body)

    def sensor_pose(self, data: mujoco.MjData, mount=None):
        pos = data.site_xpos[self.site].copy()
        mat = data.site_xmat[self.site].reshape(3, 3).copy()
        if mount is not None:
            pos = pos + mat @ mount[0]
            mat = mat @ mount[1]
        return pos, mat

    def cast(self, data: mujoco.MjData, pos: np.ndarray, dirs_world: np.ndarray,
             cutoff: float):
        """Distances [n] (inf where no return) of world rays from ``pos``."""
        n = dirs_world.shape[0]
        vec = np.ascontiguousarray(dirs_world, np.float64).reshape(-1)
        geomid = np.full(n, -1, np.int32)
        dist = np.full(n, -1.0, np.float64)
        mujoco.mj_multiRay(self.m, data, np.asarray(pos, np.float64), vec, self.geomgroup, 1,
                           self.exclude_body, geomid, dist, None, n, float(cutoff))
        hit = (geomid >= 0) & (dist >= 0) & self.returns[geomid]
        return np.where(hit, dist, np.inf)

    def scan(self, data: mujoco.MjData, dirs_sensor: np.ndarray, params: SensorModel,
             rng: np.random.Generator | None = None, mount=None):
        """One scan -> (points f32 [n, 3] sensor frame, mask bool [n]); see the module doc."""
        noisy = rng is not None
        pos, mat = self.sensor_pose(data, mount)
        dirs_sensor = np.asarray(dirs_sensor, np.float64)
        beam = perturb_directions(rng, dirs_sensor, params.angle_noise_std) if noisy else dirs_sensor
        dirs_world = beam @ mat.T
        upper = min(params.max_range, params.cutoff)
        # Cast a little past the limit so that range noise can bring a return inside it.
        dist = self.cast(data, pos, dirs_world, upper + 6.0 * params.range_noise_std + 1e-3)
        r = dist
        if noisy and params.range_noise_std > 0:
            r = dist + params.range_noise_std * rng.normal(size=dist.shape)
        mask = np.isfinite(r) & (r >= params.min_range) & (r <= upper)
        if noisy and params.dropout > 0:
            mask &= rng.uniform(size=mask.shape) >= params.dropout
        pts = np.where(mask[:, None], np.where(mask, r, 0.0)[:, None] * dirs_sensor, 0.0)
        return pts.astype(np.float32), mask


def nearest_per_group(points: np.ndarray, mask: np.ndarray, n_out: int):
    """NumPy twin of :func:`shc.lidar.sensor.nearest_per_group`."""
    n = points.shape[-2]
    if n_out <= 0 or n % n_out:
        raise ValueError(f"lidar.obs_points={n_out} must be positive and divide n_rays={n}")
    if n_out == n:
        return points, mask
    g = n // n_out
    r = np.where(mask, np.linalg.norm(points, axis=-1), np.inf).reshape(n_out, g)
    i = np.argmin(r, axis=-1)
    pts = np.take_along_axis(points.reshape(n_out, g, 3), i[:, None, None], axis=1)[:, 0]
    return pts.astype(np.float32), np.any(mask.reshape(n_out, g), axis=-1)
