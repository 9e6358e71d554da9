"""LiDAR ray-casting throughput benchmark.

Rays/s for several casters at (envs x rays/env) sizes, against a scene of 16 obstacles
(4 spheres, 4 capsules, 4 cylinders, 4 boxes) + a ground plane, each env with its own random
obstacle poses and sensor pose:

* ``ours``        : ``shc.lidar.raycast`` (dense [R, G] formulation), vmapped over envs
* ``ours_static`` : ``shc.lidar.raycast(static_types=...)`` (per-type formulas, fixed layout)
* ``ours_scan``   : ``shc.lidar.raycast(method="scan")`` (lax.scan over geoms)
* ``ours_sensor`` : the full ``shc.lidar.scan`` sensor model (noise, dropout, limits)
* ``ours_sensor_static``: the same with ``static_types``
* ``mjx``         : ``mujoco.mjx.ray`` vmapped over rays and envs. mjx.ray has no cylinder, so
  its scene replaces the 4 cylinders by capsules of the same radius / half-length
* ``mujoco_lidar``: mujoco-lidar's JAX backend (``MjLidarJax.trace_rays_batch``), if it runs

Each case: AOT ``lower().compile()`` timed separately (compile), one warm-up call, then the median
of ``--repeats`` device-synchronised (``block_until_ready``) calls. Prints progress, one markdown
table, and writes JSON to ``--out``.

    python -m bench.lidar_bench --out lidar_bench.json          # GPU, full sizes
    python -m bench.lidar_bench --tiny --out /tmp/lidar.json    # CPU smoke run
"""

from __future__ import annotations

import argparse
import importlib
import json
import platform
import statistics
import sys
import time
import traceback

import jax
import jax.numpy as jnp
import numpy as np

from shc import lidar
from shc.agents.checkpoint import atomic_write
from shc.lidar import geoms as geoms_lib

N_OBST = 16
SENSOR_HEIGHT = 1.2
# obstacle layout: (type, size) repeated per env; sizes shared by all envs (mjx / mujoco-lidar
# keep sizes in the static model), poses differ per env.
_TYPES = [geoms_lib.SPHERE, geoms_lib.CAPSULE, geoms_lib.CYLINDER, geoms_lib.BOX] * (N_OBST // 4)


def _log(msg: str) -> None:
  print(msg, flush=True)


def _rand_rot(rng: np.random.Generator, n: int, max_tilt: float) -> np.ndarray:
  """Random yaw, plus tilt up to max_tilt (rad) about a random horizontal axis: [n, 3, 3]."""
  yaw = rng.uniform(-np.pi, np.pi, n)
  cy, sy = np.cos(yaw), np.sin(yaw)
  rz = np.zeros((n, 3, 3))
  rz[:, 0, 0], rz[:, 0, 1], rz[:, 1, 0], rz[:, 1, 1], rz[:, 2, 2] = cy, -sy, sy, cy, 1
  tilt = rng.uniform(0, max_tilt, n)
  ax = rng.uniform(-np.pi, np.pi, n)
  k = np.stack([np.cos(ax), np.sin(ax), np.zeros(n)], -1)
  kx = np.zeros((n, 3, 3))
  kx[:, 0, 2], kx[:, 1, 2], kx[:, 2, 0], kx[:, 2, 1] = k[:, 1], -k[:, 0], -k[:, 1], k[:, 0]
  kx2 = kx @ kx
  rt = np.eye(3) + np.sin(tilt)[:, None, None] * kx + (1 - np.cos(tilt))[:, None, None] * kx2
  return (rt @ rz).astype(np.float32)


def make_scene(n_envs: int, seed: int = 0):
  """Per-env obstacle poses and sensor poses (numpy). Index 0 is the ground plane."""
  rng = np.random.default_rng(seed)
  sizes = np.zeros((N_OBST, 3), np.float32)
  for i, t in enumerate(_TYPES):
    if t == geoms_lib.SPHERE:
      sizes[i] = [rng.uniform(0.2, 0.5), 0, 0]
    elif t in (geoms_lib.CAPSULE, geoms_lib.CYLINDER):
      sizes[i] = [rng.uniform(0.1, 0.3), rng.uniform(0.3, 0.8), 0]
    else:
      sizes[i] = rng.uniform(0.15, 0.6, 3)
  radius = rng.uniform(0.7, 8.0, (n_envs, N_OBST))
  ang = rng.uniform(-np.pi, np.pi, (n_envs, N_OBST))
  pos = np.stack([radius * np.cos(ang), radius * np.sin(ang), rng.uniform(0.2, 1.5, (n_envs, N_OBST))], -1)
  mat = _rand_rot(rng, n_envs * N_OBST, np.pi / 2).reshape(n_envs, N_OBST, 3, 3)
  types = np.array([geoms_lib.PLANE] + _TYPES, np.int32)
  all_sizes = np.concatenate([np.array([[0, 0, 1]], np.float32), sizes])
  all_pos = np.concatenate([np.zeros((n_envs, 1, 3)), pos], 1).astype(np.float32)
  all_mat = np.concatenate([np.broadcast_to(np.eye(3), (n_envs, 1, 3, 3)), mat], 1).astype(np.float32)
  sensor_pos = np.concatenate(
      [rng.normal(0, 0.1, (n_envs, 2)), SENSOR_HEIGHT + rng.normal(0, 0.02, (n_envs, 1))], -1
  ).astype(np.float32)
  sensor_mat = _rand_rot(rng, n_envs, 0.1)
  return dict(types=types, sizes=all_sizes, pos=all_pos, mat=all_mat, sensor_pos=sensor_pos, sensor_mat=sensor_mat)


def make_mj_model(scene, cylinders_as_capsules: bool):
  """A C MuJoCo model with the scene's geoms (poses are overwritten per env), one material and
  one free body (mjx needs >= 1 dof); the free body's geom is in group 3 (excluded)."""
  import mujoco  # noqa: PLC0415

  spec = mujoco.MjSpec()
  spec.add_material(name="mat", rgba=[0.5, 0.5, 0.5, 1])
  wb = spec.worldbody
  for t, s in zip(scene["types"], scene["sizes"]):
    t = int(t)
    if cylinders_as_capsules and t == geoms_lib.CYLINDER:
      t = geoms_lib.CAPSULE
    size = np.array(s, np.float64)
    if t == geoms_lib.PLANE:
      size = np.array([0.0, 0.0, 1.0])
    wb.add_geom(type=mujoco.mjtGeom(t), size=size, material="mat", group=0)  # same codes
  body = wb.add_body(name="dof_body", pos=[0, 0, -50])
  body.add_freejoint()
  body.add_geom(type=mujoco.mjtGeom.mjGEOM_SPHERE, size=[0.05, 0, 0], group=3, mass=1.0)
  model = spec.compile()
  return model


def _time_case(fn, args, repeats: int, max_case_s: float):
  t0 = time.perf_counter()
  compiled = jax.jit(fn).lower(*args).compile()
  compile_s = time.perf_counter() - t0
  jax.block_until_ready(compiled(*args))  # warm-up
  times = []
  for _ in range(repeats):
    t0 = time.perf_counter()
    jax.block_until_ready(compiled(*args))
    times.append(time.perf_counter() - t0)
    if sum(times) > max_case_s:
      break
  return compile_s, statistics.median(times), len(times)


def _ours_fn(method, static_types=None):
  def fn(types, sizes, pos, mat, sensor_pos, sensor_mat, dirs_s):
    def one(p, m, sp, sm):
      g = lidar.Geoms(type=types, pos=p, mat=m, size=sizes, valid=jnp.ones(types.shape, bool))
      return lidar.raycast(g, sp, lidar.rotate(sm, dirs_s), method=method, static_types=static_types)

    return jax.vmap(one)(pos, mat, sensor_pos, sensor_mat)

  return fn


def _sensor_fn(static_types=None):
  params = lidar.SensorParams(dropout=0.02)

  def fn(types, sizes, pos, mat, sensor_pos, sensor_mat, dirs_s, keys):
    def one(p, m, sp, sm, k):
      g = lidar.Geoms(type=types, pos=p, mat=m, size=sizes, valid=jnp.ones(types.shape, bool))
      return lidar.scan(params, k, g, sp, sm, dirs_s, static_types=static_types)

    return jax.vmap(one)(pos, mat, sensor_pos, sensor_mat, keys)

  return fn


CASTERS = ("ours", "ours_static", "ours_scan", "ours_sensor", "ours_sensor_static", "mjx",
           "mujoco_lidar")


class _Casters:
  """Builds (fn, args) for a caster at a given scene / ray set; raises with a reason if n/a."""

  def __init__(self):
    self._mjx_cache = {}
    self._ml_cache = {}

  def build(self, name, scene, dirs_s, angles):
    common = (
        jnp.asarray(scene["types"]), jnp.asarray(scene["sizes"]), jnp.asarray(scene["pos"]),
        jnp.asarray(scene["mat"]), jnp.asarray(scene["sensor_pos"]), jnp.asarray(scene["sensor_mat"]),
    )
    if name == "ours":
      return _ours_fn("dense"), common + (dirs_s,)
    if name == "ours_static":
      return _ours_fn("dense", scene["types"]), common + (dirs_s,)
    if name == "ours_scan":
      return _ours_fn("scan"), common + (dirs_s,)
    if name in ("ours_sensor", "ours_sensor_static"):
      keys = jax.random.split(jax.random.PRNGKey(0), scene["pos"].shape[0])
      st = scene["types"] if name == "ours_sensor_static" else None
      return _sensor_fn(st), common + (dirs_s, keys)
    if name == "mjx":
      return self._mjx(scene, dirs_s)
    if name == "mujoco_lidar":
      return self._mujoco_lidar(scene, angles)
    raise ValueError(name)

  def _mjx(self, scene, dirs_s):
    import mujoco  # noqa: PLC0415
    from mujoco import mjx  # noqa: PLC0415

    if "model" not in self._mjx_cache:
      model = make_mj_model(scene, cylinders_as_capsules=True)
      data = mujoco.MjData(model)
      mujoco.mj_kinematics(model, data)
      self._mjx_cache["model"] = (mjx.put_model(model), mjx.put_data(model, data), model.ngeom)
    mx, dx, ngeom = self._mjx_cache["model"]
    n_scene = scene["types"].shape[0]
    e = scene["pos"].shape[0]
    extra = ngeom - n_scene
    # poses for all model geoms: scene geoms + the (excluded) dof-body geom
    xpos = np.concatenate([scene["pos"], np.broadcast_to(dx.geom_xpos[n_scene:], (e, extra, 3))], 1)
    xmat = np.concatenate([scene["mat"], np.broadcast_to(np.asarray(dx.geom_xmat[n_scene:]), (e, extra, 3, 3))], 1)
    geomgroup = (1, 1, 1, 0, 1, 1)

    def fn(xpos, xmat, sensor_pos, sensor_mat, dirs_s):
      def one(xp, xm, sp, sm):
        d = dx.replace(geom_xpos=xp, geom_xmat=xm)
        dirs_w = lidar.rotate(sm, dirs_s)
        return jax.vmap(lambda v: mjx.ray(mx, d, sp, v, geomgroup=geomgroup))(dirs_w)

      return jax.vmap(one)(xpos, xmat, sensor_pos, sensor_mat)

    return fn, (jnp.asarray(xpos, jnp.float32), jnp.asarray(xmat, jnp.float32),
                jnp.asarray(scene["sensor_pos"]), jnp.asarray(scene["sensor_mat"]), dirs_s)

  def _mujoco_lidar(self, scene, angles):
    # NB: 'from mujoco_lidar.core_jax import mjlidar_jax' recurses forever in 0.3.5
    mod = importlib.import_module("mujoco_lidar.core_jax.mjlidar_jax")
    if "lidar" not in self._ml_cache:
      model = make_mj_model(scene, cylinders_as_capsules=False)
      n_scene = scene["types"].shape[0]
      self._ml_cache["lidar"] = mod.MjLidarJax(model, geom_ids=np.arange(n_scene))
    ml = self._ml_cache["lidar"]

    def fn(xpos, xmat, sensor_pos, sensor_mat, theta, phi):
      return ml.trace_rays_batch(xpos, xmat, sensor_pos, sensor_mat, theta, phi)[0]

    return fn, (jnp.asarray(scene["pos"]), jnp.asarray(scene["mat"]), jnp.asarray(scene["sensor_pos"]),
                jnp.asarray(scene["sensor_mat"]), angles[:, 0], angles[:, 1])


def main(argv=None):
  ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
  ap.add_argument("--tiny", action="store_true", help="small CPU-friendly sizes")
  ap.add_argument("--envs", type=str, default=None, help="comma list, default 1,1024,4096")
  ap.add_argument("--rays", type=str, default=None, help="comma list, default 1000,4000,20000")
  ap.add_argument("--casters", type=str, default=",".join(CASTERS))
  ap.add_argument("--repeats", type=int, default=None, help="timed calls per case (default 10, tiny 3)")
  ap.add_argument("--max-case-seconds", type=float, default=30.0, help="stop repeating a case after this")
  ap.add_argument("--out", type=str, default="lidar_bench.json")
  args = ap.parse_args(argv)

  envs = [int(x) for x in (args.envs or ("1,8" if args.tiny else "1,1024,4096")).split(",")]
  rays = [int(x) for x in (args.rays or ("100,400" if args.tiny else "1000,4000,20000")).split(",")]
  repeats = args.repeats or (3 if args.tiny else 10)
  casters = [c.strip() for c in args.casters.split(",") if c.strip()]
  unknown = sorted(set(casters) - set(CASTERS))
  if unknown:
    ap.error(f"unknown --casters {unknown}; known: {list(CASTERS)}")
  if repeats < 1 or min(envs) < 1 or min(rays) < 1:
    ap.error("--repeats, --envs and --rays must be >= 1")

  dev = jax.devices()[0]
  _log(f"# lidar bench: backend={jax.default_backend()} device={dev.device_kind} jax={jax.__version__}")
  _log(f"# envs={envs} rays={rays} casters={casters} repeats={repeats}")

  table = lidar.load_mid360_table()
  if max(rays) > len(table):  # table[:r] would cast fewer rays than the rate counts
    ap.error(f"--rays {max(rays)} exceeds the Mid-360 table's {len(table)} rows")
  notes = {
      "mjx": "mjx.ray has no cylinder: its scene uses capsules in place of the 4 cylinders",
      "scene": f"{N_OBST} obstacles (4 sphere, 4 capsule, 4 cylinder, 4 box) + ground plane, per-env poses",
  }

  def write(results):  # after every case, replaced whole: a killed run keeps its cases
    out = dict(
        device=dict(backend=jax.default_backend(), kind=dev.device_kind, platform=platform.platform()),
        versions=dict(jax=jax.__version__, python=sys.version.split()[0]),
        config=dict(envs=envs, rays=rays, repeats=repeats, casters=casters, tiny=args.tiny),
        notes=notes,
        results=results,
    )
    atomic_write(args.out, json.dumps(out, indent=2))
    return out

  builder = _Casters()
  results = []
  unavailable = {}
  max_e = max(envs)
  full_scene = make_scene(max_e, seed=0)
  for e in envs:
    per_env = ("pos", "mat", "sensor_pos", "sensor_mat")
    scene = {k: (v[:e] if k in per_env else v) for k, v in full_scene.items()}
    for r in rays:
      angles = jnp.asarray(table[:r])
      dirs_s = lidar.angles_to_dirs(angles)
      for name in casters:
        rec = dict(caster=name, envs=e, rays=r)
        if name in unavailable:
          rec.update(status="n/a", note=unavailable[name])
          results.append(rec)
          write(results)
          continue
        _log(f"... {name:13s} envs={e:5d} rays={r:6d}")
        try:
          fn, fargs = builder.build(name, scene, dirs_s, angles)
        except Exception as ex:  # noqa: BLE001  (caster unavailable: report why)
          reason = f"{type(ex).__name__}: {ex}".splitlines()[0][:200]
          unavailable[name] = reason
          rec.update(status="n/a", note=reason)
          results.append(rec)
          write(results)
          _log(f"    n/a: {reason}")
          continue
        try:
          compile_s, run_s, n = _time_case(fn, fargs, repeats, args.max_case_seconds)
          rec.update(status="ok", compile_s=compile_s, run_s=run_s, timed_calls=n,
                     rays_per_s=e * r / run_s)
          _log(f"    compile {compile_s:7.2f} s   run {run_s * 1e3:9.3f} ms   {e * r / run_s / 1e6:10.2f} Mrays/s")
        except Exception as ex:  # noqa: BLE001
          msg = f"{type(ex).__name__}: {ex}"
          short = "OOM" if "RESOURCE_EXHAUSTED" in msg or "out of memory" in msg.lower() else msg.splitlines()[0][:200]
          rec.update(status="error", note=short)
          _log(f"    error: {short}")
          if short != "OOM":
            traceback.print_exc()
        finally:
          fargs = fn = None
        results.append(rec)
        write(results)
  _log("")
  _log("| caster | envs | rays/env | compile (s) | median step (ms) | Mrays/s | note |")
  _log("|---|---:|---:|---:|---:|---:|---|")
  for rec in results:
    if rec.get("status") == "ok":
      _log(f"| {rec['caster']} | {rec['envs']} | {rec['rays']} | {rec['compile_s']:.2f} | "
           f"{rec['run_s'] * 1e3:.3f} | {rec['rays_per_s'] / 1e6:.2f} | |")
    else:
      _log(f"| {rec['caster']} | {rec['envs']} | {rec['rays']} | - | - | {rec['status']} | {rec.get('note', '')} |")
  _log("")
  for k, v in notes.items():
    _log(f"- {k}: {v}")

  out = write(results)
  _log(f"# wrote {args.out}")
  return out


if __name__ == "__main__":
  main()
