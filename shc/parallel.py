"""Data parallelism: one ``jax.sharding.Mesh`` with a single ``"data"`` axis.

Training and evaluation run as ordinary ``jax.jit`` programs written for the *global*
batch; the shardings below only say where the data lives (envs / trials split along
the ``"data"`` axis, everything else replicated). XLA inserts the collectives (the
gradient all-reduce of the loss, the batch statistics), so the same code and the same
config compute the same numbers on 1 device or N, up to float summation order.

    initialize_distributed()            # jax.distributed.initialize() if the env asks for it
    mesh = make_mesh(num_devices)       # 0 = every device of every process
    x = put(host_tree, data_sharding(mesh))
    host = to_host(x)                   # numpy on every process (a collective if multi-host)

Multi-host (one process per host, all started with the same command): set

* ``SHC_COORDINATOR=host:port`` (the address of process 0, reachable by all),
  ``SHC_NUM_PROCESSES=N`` and ``SHC_PROCESS_ID=i`` (0 .. N-1, different on every
  host); optionally ``SHC_LOCAL_DEVICE_IDS=0,1,...`` (the GPUs this process uses);
* or ``SHC_DISTRIBUTED=auto``: ``jax.distributed.initialize()`` with JAX's own
  cluster detection (SLURM, Open MPI, Kubernetes/GKE, Cloud TPU).

Nothing set: a single process (no ``jax.distributed``).
"""

from __future__ import annotations

import os
from typing import Any, Mapping

import jax
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec as P

DATA_AXIS = "data"
ENV_COORDINATOR = "SHC_COORDINATOR"
ENV_NUM_PROCESSES = "SHC_NUM_PROCESSES"
ENV_PROCESS_ID = "SHC_PROCESS_ID"
ENV_LOCAL_DEVICE_IDS = "SHC_LOCAL_DEVICE_IDS"
ENV_DISTRIBUTED = "SHC_DISTRIBUTED"

_initialized = [False]


def _int_var(env: Mapping[str, str], name: str) -> int:
    raw = env[name]
    try:
        return int(raw)
    except ValueError:
        raise ValueError(f"{name}={raw!r} is not an integer") from None


def distributed_settings(environ: Mapping[str, str] | None = None) -> dict | None:
    """The ``jax.distributed.initialize`` keyword arguments the environment asks for:
    a dict (empty for ``SHC_DISTRIBUTED=auto``: JAX detects the cluster), or None for a
    single-process run. Raises ValueError on an incomplete or inconsistent setting."""
    env = os.environ if environ is None else environ
    names = (ENV_COORDINATOR, ENV_NUM_PROCESSES, ENV_PROCESS_ID)
    given = [n for n in names if env.get(n, "")]
    mode = env.get(ENV_DISTRIBUTED, "").strip().lower()
    if mode not in ("", "auto", "0", "off", "false", "no"):
        raise ValueError(f"{ENV_DISTRIBUTED}={env[ENV_DISTRIBUTED]!r}; expected 'auto' (or "
                         "unset / 0 / off)")
    if mode in ("0", "off", "false", "no"):
        if given:
            raise ValueError(f"{ENV_DISTRIBUTED}={env[ENV_DISTRIBUTED]!r} turns jax.distributed "
                             f"off but {', '.join(given)} is set")
        return None
    if given:
        if mode == "auto":
            raise ValueError(f"{ENV_DISTRIBUTED}=auto lets JAX detect the cluster; do not also "
                             f"set {', '.join(given)}")
        missing = [n for n in names if n not in given]
        if missing:
            raise ValueError(f"multi-host launch: {', '.join(given)} set but {', '.join(missing)} "
                             f"missing (set all of {', '.join(names)})")
        n, pid = _int_var(env, ENV_NUM_PROCESSES), _int_var(env, ENV_PROCESS_ID)
        if n < 1:
            raise ValueError(f"{ENV_NUM_PROCESSES}={n} must be >= 1")
        if not 0 <= pid < n:
            raise ValueError(f"{ENV_PROCESS_ID}={pid} must be in [0, {ENV_NUM_PROCESSES}={n})")
        coord = env[ENV_COORDINATOR].strip()
        if ":" not in coord:
            raise ValueError(f"{ENV_COORDINATOR}={coord!r} must be host:port (process 0's "
                             "address)")
        kw: dict[str, Any] = {"coordinator_address": coord, "num_processes": n,
                              "process_id": pid}
        local = env.get(ENV_LOCAL_DEVICE_IDS, "").strip()
        if local:
            try:
                kw["local_device_ids"] = [int(s) for s in local.split(",") if s.strip()]
            except ValueError:
                raise ValueError(f"{ENV_LOCAL_DEVICE_IDS}={local!r} must be comma-separated "
                                 "integers") from None
        return kw
    if env.get(ENV_LOCAL_DEVICE_IDS, ""):
        raise ValueError(f"{ENV_LOCAL_DEVICE_IDS} is only used with {ENV_COORDINATOR} / "
                         f"{ENV_NUM_PROCESSES} / {ENV_PROCESS_ID}")
    return {} if mode == "auto" else None


def initialize_distributed(environ: Mapping[str, str] | None = None) -> bool:
    """Call ``jax.distributed.initialize`` when the environment asks for it (see the module
    docstring). Must run before anything touches a JAX device. Returns whether this
    process is part of a multi-process run; calling it again is a no-op."""
    if _initialized[0]:
        return True
    kw = distributed_settings(environ)
    if kw is None:
        return False
    try:
        jax.distributed.initialize(**kw)
    except RuntimeError as e:
        raise RuntimeError(f"jax.distributed.initialize({kw}) failed: {e}. It must run before "
                           "any JAX computation or device query in this process") from e
    _initialized[0] = True
    return True


def is_main_process() -> bool:
    """True on process 0 (the one that writes logs, TensorBoard, checkpoints, exports)."""
    return jax.process_index() == 0


def make_mesh(num_devices: int = 0, devices=None) -> Mesh:
    """A 1D mesh (axis ``"data"``) over the first ``num_devices`` of ``devices``
    (default ``jax.devices()``: every device of every process); 0 = all of them."""
    devs = list(jax.devices() if devices is None else devices)
    n = int(num_devices)
    if n < 0:
        raise ValueError(f"num_devices={n} must be >= 0 (0 = all {len(devs)} devices)")
    if n == 0:
        n = len(devs)
    if n > len(devs):
        hint = (" (on a CPU, XLA_FLAGS=--xla_force_host_platform_device_count=N makes N host "
                "devices)" if devs and devs[0].platform == "cpu" else "")
        raise ValueError(f"num_devices={n} but only {len(devs)} {devs[0].platform if devs else ''} "
                         f"device(s) are visible{hint}")
    if devices is None and jax.process_count() > 1 and n != len(devs):
        raise ValueError(f"num_devices={n}: a multi-process run ({jax.process_count()} processes)"
                         f" uses every device of every process ({len(devs)}); set 0")
    return Mesh(np.array(devs[:n], dtype=object), (DATA_AXIS,))


def mesh_size(mesh: Mesh) -> int:
    return int(mesh.devices.size)


def replicated(mesh: Mesh) -> NamedSharding:
    return NamedSharding(mesh, P())


def data_sharding(mesh: Mesh, axis: int = 0) -> NamedSharding:
    """Split dimension ``axis`` (the env / trial axis) along ``"data"``."""
    return NamedSharding(mesh, P(*([None] * axis), DATA_AXIS))


def check_batch(num_envs: int, num_devices: int, num_minibatches: int) -> None:
    """The global env count must split evenly over devices and, within every device,
    over the minibatches."""
    b, d, m = int(num_envs), int(num_devices), int(num_minibatches)
    if b <= 0 or m <= 0:
        raise ValueError(f"train.num_envs={b} and agent.num_minibatches={m} must be positive")
    if b % (d * m):
        sizes = ", ".join(str(k * d * m) for k in range(max(b // (d * m), 1),
                                                        max(b // (d * m), 1) + 3))
        raise ValueError(
            f"train.num_envs={b} (the global env count) must be divisible by num_devices x "
            f"agent.num_minibatches = {d} x {m} = {d * m}: every device holds num_envs / "
            f"num_devices envs and every minibatch takes the same number of them from every "
            f"device. Use e.g. num_envs in ({sizes}), or change train.num_devices / "
            "agent.num_minibatches")


def _in_place(x, sharding) -> bool:
    """``x`` already lies as ``sharding`` says: the same mesh (so jit sees the same
    abstract value) and an equivalent layout (e.g. P() and P("data") on one device)."""
    if not isinstance(x, jax.Array):
        return False
    s = x.sharding
    if s == sharding:
        return True
    return (isinstance(s, NamedSharding) and isinstance(sharding, NamedSharding)
            and s.mesh == sharding.mesh and s.is_equivalent_to(sharding, x.ndim))


def _leaf_put(x, sharding):
    if _in_place(x, sharding):
        return x
    if jax.process_count() == 1 or (isinstance(x, jax.Array) and not x.is_fully_addressable):
        return jax.device_put(x, sharding)
    host = np.asarray(x)
    return jax.make_array_from_callback(host.shape, sharding, lambda idx: host[idx])


def put(tree, shardings):
    """Place a pytree (numpy, or jax arrays) with ``shardings`` (one Sharding for every
    leaf, or a pytree of them that is a prefix of ``tree``). Multi-process: every process must pass
    the same values (each keeps the shards of its own devices)."""
    if isinstance(shardings, jax.sharding.Sharding):
        return jax.tree.map(lambda x: _leaf_put(x, shardings), tree)
    # ``shardings`` is a prefix of ``tree``: each sharding applies to a whole subtree.
    return jax.tree.map(lambda sh, sub: jax.tree.map(lambda x: _leaf_put(x, sh), sub),
                        shardings, tree)


def _leaf_host(x):
    if isinstance(x, jax.Array) and not x.is_fully_addressable:
        if x.is_fully_replicated:  # every process holds the whole value
            return np.asarray(x.addressable_data(0))
        from jax.experimental import multihost_utils

        return np.asarray(multihost_utils.process_allgather(x, tiled=True))
    return np.asarray(jax.device_get(x))


def to_host(tree):
    """Every leaf as a numpy array holding the *global* value. Multi-process: a collective
    for arrays split over processes (every process must call it, in the same order)."""
    return jax.tree.map(_leaf_host, tree)


def sync(name: str) -> None:
    """Barrier across processes (no-op in a single process)."""
    if jax.process_count() > 1:
        from jax.experimental import multihost_utils

        multihost_utils.sync_global_devices(name)


def any_process(*flags: bool):
    """For each flag, whether it is true on any process (all processes must call it
    together). One flag: a bool; several: a tuple of bools."""
    vals = np.asarray([bool(f) for f in flags], np.int32)
    if jax.process_count() > 1:
        from jax.experimental import multihost_utils

        vals = np.asarray(multihost_utils.process_allgather(vals)).reshape(-1, len(flags))
        vals = vals.max(axis=0)
    out = tuple(bool(v) for v in vals)
    return out[0] if len(out) == 1 else out


def pad_leading(tree, multiple: int):
    """Pad every leaf's leading axis to a multiple of ``multiple`` by repeating its first
    entry (valid inputs, results to be dropped). Returns ``(padded, n)``, ``n`` the original
    length."""
    lens = {int(np.shape(x)[0]) for x in jax.tree.leaves(tree)}
    if len(lens) != 1:
        raise ValueError(f"leaves disagree on the leading (batch) length: {sorted(lens)}")
    n = lens.pop()
    if n == 0:
        raise ValueError("cannot shard an empty batch")
    pad = (-n) % int(multiple)
    if pad == 0:
        return tree, n

    def one(x):
        x = np.asarray(x) if not isinstance(x, jax.Array) else x
        xp = jax.numpy if isinstance(x, jax.Array) else np
        rep = xp.repeat(x[:1], pad, axis=0)
        return xp.concatenate([x, rep], axis=0)

    return jax.tree.map(one, tree), n
