"""LiDAR sensor model: ray casting plus the sensor's imperfections.

``scan`` turns a sensor pose, a set of sensor-frame ray directions (from
:mod:`shc.lidar.pattern`) and the scene geoms into a fixed-shape point cloud in the SENSOR frame
with a validity mask. Its stages, in order:

1. angular jitter: each beam's true direction is the nominal one tilted by a small random
   angle (isotropic tangent Gaussian, ``angle_noise_std`` radians per tangent axis);
2. rotation to world (elementwise, no TF32 matmul) and ray casting from the sensor origin;
3. optional occluders (e.g. the robot's own collision capsules): a ray whose first hit is an
   occluder is invalid (self-occlusion);
4. range noise: ``r + N(0, range_noise_std^2)``;
5. range limits on the noisy range: ``min_range <= r <= min(max_range, cutoff)``;
6. dropout: each remaining return is dropped with probability ``dropout``.

Points are reported at the measured range along the NOMINAL direction (what a real sensor
reports), so angular jitter shows up as lateral displacement. Invalid points are zeros.
With all noise parameters 0 the output is exactly ``dist * dir_sensor`` of the noise-free cast.

Mount-pose randomisation: :func:`sample_mount_perturbation` draws a (position, rotation) offset,
typically once per episode, and :func:`apply_mount_perturbation` (or ``scan(..., mount=...)``)
applies it to the nominal sensor pose. Points are still expressed in the (perturbed) sensor
frame, so the consumer, who assumes the nominal mount, sees a calibration error.

All parameters live in :class:`SensorParams`, a pytree of scalars, so they can be vmapped
(per-env randomisation) and traced.
"""

from __future__ import annotations

import flax.struct
import jax
import jax.numpy as jnp
import ml_collections
import numpy as np

from shc.lidar import pattern as pattern_lib
from shc.lidar.geoms import Geoms, concat
from shc.lidar.raycast import raycast, rotate


@flax.struct.dataclass
class SensorParams:
  """Sensor parameters (all scalars, SI units, angles in radians)."""

  min_range: jnp.ndarray = 0.1
  max_range: jnp.ndarray = 40.0
  cutoff: jnp.ndarray = 5.0
  range_noise_std: jnp.ndarray = 0.02
  angle_noise_std: jnp.ndarray = float(np.deg2rad(0.15))
  dropout: jnp.ndarray = 0.0
  mount_pos_noise: jnp.ndarray = 0.0
  mount_rot_noise: jnp.ndarray = 0.0

  def noise_free(self) -> "SensorParams":
    """Copy with all noise / dropout / mount randomisation set to 0 (ranges kept)."""
    return self.replace(
        range_noise_std=0.0, angle_noise_std=0.0, dropout=0.0, mount_pos_noise=0.0, mount_rot_noise=0.0
    )


@flax.struct.dataclass
class MountPerturbation:
  """Offset of the actual sensor pose from the nominal one, in the nominal sensor frame.

  ``pos`` [3]: translation; ``mat`` [3, 3]: rotation. Actual pose:
  ``pos_w + mat_w @ pos``, ``mat_w @ mat``.
  """

  pos: jnp.ndarray
  mat: jnp.ndarray

  @classmethod
  def identity(cls) -> "MountPerturbation":
    return cls(pos=jnp.zeros(3, jnp.float32), mat=jnp.eye(3, dtype=jnp.float32))


def _rotvec_to_mat(w: jax.Array) -> jax.Array:
  """Rodrigues' formula, safe at w = 0."""
  theta2 = jnp.sum(w * w)
  theta = jnp.sqrt(theta2)
  small = theta2 < 1e-12
  theta_s = jnp.where(small, 1.0, theta)
  a = jnp.where(small, 1.0 - theta2 / 6.0, jnp.sin(theta_s) / theta_s)
  b = jnp.where(small, 0.5 - theta2 / 24.0, (1.0 - jnp.cos(theta_s)) / (theta_s * theta_s))
  k = jnp.array(
      [[0.0, -w[2], w[1]], [w[2], 0.0, -w[0]], [-w[1], w[0], 0.0]], dtype=jnp.float32
  )
  k2 = jnp.sum(k[:, :, None] * k[None, :, :], axis=1)  # k @ k without matmul precision issues
  return jnp.eye(3, dtype=jnp.float32) + a * k + b * k2


def sample_mount_perturbation(params: SensorParams, key: jax.Array) -> MountPerturbation:
  """Draws a mount offset: position ~ N(0, mount_pos_noise^2 I), rotation vector ~
  N(0, mount_rot_noise^2 I) (radians). Call once per episode (or per scan)."""
  kp, kr = jax.random.split(key)
  dpos = params.mount_pos_noise * jax.random.normal(kp, (3,), jnp.float32)
  w = params.mount_rot_noise * jax.random.normal(kr, (3,), jnp.float32)
  return MountPerturbation(pos=dpos, mat=_rotvec_to_mat(w))


def apply_mount_perturbation(mount: MountPerturbation, sensor_pos: jax.Array, sensor_mat: jax.Array):
  """Actual sensor pose ``(pos + mat @ mount.pos, mat @ mount.mat)`` from the nominal one."""
  sensor_pos = jnp.asarray(sensor_pos, jnp.float32)
  sensor_mat = jnp.asarray(sensor_mat, jnp.float32)
  pos = sensor_pos + rotate(sensor_mat, mount.pos[None, :])[0]
  mat = rotate(sensor_mat, mount.mat.T).T  # columns of mount.mat rotated: sensor_mat @ mount.mat
  return pos, mat


def perturb_directions(key: jax.Array, dirs: jax.Array, std: jax.Array) -> jax.Array:
  """Tilts unit vectors [N, 3] by an isotropic tangent Gaussian of ``std`` rad per axis.

  ``std == 0`` returns ``dirs`` bit-exactly.
  """
  n = jax.random.normal(key, dirs.shape, jnp.float32)
  tangent = n - jnp.sum(n * dirs, axis=-1, keepdims=True) * dirs
  pert = dirs + std * tangent
  pert = pert / jnp.linalg.norm(pert, axis=-1, keepdims=True)
  return jnp.where(std > 0, pert, dirs)


def scan(
    params: SensorParams,
    key: jax.Array,
    geoms: Geoms,
    sensor_pos: jax.Array,
    sensor_mat: jax.Array,
    dirs_sensor: jax.Array,
    occluders: Geoms | None = None,
    mount: MountPerturbation | None = None,
    method: str = "dense",
    static_types=None,
):
  """Simulates one LiDAR scan (see module docstring for the model).

  Args:
    params: :class:`SensorParams`.
    key: PRNG key (used for angle noise, range noise and dropout).
    geoms: the geoms that return points (obstacles + ground), unbatched.
    sensor_pos: [3] world position of the sensor origin (nominal mount if ``mount`` given).
    sensor_mat: [3, 3] world orientation of the sensor (``world = mat @ sensor``).
    dirs_sensor: [N, 3] unit ray directions in the sensor frame (e.g. ``pattern.directions``).
    occluders: optional geoms that block rays without returning points (self-occlusion).
    mount: optional mount perturbation applied to the nominal sensor pose first.
    method: raycast method (``"dense"`` or ``"scan"``).
    static_types: optional static geom types of ``geoms`` followed by those of ``occluders``
      (see :func:`shc.lidar.raycast.raycast`): a faster cast for a fixed geom layout.

  Returns:
    ``points [N, 3]`` in the sensor frame (zeros where invalid) and ``mask [N]`` bool.
  """
  sensor_pos = jnp.asarray(sensor_pos, jnp.float32)
  sensor_mat = jnp.asarray(sensor_mat, jnp.float32)
  dirs_sensor = jnp.asarray(dirs_sensor, jnp.float32)
  if mount is not None:
    sensor_pos, sensor_mat = apply_mount_perturbation(mount, sensor_pos, sensor_mat)
  k_ang, k_rng, k_drop = jax.random.split(key, 3)
  n_rays = dirs_sensor.shape[0]

  beam = perturb_directions(k_ang, dirs_sensor, params.angle_noise_std)
  dirs_world = rotate(sensor_mat, beam)

  n_geoms = geoms.type.shape[-1]
  cast_geoms = geoms if occluders is None else concat(geoms, occluders)
  dist, gid = raycast(cast_geoms, sensor_pos, dirs_world, method=method, static_types=static_types)
  hit = jnp.isfinite(dist)
  if occluders is not None:
    hit = hit & (gid < n_geoms)

  r = dist + params.range_noise_std * jax.random.normal(k_rng, (n_rays,), jnp.float32)
  upper = jnp.minimum(params.max_range, params.cutoff)
  in_range = (r >= params.min_range) & (r <= upper)
  kept = jax.random.uniform(k_drop, (n_rays,), jnp.float32) >= params.dropout
  mask = hit & in_range & kept
  points = jnp.where(mask[:, None], r[:, None] * dirs_sensor, 0.0)
  return points, mask


def nearest_per_group(points: jax.Array, mask: jax.Array, n_out: int):
  """Keep the nearest valid return of each group of ``N / n_out`` consecutive rays.

  Args:
    points: f32 [N, 3] sensor-frame points (zeros where invalid), as from :func:`scan`.
    mask: bool [N].
    n_out: points kept; must divide ``N``. ``n_out == N`` returns the input.
  Returns:
    ``points [n_out, 3]`` and ``mask [n_out]`` (a group without a valid return is
    invalid, with a zero point). The nearest return is what matters for safety; the
    consecutive rays of a group are neighbours in the scan pattern.
  """
  n = points.shape[-2]
  if n_out <= 0 or n % n_out:
    raise ValueError(f"lidar.obs_points={n_out} must be positive and divide n_rays={n}")
  if n_out == n:
    return points, mask
  g = n // n_out
  r = jnp.where(mask, jnp.linalg.norm(points, axis=-1), jnp.inf).reshape(n_out, g)
  i = jnp.argmin(r, axis=-1)
  pts = jnp.take_along_axis(points.reshape(n_out, g, 3), i[:, None, None], axis=1)[:, 0]
  return pts, jnp.any(mask.reshape(n_out, g), axis=-1)


def scan_batch(params, keys, geoms, sensor_pos, sensor_mat, dirs_sensor, occluders=None, mount=None,
               method: str = "dense", static_types=None):
  """``scan`` vmapped over a leading env axis of everything but ``params`` (shared) and
  ``dirs_sensor`` ([N, 3] shared or [E, N, 3] per env). ``occluders``/``mount`` if given are
  batched too. Use ``jax.vmap(scan, ...)`` directly for other layouts (e.g. per-env params)."""
  d_ax = 0 if jnp.ndim(dirs_sensor) == 3 else None
  o_ax = None if occluders is None else 0
  m_ax = None if mount is None else 0
  fn = lambda k, g, p, m, d, o, mt: scan(  # noqa: E731
      params, k, g, p, m, d, occluders=o, mount=mt, method=method, static_types=static_types)
  return jax.vmap(fn, in_axes=(0, 0, 0, 0, d_ax, o_ax, m_ax))(
      keys, geoms, sensor_pos, sensor_mat, dirs_sensor, occluders, mount
  )


# ---------------------------------------------------------------------- config


def default_config() -> ml_collections.ConfigDict:
  """Default LiDAR configuration (angles in DEGREES here, converted by ``params_from_config``)."""
  cfg = ml_collections.ConfigDict()
  cfg.n_rays = 4000  # rays per 20 ms policy step (real Mid-360: ~200k pts/s -> ~4000)
  cfg.obs_points = 0  # points the policy sees: nearest return per n_rays/obs_points rays (0: all)
  cfg.pattern = "mid360"  # 'mid360' | 'grid'
  cfg.grid_n_azimuth = 80
  cfg.grid_n_elevation = 50
  cfg.grid_elevation_min_deg = -7.0
  cfg.grid_elevation_max_deg = 52.0
  cfg.min_range = 0.1
  cfg.max_range = 40.0
  cfg.cutoff = 5.0
  cfg.range_noise_std = 0.02
  cfg.angle_noise_std_deg = 0.15
  cfg.dropout = 0.0
  cfg.mount_pos_noise = 0.0  # m (std per axis)
  cfg.mount_rot_noise_deg = 0.0  # deg (std per rotation-vector axis)
  # the robot's links (but the torso / head carrying the sensor) block rays; used by the
  # env (shc.envs.lidar_obs), not by ``scan`` itself (it takes the occluders as geoms)
  cfg.self_occlusion = False
  return cfg


def params_from_config(cfg: ml_collections.ConfigDict) -> SensorParams:
  """``SensorParams`` from a config like :func:`default_config` (radians inside)."""
  return SensorParams(
      min_range=float(cfg.min_range),
      max_range=float(cfg.max_range),
      cutoff=float(cfg.cutoff),
      range_noise_std=float(cfg.range_noise_std),
      angle_noise_std=float(np.deg2rad(cfg.angle_noise_std_deg)),
      dropout=float(cfg.dropout),
      mount_pos_noise=float(cfg.mount_pos_noise),
      mount_rot_noise=float(np.deg2rad(cfg.mount_rot_noise_deg)),
  )


def pattern_from_config(cfg: ml_collections.ConfigDict) -> pattern_lib.Pattern:
  """The scan pattern named by ``cfg.pattern``, padded for windows of ``cfg.n_rays``."""
  if cfg.pattern == "mid360":
    return pattern_lib.mid360_pattern(pad=max(int(cfg.n_rays), 1))
  if cfg.pattern == "grid":
    return pattern_lib.grid_pattern(
        int(cfg.grid_n_azimuth),
        int(cfg.grid_n_elevation),
        elevation_range=(np.deg2rad(cfg.grid_elevation_min_deg), np.deg2rad(cfg.grid_elevation_max_deg)),
        pad=max(int(cfg.n_rays), 1),
    )
  raise ValueError(f"unknown lidar pattern {cfg.pattern!r} (use 'mid360' or 'grid')")
