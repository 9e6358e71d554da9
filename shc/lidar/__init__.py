"""Simulated LiDAR: analytic ray casting against primitive geoms, scan patterns, sensor model.

Knows nothing of robots, tasks or learning: arrays of geoms and rays in, distances / points out.

Typical use inside a jitted, vmapped env step::

    from shc import lidar
    cfg = lidar.default_config()
    params = lidar.params_from_config(cfg)
    pat = lidar.pattern_from_config(cfg)                     # Mid-360 table on device
    dirs = lidar.directions(pat, start, cfg.n_rays)          # [N, 3] sensor frame
    points, mask = lidar.scan(params, key, geoms, pos, mat, dirs)
    start = lidar.advance(pat, start, cfg.n_rays)
"""

from shc.lidar.geoms import BOX, CAPSULE, CYLINDER, PLANE, SPHERE, SUPPORTED_TYPES, Geoms, concat, ground_plane
from shc.lidar.pattern import (
    Pattern,
    advance,
    angles_to_dirs,
    directions,
    from_angles,
    grid_pattern,
    load_mid360_table,
    mid360_pattern,
    window_angles,
)
from shc.lidar.raycast import raycast, raycast_batch, rotate, rotate_inv
from shc.lidar.sensor import (
    MountPerturbation,
    SensorParams,
    apply_mount_perturbation,
    default_config,
    params_from_config,
    pattern_from_config,
    perturb_directions,
    sample_mount_perturbation,
    scan,
    scan_batch,
)

__all__ = [
    "BOX", "CAPSULE", "CYLINDER", "PLANE", "SPHERE", "SUPPORTED_TYPES",
    "Geoms", "concat", "ground_plane",
    "Pattern", "advance", "angles_to_dirs", "directions", "from_angles", "grid_pattern",
    "load_mid360_table", "mid360_pattern", "window_angles",
    "raycast", "raycast_batch", "rotate", "rotate_inv",
    "MountPerturbation", "SensorParams", "apply_mount_perturbation", "default_config",
    "params_from_config", "pattern_from_config", "perturb_directions",
    "sample_mount_perturbation", "scan", "scan_batch",
]
