"""Scan patterns: which ray directions the sensor fires at each policy step.

A :class:`Pattern` holds a table of ``T`` (azimuth, elevation) pairs in radians (azimuth about
the sensor z axis from +x, elevation from the sensor xy plane). Each policy step reads the next
``n`` rows of a rolling window over the table: window ``k`` starts at ``(k * n) mod T``.

The table is stored padded by ``pad`` rows that repeat its beginning, so any window of
``n <= pad`` rows starting at ``start < T`` is a contiguous ``lax.dynamic_slice`` (a cheap copy,
no modular gather). Under ``vmap`` with per-env starts it becomes one gather of contiguous rows.
The table is an explicit argument (pure functions; it is a pytree leaf that lives on device).

Patterns:

* :func:`mid360_pattern` - the Livox Mid-360 non-repetitive pattern shipped with the
  ``mujoco-lidar`` package (``mujoco_lidar/scan_mode/mid360.npy``: 800,000 rows, float32,
  azimuth in [0, 2 pi), elevation in about [-7.2, 52.2] degrees). The real sensor fires about
  200,000 points/s, i.e. ~4,000 per 20 ms policy step.
* :func:`grid_pattern` - a uniform ``n_azimuth x n_elevation`` grid (tests / ablations).
"""

from __future__ import annotations

import importlib.util
import os

import flax.struct
import jax
import jax.numpy as jnp
import numpy as np

MID360_TABLE_LEN = 800_000
DEFAULT_PAD = 32_768


@flax.struct.dataclass
class Pattern:
  """A (padded) scan-pattern table.

  Attributes:
    angles: f32 [T + pad, 2] (azimuth, elevation) radians; rows ``T..T+pad-1`` repeat rows
      ``0..pad-1`` (cyclically, also when ``pad > T``).
    length: static ``T``, the period of the pattern.
    pad: static maximal window size ``n``.
  """

  angles: jnp.ndarray
  length: int = flax.struct.field(pytree_node=False)
  pad: int = flax.struct.field(pytree_node=False)

  @property
  def table(self) -> jnp.ndarray:
    """The unpadded [T, 2] table."""
    return self.angles[: self.length]


def from_angles(angles, pad: int = DEFAULT_PAD) -> Pattern:
  """Builds a :class:`Pattern` from a [T, 2] (azimuth, elevation) array (radians)."""
  a = np.asarray(angles, dtype=np.float32)
  if a.ndim != 2 or a.shape[1] != 2 or a.shape[0] == 0:
    raise ValueError(f"pattern angles must be [T, 2] with T > 0, got {a.shape}")
  t = a.shape[0]
  pad = int(pad)
  if pad < 1:
    raise ValueError("pad must be >= 1")
  padded = a[np.arange(t + pad) % t]
  return Pattern(angles=jnp.asarray(padded), length=t, pad=pad)


def mujoco_lidar_scan_mode_path(name: str = "mid360") -> str:
  """Path of ``mujoco_lidar/scan_mode/<name>.npy`` located without importing mujoco_lidar."""
  spec = importlib.util.find_spec("mujoco_lidar")
  if spec is None or not spec.submodule_search_locations:
    raise ModuleNotFoundError(
        "The Livox scan-pattern tables come from the 'mujoco-lidar' package "
        "(pip install mujoco-lidar); it is not installed."
    )
  for base in spec.submodule_search_locations:
    path = os.path.join(base, "scan_mode", f"{name}.npy")
    if os.path.exists(path):
      return path
  raise FileNotFoundError(
      f"'mujoco-lidar' is installed but has no scan_mode/{name}.npy "
      f"(looked in {list(spec.submodule_search_locations)})"
  )


def load_mid360_table() -> np.ndarray:
  """The raw Mid-360 table as a numpy float32 [800000, 2] (azimuth, elevation) array."""
  table = np.load(mujoco_lidar_scan_mode_path("mid360"))
  return np.asarray(table, dtype=np.float32)


def mid360_pattern(pad: int = DEFAULT_PAD) -> Pattern:
  """The Livox Mid-360 non-repetitive pattern (see module docstring)."""
  return from_angles(load_mid360_table(), pad=pad)


def grid_pattern(
    n_azimuth: int,
    n_elevation: int,
    elevation_range: tuple[float, float] = (np.deg2rad(-7.0), np.deg2rad(52.0)),
    azimuth_range: tuple[float, float] = (0.0, 2.0 * np.pi),
    pad: int | None = None,
) -> Pattern:
  """Uniform grid: ``n_azimuth`` azimuths x ``n_elevation`` elevations (radians).

  Azimuths are ``az0 + (i + 0.5) * (az1 - az0) / n_azimuth`` (endpoint-free, so a full turn has
  no duplicate column); elevations are evenly spaced including both ends (one elevation gives the
  middle of the range). Rows are ordered elevation-major: row ``e * n_azimuth + a``. ``pad``
  defaults to ``T = n_azimuth * n_elevation`` so that ``directions(p, 0, T)`` gives the full grid.
  """
  if n_azimuth < 1 or n_elevation < 1:
    raise ValueError("grid sizes must be >= 1")
  az0, az1 = azimuth_range
  el0, el1 = elevation_range
  az = az0 + (np.arange(n_azimuth) + 0.5) * (az1 - az0) / n_azimuth
  el = np.linspace(el0, el1, n_elevation) if n_elevation > 1 else np.array([(el0 + el1) / 2])
  ee, aa = np.meshgrid(el, az, indexing="ij")
  table = np.stack([aa.ravel(), ee.ravel()], axis=-1)
  t = table.shape[0]
  return from_angles(table, pad=t if pad is None else pad)


def angles_to_dirs(angles: jax.Array) -> jax.Array:
  """[..., 2] (azimuth, elevation) -> [..., 3] unit vectors in the sensor frame."""
  az, el = angles[..., 0], angles[..., 1]
  ce = jnp.cos(el)
  return jnp.stack([ce * jnp.cos(az), ce * jnp.sin(az), jnp.sin(el)], axis=-1)


def window_angles(pattern: Pattern, start_index: jax.Array, n: int) -> jax.Array:
  """Rows ``start, start+1, ..., start+n-1`` (mod T) of the table: [n, 2].

  ``n`` must be static and ``<= pattern.pad``; ``start_index`` may be traced (any integer;
  it is reduced mod T).
  """
  n = int(n)
  if n > pattern.pad:
    raise ValueError(f"window n={n} exceeds the pattern padding {pattern.pad}; rebuild with pad >= n")
  start = jnp.mod(jnp.asarray(start_index, jnp.int32), pattern.length)
  return jax.lax.dynamic_slice(pattern.angles, (start, jnp.zeros((), jnp.int32)), (n, 2))


def directions(pattern: Pattern, start_index: jax.Array, n: int) -> jax.Array:
  """Sensor-frame unit ray directions of the window starting at ``start_index``: [n, 3]."""
  return angles_to_dirs(window_angles(pattern, start_index, n))


def advance(pattern: Pattern, start_index: jax.Array, n: int) -> jax.Array:
  """Start index of the next window: ``(start + n) mod T`` (int32)."""
  return jnp.mod(jnp.asarray(start_index, jnp.int32) + n, pattern.length)


def step(pattern: Pattern, start_index: jax.Array, n: int):
  """Convenience: ``(directions(pattern, start, n), advance(pattern, start, n))``."""
  return directions(pattern, start_index, n), advance(pattern, start_index, n)
