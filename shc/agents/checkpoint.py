"""Checkpoints: Orbax save/restore of the whole training state, and a small policy export.

Training checkpoints (:class:`Checkpointer`) live in ``<dir>/<step>/`` as two
Orbax items managed by an ``orbax.checkpoint.CheckpointManager`` (keeps the last
``max_to_keep``):

* ``state``: every array leaf of the :class:`~shc.agents.learner.TrainState` --
  params, optimizer state, normalizer, rng, counters, Lagrange multipliers,
  curriculum and (unless ``include_env_state=False``) the rollout state: env
  states, GRU carries, episode accumulators. Leaves are stored flat
  (``leaf_00000`` ...) so any env-state pytree works.
* ``meta`` (JSON): format version, the config, the env spec (observation spec,
  action size, cost names), every leaf's path / shape / dtype / CRC32, and
  whether the env state is included.
* ``shc_files.json``: size and CRC32 of every file Orbax wrote for ``state``,
  checked before any array is read (a damaged file is reported as such instead of
  surfacing as a tensorstore error).

Restoring checks, before reading any array, that the checkpoint is compatible with
the current run -- algorithm, network sizes, observation spec, action size, cost
names, env kind, number of envs (when env states are stored), then every leaf's
shape and dtype -- and raises :class:`CheckpointError` naming each mismatch. Any
unreadable / truncated file or a CRC mismatch raises :class:`CheckpointError`
saying the checkpoint is corrupted. Other config changes (learning rate, number of
training steps, kappa, ...) are allowed on resume.

Devices and processes: :meth:`Checkpointer.save` gathers every leaf's *global*
value to the host (:func:`shc.parallel.to_host`; a collective when the env state
is split over several processes, so every process calls ``save``), and the files
are written once, by process 0 (Orbax writes numpy arrays and JSON on its primary
host only; the file manifest is written by process 0). A checkpoint therefore
holds the global arrays, independent of the device count of the run that wrote
it; :meth:`Checkpointer.restore` reads them as host arrays and, given
``shardings`` (e.g. ``learner.state_shardings``), places them on the current mesh,
so a checkpoint from N devices resumes on M. Multi-host restores need the
checkpoint directory on a file system every process can read.

Policy export (:func:`export_policy`, :func:`load_policy`): ``policy.msgpack``
(the actor's params, ``networks.ACTOR_PARAMS``, + normalizer, flax.serialization;
no critics, so a G1 policy is 3.9 MB, not 6.6 MB) and ``policy.json`` (config + spec),
each written to a temporary file and renamed into place (by the caller on process
0 only, see ``shc.train``). An export with the critics may also hold the run's state
apart from the optimizer's moments and the envs (:func:`run_leaves`: train-step count,
learning rate, Lagrange multipliers, curriculum), which :func:`warm_start` with
``continue_run=True`` (``train.init_continue``) carries on from.
"""

from __future__ import annotations

import json
import os
import zlib
from typing import Any, Mapping

import flax.serialization
import jax
import jax.numpy as jnp
import numpy as np

from shc import parallel

FORMAT_VERSION = 1
EXPORT_FORMAT_VERSION = 2  # 2: actor params only (1: all params, still read)
EXPORT_READABLE = (1, 2)
POLICY_FILE = "policy.msgpack"
POLICY_META = "policy.json"
MANIFEST = "shc_files.json"

# Config entries that must match between a checkpoint and the run restoring it (a run
# changes variant by warm-starting a new run from it: ``train.init_from``).
COMPAT_KEYS = ("variant", "agent.algo", "agent.network", "env.kind")
# agent.network entries that may differ on resume: initialization, memory and
# gradient-routing switches, and how the same parameters are computed (encoder
# chunking, dtype, implementation and kernel knobs), none of which changes the
# parameter tree.
NETWORK_FREE_KEYS = ("init_log_std", "remat_encoder", "value_grad_to_perception",
                     "encoder_chunk", "encoder_dtype", "encoder_impl", "encoder_kernel")


class CheckpointError(RuntimeError):
    """A checkpoint is incompatible with the current config, or corrupted."""


# --------------------------------------------------------------------------------------
# helpers


def config_to_dict(cfg) -> dict:
    """ConfigDict / mapping -> JSON-able nested dict (tuples become lists)."""
    if hasattr(cfg, "to_dict"):
        cfg = cfg.to_dict()
    return json.loads(json.dumps(cfg, default=_json_default))


def _json_default(o):
    if isinstance(o, (np.generic,)):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    if hasattr(o, "to_dict"):
        return o.to_dict()
    if isinstance(o, (set, frozenset)):
        return sorted(o)
    return str(o)


def _lookup(d: Mapping, dotted: str):
    cur: Any = d
    for part in dotted.split("."):
        if not isinstance(cur, Mapping) or part not in cur:
            return None
        cur = cur[part]
    return cur


def _diff(a, b, prefix: str) -> list[str]:
    """Human-readable differences between two JSON-like values."""
    if isinstance(a, Mapping) and isinstance(b, Mapping):
        out = []
        for k in sorted(set(a) | set(b)):
            out += _diff(a.get(k), b.get(k), f"{prefix}.{k}")
        return out
    if a != b:
        return [f"{prefix}: checkpoint has {json.dumps(a)}, current config has {json.dumps(b)}"]
    return []


def _leaves(tree) -> list[tuple[str, Any]]:
    flat, _ = jax.tree_util.tree_flatten_with_path(tree)
    return [(jax.tree_util.keystr(p), leaf) for p, leaf in flat]


def _leaf_info(path: str, x) -> dict:
    return {"path": path, "shape": [int(d) for d in np.shape(x)],
            "dtype": str(jnp.dtype(getattr(x, "dtype", np.asarray(x).dtype)))}


def _crc(x: np.ndarray) -> int:
    return zlib.crc32(np.ascontiguousarray(x).view(np.uint8).reshape(-1).data) & 0xFFFFFFFF


def _file_crc(path: str) -> int:
    crc = 0
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 22), b""):
            crc = zlib.crc32(chunk, crc)
    return crc & 0xFFFFFFFF


def _file_manifest(root: str) -> dict:
    out = {}
    for dirpath, _, files in os.walk(root):
        for name in files:
            full = os.path.join(dirpath, name)
            out[os.path.relpath(full, root)] = [os.path.getsize(full), _file_crc(full)]
    return out


def atomic_write(path: str, data: bytes | str) -> None:
    """Write ``data`` (str: UTF-8) to ``path`` whole or not at all: a temporary file
    beside it (removed if the write fails), synced, then renamed over it."""
    tmp = f"{path}.tmp.{os.getpid()}"
    try:
        with open(tmp, "wb") as f:
            f.write(data.encode() if isinstance(data, str) else data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.remove(tmp)
        raise


def check_compatible(meta: Mapping, cfg_dict: Mapping, spec: Mapping,
                     include_env_state: bool, where: str = "checkpoint") -> None:
    """Raise :class:`CheckpointError` listing every incompatibility of ``meta`` with
    the current config / spec."""
    problems = []
    version = meta.get("format_version")
    if version != FORMAT_VERSION:
        problems.append(f"format_version: checkpoint has {version}, this code reads "
                        f"{FORMAT_VERSION}")
    saved_cfg = meta.get("config", {})
    for key in COMPAT_KEYS:
        a, b = _lookup(saved_cfg, key), _lookup(cfg_dict, key)
        if key == "agent.network" and isinstance(a, Mapping) and isinstance(b, Mapping):
            a = {k: v for k, v in a.items() if k not in NETWORK_FREE_KEYS}
            b = {k: v for k, v in b.items() if k not in NETWORK_FREE_KEYS}
        problems += _diff(a, b, key)
    if include_env_state and meta.get("includes_env_state"):
        problems += _diff(_lookup(saved_cfg, "train.num_envs"),
                          _lookup(cfg_dict, "train.num_envs"), "train.num_envs")
    saved_spec = meta.get("spec", {})
    problems += _diff(saved_spec, json.loads(json.dumps(spec)), "spec")
    if problems:
        raise CheckpointError(
            f"{where} is incompatible with the current configuration:\n  - "
            + "\n  - ".join(problems))


# --------------------------------------------------------------------------------------
# training checkpoints


class Checkpointer:
    """Orbax ``CheckpointManager`` around :class:`~shc.agents.learner.TrainState`.

    Args:
      directory: where the step folders go (created if missing).
      max_to_keep: keep the last K checkpoints (None: all).
      include_env_state: store the rollout state (env states, GRU carries, episode
        accumulators). Without it checkpoints are small, and :meth:`restore` returns a
        state with ``rollout=None`` that the caller fills with fresh resets.
      read_only: open an existing folder for reading only (no directory creation).
    """

    def __init__(self, directory: str, max_to_keep: int | None = 3,
                 include_env_state: bool = True, read_only: bool = False):
        import orbax.checkpoint as ocp  # local: only checkpointing needs orbax

        self._ocp = ocp
        self.directory = os.path.abspath(os.fspath(directory))
        self.include_env_state = bool(include_env_state)
        options = ocp.CheckpointManagerOptions(
            max_to_keep=int(max_to_keep) if max_to_keep else None,
            enable_async_checkpointing=False, create=not read_only, read_only=read_only)
        self.manager = ocp.CheckpointManager(self.directory, options=options,
                                             item_names=("state", "meta"))

    # -- queries ----------------------------------------------------------------------
    def all_steps(self) -> list[int]:
        self.manager.reload()
        return list(self.manager.all_steps())

    def latest_step(self) -> int | None:
        self.manager.reload()
        return self.manager.latest_step()

    def read_meta(self, step: int | None = None) -> dict:
        step = self._resolve(step)
        try:
            out = self.manager.restore(step, args=self._ocp.args.Composite(
                meta=self._ocp.args.JsonRestore()))
            meta = out["meta"]
        except Exception as e:  # noqa: BLE001 - orbax raises many types here
            raise CheckpointError(
                f"checkpoint {self.directory}/{step} is corrupted: cannot read its metadata "
                f"({type(e).__name__}: {e})") from e
        if not isinstance(meta, Mapping) or "leaves" not in meta:
            raise CheckpointError(f"checkpoint {self.directory}/{step} is corrupted: its "
                                  "metadata is not a shc checkpoint record")
        return dict(meta)

    def _resolve(self, step):
        if step is None:
            step = self.latest_step()
            if step is None:
                raise CheckpointError(f"no checkpoint in {self.directory}")
        return int(step)

    # -- save -------------------------------------------------------------------------
    def save(self, step: int, state, cfg, spec: Mapping, force: bool = True) -> None:
        """Write ``state`` as checkpoint ``step`` (synchronously). Multi-process: every
        process calls it (the arrays are gathered from all of them); process 0 writes."""
        ocp = self._ocp
        if not self.include_env_state:
            state = state.replace(rollout=None)
        leaves = _leaves(state)
        host = parallel.to_host([x for _, x in leaves])
        arrays, infos = {}, []
        for i, ((path, _), x) in enumerate(zip(leaves, host)):
            x = np.asarray(x)
            info = _leaf_info(path, x)
            if x.size:
                name = f"leaf_{i:05d}"
                arrays[name] = x
                info["name"] = name
                info["crc32"] = _crc(x)
            infos.append(info)
        meta = {"format_version": FORMAT_VERSION, "step": int(step),
                "config": config_to_dict(cfg), "spec": json.loads(json.dumps(spec)),
                "includes_env_state": self.include_env_state,
                "normalizer_keys": sorted(getattr(state, "normalizer", None) or {}),
                "leaves": infos}
        if not arrays:
            raise CheckpointError("nothing to save: the training state has no arrays")
        self.manager.save(int(step), args=ocp.args.Composite(
            state=ocp.args.StandardSave(arrays), meta=ocp.args.JsonSave(meta)), force=force)
        self.manager.wait_until_finished()
        # File manifest (sizes + CRC32 of the written array files): lets restore detect a
        # damaged checkpoint before handing it to tensorstore.
        if parallel.is_main_process():
            step_dir = self._step_dir(step)
            manifest = {"files": _file_manifest(os.path.join(step_dir, "state"))}
            atomic_write(os.path.join(step_dir, MANIFEST), json.dumps(manifest).encode())
        parallel.sync(f"shc_checkpoint_saved_{int(step)}")

    def _step_dir(self, step: int) -> str:
        return os.path.join(self.directory, str(int(step)))

    def verify_files(self, step: int) -> None:
        """Check the array files of checkpoint ``step`` against its manifest (if any)."""
        step_dir = self._step_dir(step)
        path = os.path.join(step_dir, MANIFEST)
        if not os.path.exists(path):
            return  # written by an interrupted save: rely on the per-leaf checksums
        try:
            with open(path) as f:
                expected = json.load(f)["files"]
        except (OSError, ValueError, KeyError) as e:
            raise CheckpointError(f"checkpoint {step_dir} is corrupted: unreadable file "
                                  f"manifest ({e})") from e
        state_dir = os.path.join(step_dir, "state")
        for rel, (size, crc) in expected.items():
            f = os.path.join(state_dir, rel)
            if not os.path.isfile(f):
                raise CheckpointError(f"checkpoint {step_dir} is corrupted: {rel} is missing")
            if os.path.getsize(f) != size or _file_crc(f) != crc:
                raise CheckpointError(f"checkpoint {step_dir} is corrupted: {rel} does not "
                                      "match its recorded size/checksum")

    # -- restore ----------------------------------------------------------------------
    def restore_arrays(self, step: int | None = None, meta: Mapping | None = None):
        """Read every leaf of checkpoint ``step`` as numpy arrays (checks CRCs).

        Returns: (meta, list of arrays in leaf order).
        """
        ocp = self._ocp
        step = self._resolve(step)
        meta = meta if meta is not None else self.read_meta(step)
        self.verify_files(step)
        target = {}
        for info in meta["leaves"]:
            if "name" in info:
                target[info["name"]] = np.zeros(info["shape"], np.dtype(info["dtype"]))
        try:
            out = self.manager.restore(step, args=ocp.args.Composite(
                state=ocp.args.StandardRestore(target)))
            arrays = out["state"]
        except Exception as e:  # noqa: BLE001
            raise CheckpointError(
                f"checkpoint {self.directory}/{step} is corrupted: reading its arrays failed "
                f"({type(e).__name__}: {str(e)[:500]})") from e
        values = []
        for info in meta["leaves"]:
            if "name" not in info:
                values.append(np.zeros(info["shape"], np.dtype(info["dtype"])))
                continue
            x = np.asarray(arrays[info["name"]])
            if list(x.shape) != info["shape"] or _crc(x) != info["crc32"]:
                raise CheckpointError(
                    f"checkpoint {self.directory}/{step} is corrupted: leaf {info['path']} "
                    "does not match its recorded shape/checksum")
            values.append(x)
        return meta, values

    def restore(self, template, cfg, spec: Mapping, step: int | None = None, shardings=None):
        """Restore into the structure of ``template`` (a TrainState from ``init``).

        Returns the restored TrainState (``rollout=None`` if the checkpoint has no env
        state or ``include_env_state`` is off). Raises :class:`CheckpointError` on an
        incompatible or corrupted checkpoint. ``shardings``: None (arrays on the default
        device), or a callable ``state -> pytree of jax.sharding.Sharding`` such as
        ``learner.state_shardings`` (the arrays are placed with them: any device count).
        """
        step = self._resolve(step)
        meta = self.read_meta(step)
        where = f"checkpoint {self.directory}/{step}"
        check_compatible(meta, config_to_dict(cfg), spec, self.include_env_state, where)
        use_env = self.include_env_state and bool(meta.get("includes_env_state"))
        if not use_env:
            template = template.replace(rollout=None)
        cur = _leaves(template)
        saved = meta["leaves"]
        if not use_env and meta.get("includes_env_state"):
            saved = [s for s in saved if not s["path"].startswith(".rollout")]
        problems = []
        cur_paths = [p for p, _ in cur]
        saved_paths = [s["path"] for s in saved]
        if cur_paths != saved_paths:
            missing = [p for p in cur_paths if p not in set(saved_paths)]
            extra = [p for p in saved_paths if p not in set(cur_paths)]
            if missing:
                problems.append("leaves missing from the checkpoint: " + ", ".join(missing[:8])
                                + (" ..." if len(missing) > 8 else ""))
            if extra:
                problems.append("leaves only in the checkpoint: " + ", ".join(extra[:8])
                                + (" ..." if len(extra) > 8 else ""))
            if not missing and not extra:
                problems.append("leaves are in a different order")
        else:
            for (path, x), s in zip(cur, saved):
                info = _leaf_info(path, x)
                if info["shape"] != s["shape"] or info["dtype"] != s["dtype"]:
                    problems.append(f"{path}: checkpoint has {s['dtype']}{s['shape']}, current "
                                    f"state has {info['dtype']}{info['shape']}")
        if problems:
            hint = ""
            if cur_paths != saved_paths and all(
                    p.startswith(".opt_state") for p in set(cur_paths) ^ set(saved_paths)):
                hint = ("\nOnly the optimizer state's layout differs (since 2026-12-18 the "
                        "actor and the critics have Adam states of their own): continue the "
                        "run from it with train.init_from=<its workdir> "
                        "train.init_continue=True (fresh Adam moments, all else taken over)")
            raise CheckpointError(f"{where} does not match the current training state:\n  - "
                                  + "\n  - ".join(problems[:20]) + hint)
        _, values = self.restore_arrays(step, meta)
        if not use_env and meta.get("includes_env_state"):
            values = [v for v, s in zip(values, meta["leaves"])
                      if not s["path"].startswith(".rollout")]
        treedef = jax.tree_util.tree_structure(template)
        if shardings is None:
            return jax.tree_util.tree_unflatten(treedef, [jnp.asarray(v) for v in values])
        host = jax.tree_util.tree_unflatten(treedef, values)
        return parallel.put(host, shardings(host) if callable(shardings) else shardings)


# The TrainState leaves a continued run takes over (warm_start(continue_run=True)): what
# schedules the training, apart from the optimizer's moments (Adam's mu and nu, twice the
# parameters' size, are what a policy export leaves out) and the env states.
LEARNING_RATE_LEAF = ".opt_state.hyperparams['learning_rate']"
RUN_LEAVES = (".train_steps", ".env_steps", ".lagrange", LEARNING_RATE_LEAF)


def _is_run_leaf(key: str) -> bool:
    # the curriculum state holds per-env statistics only (its settings are the config's)
    return key in RUN_LEAVES or key.startswith(".curriculum")


def run_leaves(state) -> dict[str, np.ndarray]:
    """The leaves of ``state`` (a TrainState) a continued run takes over, as host arrays
    keyed by leaf path: train-step and env-step counters, the (KL-adaptive) learning
    rate, the Lagrange multipliers and the curriculum state (per-env levels, episode
    counts, success rates)."""
    flat = jax.tree_util.tree_flatten_with_path(state)[0]
    picked = {jax.tree_util.keystr(p): x for p, x in flat
              if _is_run_leaf(jax.tree_util.keystr(p))}
    return {k: np.asarray(v) for k, v in parallel.to_host(picked).items()}


def warm_start(state, source: str, spec: Mapping, step: int | None = None,
               continue_run: bool = False):
    """A fresh TrainState whose network parameters and observation normalizer come from
    another run's checkpoint (``train.init_from``): stage 2 of a staged training starts
    from stage 1's policy with its own optimizer, counters, envs and curriculum.

    Args:
      state: the new run's initial TrainState (from ``learner.init``).
      source: a run folder (with ``checkpoints/``), a checkpoints folder, or a policy
        export (:func:`export_policy`: the actor and normalizer, and the critics if it
        was written with ``critics=True``; the rest stays fresh).
      spec: the new learner's ``spec``; its observation spec must equal the source's.
      step: the source checkpoint (default: its latest).
      continue_run: also take over the source run's :data:`RUN_LEAVES` and curriculum
        (:func:`run_leaves`), so the new run continues it (its step count, learning
        rate, Lagrange multipliers, per-env curriculum levels) rather than starting a
        new stage; only Adam's moments, the rng and the envs are fresh. A checkpoint
        holds them; a policy export holds them when written with ``run_state``
        (``shc.train`` does so for ``export_critics``).
    Returns: (state, report) where report = {"source", "step", "copied": n,
      "fresh": [paths of parameters kept at their initialization: a layer (the
      leaves of one module, e.g. kernel and bias) is copied only if the source has
      every one of its leaves with the same path, shape and dtype],
      "continued": [paths of the run leaves taken over; empty unless continue_run]}.
    A source trained with other costs (its spec's ``cost_names``, names or order) keeps
    the cost critic's output layer fresh even where its shape matches (4 costs of
    another meaning are not this run's 4 costs); the layers below it are copied.

    Raises CheckpointError if the observation specs differ, or if no parameter matches;
    with ``continue_run``, if the source holds no run state, was trained with other
    costs (its Lagrange multipliers are per cost), or one of its run leaves is missing
    or differs in shape or dtype (e.g. another ``num_envs``).
    """
    if is_export(source):
        meta, saved = _export_leaves(source, state)
        directory = os.fspath(source)
        where = f"train.init_from policy export {directory}"
    else:
        src = os.path.join(source, "checkpoints")
        src = src if os.path.isdir(src) else source
        if not os.path.isdir(src):
            raise CheckpointError(f"train.init_from={source!r}: no such folder")
        ck = Checkpointer(src, include_env_state=False, read_only=True)
        meta, values = ck.restore_arrays(step)
        directory = ck.directory
        where = f"train.init_from checkpoint {directory}/{meta.get('step')}"
        saved = {info["path"]: (info, v) for info, v in zip(meta["leaves"], values)}
    a = meta.get("spec", {}).get("observation_spec")
    b = json.loads(json.dumps(spec)).get("observation_spec")
    if a != b:
        raise CheckpointError(f"{where}: its observation spec {a} differs from this run's {b}")
    src_costs = meta.get("spec", {}).get("cost_names")
    run_costs = list(spec.get("cost_names", ()))
    other_costs = src_costs is not None and list(src_costs) != run_costs
    if continue_run and other_costs:
        raise CheckpointError(
            f"{where}: cannot continue its run: it was trained with the costs {src_costs}, "
            f"this run has {run_costs}; warm-start it as a new stage instead "
            "(train.init_continue=False)")
    flat, treedef = jax.tree_util.tree_flatten_with_path(state)
    keys = [jax.tree_util.keystr(p) for p, _ in flat]

    def matches(key, x):
        info = saved.get(key, (None, None))[0]
        cur = _leaf_info(key, x)
        return info is not None and info["shape"] == cur["shape"] and info["dtype"] == cur["dtype"]

    def module(path):  # a layer's leaves (kernel, bias) are copied together or not at all
        return jax.tree_util.keystr(path[:-1])

    ok = {}
    for (path, x), key in zip(flat, keys):
        m = module(path)
        ok[m] = ok.get(m, True) and matches(key, x) and not (
            other_costs and m == COST_HEAD)
    if continue_run and not any(_is_run_leaf(k) for k in saved):
        raise CheckpointError(
            f"{where} holds no run state to continue (a policy export holds it only when "
            "written with its critics by shc.train since run_state was added); warm-start "
            "it as a new stage instead (train.init_continue=False)")

    def take(key, x):  # the source's value, placed like the leaf it replaces
        return jax.device_put(jnp.asarray(saved[key][1]), getattr(x, "sharding", None))

    out, copied, fresh, continued = [], 0, [], []
    for (path, x), key in zip(flat, keys):
        if continue_run and _is_run_leaf(key):
            if not matches(key, x):
                info, cur = saved.get(key, (None, None))[0], _leaf_info(key, x)
                there = "missing" if info is None else f"{info['shape']} {info['dtype']}"
                raise CheckpointError(
                    f"{where}: cannot continue its run: {key} is {there} there, "
                    f"{cur['shape']} {cur['dtype']} here (another num_envs or cost set?)")
            out.append(take(key, x))
            continued.append(key)
        elif not key.startswith((".params", ".normalizer")):
            out.append(x)
        elif ok[module(path)]:
            out.append(take(key, x))
            copied += 1
        else:
            out.append(x)
            fresh.append(key)
    if not copied:
        raise CheckpointError(f"{where}: no parameter of this run matches one of the source")
    report = {"source": directory, "step": int(meta.get("step", -1)), "copied": copied,
              "fresh": fresh, "continued": continued}
    return jax.tree_util.tree_unflatten(treedef, out), report


COST_HEAD = ".params['cost_critic']['out']"  # the layer with one output per cost


def _export_leaves(path: str, state) -> tuple[dict, dict]:
    """A policy export's arrays keyed like ``state``'s leaves (".params['actor']...").

    Returns (meta, {leaf path: (leaf info, array)}) for the export's parameters (the
    actor's, and the critics' where exported) and normalizer statistics; a subtree
    whose structure differs from ``state``'s is left out (its leaves stay fresh).
    """
    meta, blob = _read_export(path)
    try:
        raw = flax.serialization.msgpack_restore(blob)
    except Exception as e:  # noqa: BLE001
        raise CheckpointError(f"policy export {path} is corrupted: {e}") from e

    def restored(target, src):
        try:
            return flax.serialization.from_state_dict(target, src)
        except Exception:  # noqa: BLE001 -- another structure: keep the target's leaves fresh
            return None

    out = {}

    def add(prefix, tree):
        for p, v in jax.tree_util.tree_flatten_with_path(tree)[0]:
            key = prefix + jax.tree_util.keystr(p)
            v = np.asarray(v)
            out[key] = (_leaf_info(key, v), v)

    for name, src in (raw.get("params") or {}).items():
        if name in state.params:
            tree = restored(state.params[name], src)
            if tree is not None:
                add(f".params['{name}']", tree)
    if state.normalizer and raw.get("normalizer"):
        tree = restored(state.normalizer, raw["normalizer"])
        if tree is not None:
            add(".normalizer", tree)
    for key, v in (raw.get("run_state") or {}).items():  # already keyed by leaf path
        v = np.asarray(v)
        out[key] = (_leaf_info(key, v), v)
    return meta, out


# --------------------------------------------------------------------------------------
# policy export / load


def export_policy(directory: str, params, normalizer, cfg, spec: Mapping,
                  critics: bool = False, step: int | None = None,
                  run_state: Mapping[str, Any] | None = None) -> str:
    """Write an inference-only export (actor params + normalizer + config/spec JSON).

    ``critics=True`` keeps every parameter (a G1 export grows from 3.9 to 6.6 MB): the
    copy of a training run that :func:`warm_start` continues from when the run's full
    checkpoint (with the optimizer state) is not at hand. ``step``: the train step it
    was taken at, recorded in the JSON. ``run_state``: :func:`run_leaves` of the run's
    state (counters, learning rate, Lagrange multipliers, curriculum: ~50 KB for 4,096
    envs), stored in the blob for ``warm_start(continue_run=True)``; the JSON lists
    their paths under ``run_state``.
    """
    from shc.agents.networks import actor_params

    kept = dict(params) if critics else actor_params(params)
    tree = {"params": kept, "normalizer": normalizer}
    if run_state:
        bad = sorted(k for k in run_state if not _is_run_leaf(k))
        if bad:
            raise ValueError(f"export_policy: run_state keys {bad} are not run leaves "
                             f"({RUN_LEAVES} or .curriculum...)")
        tree["run_state"] = {k: np.asarray(v) for k, v in run_state.items()}
    blob = flax.serialization.to_bytes(parallel.to_host(tree))
    meta = {"format_version": EXPORT_FORMAT_VERSION, "config": config_to_dict(cfg),
            "spec": json.loads(json.dumps(spec)), "normalizer_keys": sorted(normalizer or {}),
            "includes_critics": bool(critics)}
    if step is not None:
        meta["step"] = int(step)
    if run_state:
        meta["run_state"] = sorted(run_state)
    return _write_export(directory, blob, meta)


NEXT_SUFFIX = ".next"  # the new pair's files, staged before they replace the old pair


def _write_export(directory: str, blob: bytes, meta: dict) -> str:
    """Write ``policy.msgpack`` and ``policy.json`` (``meta`` + the blob's CRC32) so that
    the folder always holds one readable export, the old or the new one.

    Both files are first written in full beside the pair (``*.next``), then renamed over
    it, the blob first. A process killed before the first rename leaves the old pair; one
    killed between the two renames leaves the new blob beside the old ``policy.json`` and
    the new one still staged as ``policy.json.next``, which :func:`_read_export` takes
    when its checksum is the blob's (the next write replaces it)."""
    os.makedirs(directory, exist_ok=True)
    meta = dict(meta, crc32=zlib.crc32(blob) & 0xFFFFFFFF)
    replace_together([(os.path.join(directory, POLICY_FILE), blob),
                      (os.path.join(directory, POLICY_META),
                       json.dumps(meta, indent=1).encode())])
    return directory


def replace_together(files) -> None:
    """Write each ``(path, data)`` in full as ``path + NEXT_SUFFIX`` (atomically), then
    rename them over their paths in the given order: a kill leaves every old file, or
    the renamed new ones beside the old rest with the new rest still staged (a reader
    of the pair checks that its files agree)."""
    for path, data in files:
        atomic_write(path + NEXT_SUFFIX, data)
    for path, _ in files:
        os.replace(path + NEXT_SUFFIX, path)


def ship_policy(src: str, dst: str) -> str:
    """Write the actor-only copy of the policy export ``src`` to ``dst`` (``policies/<name>``).

    A training run's export may hold its critics (``export_critics``: the repository's
    resumable copy of the run, 6.6 MB for the G1); what is shipped for inference holds
    the actor and the normalizer only (3.9 MB). The config and spec are kept, the step
    too; ``shipped_from`` records ``src``. Raises :class:`CheckpointError` if ``src`` is
    not a readable export or ``dst`` is ``src``.
    """
    from shc.agents.networks import actor_params

    if not is_export(src):
        raise CheckpointError(f"{src} is not a policy export (no {POLICY_FILE})")
    if os.path.abspath(src) == os.path.abspath(dst):
        raise CheckpointError(f"ship_policy: source and destination are both {src}")
    meta, blob = _read_export(src)
    try:
        state = flax.serialization.msgpack_restore(blob)
    except Exception as e:  # noqa: BLE001
        raise CheckpointError(f"policy export {src} is corrupted: {e}") from e
    state["params"] = actor_params(state["params"])
    state.pop("run_state", None)  # inference needs no training schedule
    meta = dict(meta, format_version=EXPORT_FORMAT_VERSION, includes_critics=False,
                shipped_from=os.fspath(src))
    meta.pop("run_state", None)
    return _write_export(dst, flax.serialization.msgpack_serialize(state), meta)


def _networks_from_meta(meta: Mapping):
    from shc.agents import networks as nets_lib
    from shc.agents import normalizer as norm_lib

    spec = meta["spec"]
    obs_spec = {k: (tuple(s), jnp.dtype(d)) for k, (s, d) in spec["observation_spec"].items()}
    agent = meta["config"].get("agent", {})
    networks = nets_lib.make_networks(obs_spec, spec["action_size"], len(spec["cost_names"]),
                                      agent.get("network", {}))
    norm_keys = meta.get("normalizer_keys")
    if norm_keys is None:
        norm_keys = agent.get("obs_norm_keys", ("proprio", "privileged"))
        if not agent.get("normalize_obs", True):
            norm_keys = ()
        norm_keys = [k for k in norm_keys if k not in ("lidar", "lidar_mask")]
    template = {"params": nets_lib.actor_params(jax.eval_shape(networks.init,
                                                               jax.random.PRNGKey(0))),
                "normalizer": norm_lib.init_normalizer(obs_spec, norm_keys)}
    return networks, template, float(agent.get("obs_clip", 5.0))


def _check_shape(want, got):
    if tuple(want.shape) != tuple(np.shape(got)):
        raise ValueError(f"an array has shape {np.shape(got)}, the config implies {want.shape}")


def _find_checkpoint_dir(path: str) -> str | None:
    for cand in (path, os.path.join(path, "checkpoints")):
        if os.path.isdir(cand) and any(n.isdigit() for n in os.listdir(cand)):
            return cand
    return None


def saved_config(path: str, read_checkpoints: bool = True) -> dict | None:
    """The config a checkpoint holds itself: a policy export's (``policy.json``) or, with
    ``read_checkpoints``, the latest step's of an Orbax checkpoint folder or of a
    workdir's ``checkpoints/`` (opening Orbax's manager is collective: pass False where
    one process of several calls it); None if ``path`` holds neither."""
    path = os.fspath(path)
    if is_export(path):
        meta, _ = _read_export(path)
    elif read_checkpoints and (found := _find_checkpoint_dir(path)) is not None:
        meta = Checkpointer(found, max_to_keep=None, read_only=True).read_meta()
    else:
        return None
    return meta["config"] if isinstance(meta.get("config"), dict) else None


def is_export(path: str) -> bool:
    """Whether ``path`` is a policy export folder (holds ``policy.msgpack``)."""
    return os.path.exists(os.path.join(os.fspath(path), POLICY_FILE))


def _read_export(path: str) -> tuple[dict, bytes]:
    """(meta, msgpack blob) of a policy export, its version and checksum checked."""
    try:
        with open(os.path.join(path, POLICY_META)) as f:
            meta = json.load(f)
        with open(os.path.join(path, POLICY_FILE), "rb") as f:
            blob = f.read()
    except (OSError, ValueError) as e:
        raise CheckpointError(f"policy export {path} is corrupted or unreadable: {e}") from e
    crc = zlib.crc32(blob) & 0xFFFFFFFF
    staged = os.path.join(path, POLICY_META + NEXT_SUFFIX)
    if crc != meta.get("crc32") and os.path.isfile(staged):
        try:  # a write killed between its two renames (_write_export): the new pair
            with open(staged) as f:
                next_meta = json.load(f)
        except (OSError, ValueError):
            next_meta = {}
        if crc == next_meta.get("crc32"):
            meta = next_meta
    if meta.get("format_version") not in EXPORT_READABLE:
        raise CheckpointError(f"policy export {path} has format_version "
                              f"{meta.get('format_version')}, expected one of "
                              f"{EXPORT_READABLE}")
    if crc != meta.get("crc32"):
        raise CheckpointError(f"policy export {path} is corrupted: checksum mismatch")
    return meta, blob


def load_policy(checkpoint_dir: str, step: int | None = None):
    """Load a deterministic policy from an export dir, a checkpoint dir or a workdir.

    Args:
      checkpoint_dir: a folder with ``policy.msgpack`` (see :func:`export_policy`), an
        Orbax checkpoint folder (step sub-folders), or a training workdir holding
        ``checkpoints/`` (the latest step is used unless ``step``).
    Returns:
      ``(policy_fn, params, init_carry)``: ``policy_fn(params, carry, obs) -> (action,
      carry)`` is pure and jittable (mean action, no sampling); ``obs`` is one
      observation dict as in the env's ``observation_spec`` (or batched, with a carry
      of the same leading dims); ``init_carry`` is the unbatched zero carry to pass at
      every episode start.
    """
    from shc.agents.learner import make_policy_fn

    networks, params, obs_clip = load_networks(checkpoint_dir, step)
    return make_policy_fn(networks, obs_clip), params, networks.init_carry(())


def load_networks(checkpoint_dir: str, step: int | None = None):
    """What :func:`load_policy` builds its policy from: ``(networks, params, obs_clip)``,
    the :class:`~shc.agents.networks.Networks` of the checkpoint's own config, its
    ``{"params": actor parameters, "normalizer": ...}`` and the observation clip (for
    probes that apply parts of the network, e.g. ``bench.lidar_sensitivity``)."""
    path = os.fspath(checkpoint_dir)
    if is_export(path):
        meta, blob = _read_export(path)
        networks, template, obs_clip = _networks_from_meta(meta)
        try:
            state = flax.serialization.msgpack_restore(blob)
            state["params"] = {k: v for k, v in state["params"].items()
                               if k in template["params"]}  # version 1 also held critics
            params = flax.serialization.from_state_dict(
                jax.tree.map(lambda s: np.zeros(s.shape, s.dtype), template), state)
            jax.tree.map(_check_shape, template, params)
        except Exception as e:  # noqa: BLE001
            raise CheckpointError(f"policy export {path} does not match its config: {e}") from e
    else:
        ckpt_dir = _find_checkpoint_dir(path)
        if ckpt_dir is None:
            raise CheckpointError(f"{path} holds neither a policy export ({POLICY_FILE}) nor "
                                  "Orbax checkpoints")
        ckpt = Checkpointer(ckpt_dir, max_to_keep=None, read_only=True)
        meta, values = ckpt.restore_arrays(step)
        networks, template, obs_clip = _networks_from_meta(meta)
        by_path = {s["path"]: v for s, v in zip(meta["leaves"], values)}
        leaves, treedef = jax.tree_util.tree_flatten_with_path(template)
        out = []
        for p, leaf in leaves:
            key = jax.tree_util.keystr(p)          # "['params']['actor']..."
            head, rest = key.split("]", 1)
            ts_path = "." + head[2:-1] + rest       # ".params['actor']..."
            if ts_path not in by_path:
                raise CheckpointError(f"checkpoint {ckpt_dir} lacks {ts_path}; it does not "
                                      "match its own config")
            v = by_path[ts_path]
            if tuple(v.shape) != tuple(leaf.shape):
                raise CheckpointError(f"checkpoint {ckpt_dir}: {ts_path} has shape {v.shape}, "
                                      f"its config implies {leaf.shape}")
            out.append(v)
        params = jax.tree_util.tree_unflatten(jax.tree_util.tree_structure(template), out)
    params = jax.tree.map(jnp.asarray, params)
    return networks, params, obs_clip


def main(argv=None) -> int:
    """``python -m shc.agents.checkpoint ship SRC DST``: see :func:`ship_policy`."""
    import argparse

    ap = argparse.ArgumentParser(prog="python -m shc.agents.checkpoint")
    sub = ap.add_subparsers(dest="cmd", required=True)
    sp = sub.add_parser("ship", help="actor-only copy of a policy export (policies/<name>)")
    sp.add_argument("src")
    sp.add_argument("dst")
    args = ap.parse_args(argv)
    out = ship_policy(args.src, args.dst)
    size = sum(os.path.getsize(os.path.join(out, f)) for f in (POLICY_FILE, POLICY_META))
    print(f"wrote {out} ({size / 1e6:.1f} MB, actor + normalizer)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
