"""Export the actor of a shc checkpoint as an ONNX graph (+ a JSON description).

The graph is written node by node with the ``onnx.helper`` API from the Flax
parameters (no tracing, no converter): it computes exactly what
``shc.agents.load_policy``'s ``policy_fn`` computes for one step,

1. observation normalization (folded in as constants): ``clip((x - mean) /
   sqrt(var + 1e-6), -obs_clip, obs_clip)`` for the normalized keys (``proprio``);
2. PointNet encoder: the shared point MLP (``MatMul`` + ``Add`` + activation) on the
   sensor-frame points, masked max-pooling (``Where(mask, h, -inf)`` + ``ReduceMax``;
   a frame with no valid point pools to 0) and masked mean-pooling (``ReduceSum`` /
   ``max(count, 1)``), then the embedding layer;
3. one ``flax.linen.GRUCell`` step written as explicit gate ops::

       r = sigmoid(x W_ir + b_ir + h W_hr)
       z = sigmoid(x W_iz + b_iz + h W_hz)
       n = tanh(x W_in + b_in + r * (h W_hn + b_hn))
       h' = (1 - z) * n + z * h

4. the actor MLP on ``concat(h', flattened proprio history)`` -> the Gaussian mean
   (the deterministic action).

Inputs (float32 unless noted; ``B`` is a dynamic batch dimension, every other
dimension is fixed): ``proprio [B, H, P]``, and with LiDAR ``lidar [B, N, 3]``,
``lidar_mask [B, N]`` (bool) and ``gru_state [B, G]``. Outputs: ``action [B, A]``
and (with LiDAR) ``gru_state_out [B, G]``. The caller feeds zeros as
``gru_state`` at an episode start and ``gru_state_out`` of the previous step
otherwise (the policy has no episode-start input).

The JSON (``<out>.json``, also embedded in the model's ``metadata_props`` under
``shc``) describes the inputs: order, shapes, dtypes, units and frames, the
proprio history layout (rows oldest first, the per-frame fields and their column
slices), the default pose and joint order, the action scale, the control and
physics rates, the LiDAR mount pose and scan pattern / rays per step, and the
sensor model.
"""

from __future__ import annotations

import json
import os
from typing import Mapping

import numpy as np

OPSET = 18
IR_VERSION = 9
EXPORT_FORMAT = "shc-onnx-policy"
EXPORT_VERSION = 1
NORM_EPS = 1e-6  # shc.agents.normalizer.normalize's default


class ExportError(RuntimeError):
    """The checkpoint cannot be exported (missing, unsupported or inconsistent)."""


def _require_onnx():
    try:
        import onnx  # noqa: F401
        from onnx import helper  # noqa: F401
    except ModuleNotFoundError as e:
        raise ModuleNotFoundError(
            "ONNX export needs the 'onnx' package (pip install onnx, or "
            "pip install 'shc[deploy]')") from e
    import onnx
    return onnx


# --------------------------------------------------------------------------------------
# graph builder


class _Graph:
    """A tiny helper around ``onnx.helper``: unique names, constants, one node per op."""

    def __init__(self, onnx):
        self.onnx = onnx
        self.h = onnx.helper
        self.nodes, self.inits = [], []
        self._n = 0

    def _name(self, base: str) -> str:
        self._n += 1
        return f"{base}_{self._n}"

    def const(self, value, name: str, dtype=np.float32) -> str:
        arr = np.asarray(value, dtype=dtype)
        nm = self._name(name)
        self.inits.append(self.onnx.numpy_helper.from_array(arr, nm))
        return nm

    def op(self, op_type: str, inputs, name: str | None = None, out: str | None = None,
           **attrs) -> str:
        out = out or self._name(name or op_type.lower())
        self.nodes.append(self.h.make_node(op_type, list(inputs), [out],
                                           name=self._name("n_" + op_type), **attrs))
        return out

    def dense(self, x: str, p: Mapping, name: str) -> str:
        k = self.const(np.asarray(p["kernel"]), f"{name}_kernel")
        y = self.op("MatMul", [x, k], name=f"{name}_mm")
        if "bias" in p:
            b = self.const(np.asarray(p["bias"]), f"{name}_bias")
            y = self.op("Add", [y, b], name=f"{name}_out")
        return y

    def act(self, x: str, kind: str) -> str:
        if kind == "elu":
            return self.op("Elu", [x], alpha=1.0)
        if kind == "relu":
            return self.op("Relu", [x])
        if kind == "tanh":
            return self.op("Tanh", [x])
        if kind == "silu":
            return self.op("Mul", [x, self.op("Sigmoid", [x])])
        if kind == "gelu":  # flax.linen.gelu default: the tanh approximation
            x3 = self.op("Mul", [x, self.op("Mul", [x, x])])
            inner = self.op("Add", [x, self.op("Mul", [x3, self.const(0.044715, "c")])])
            t = self.op("Tanh", [self.op("Mul", [inner, self.const(np.sqrt(2.0 / np.pi), "c")])])
            cdf = self.op("Mul", [self.op("Add", [t, self.const(1.0, "one")]),
                                  self.const(0.5, "half")])
            return self.op("Mul", [x, cdf])
        raise ExportError(f"activation {kind!r} has no ONNX lowering here "
                          "(supported: elu, relu, tanh, silu, gelu)")


def _np_tree(tree):
    if isinstance(tree, Mapping):
        return {k: _np_tree(v) for k, v in tree.items()}
    return np.asarray(tree, dtype=np.float32)


def build_onnx_model(module, observation_spec: Mapping, params: Mapping, normalizer: Mapping,
                     obs_clip: float, metadata: Mapping | None = None):
    """The ONNX ``ModelProto`` of the actor.

    Args:
      module: the :class:`shc.agents.networks.ActorCritic` (hyper-parameters only).
      observation_spec: name -> (shape, dtype) of the env observations.
      params: network params (``policy_params["params"]``); normalizer: its state.
      obs_clip: the normalizer clip (``agent.obs_clip``).
      metadata: JSON-able description stored in ``metadata_props["shc"]``.
    """
    onnx = _require_onnx()
    from onnx import TensorProto

    p = _np_tree(params)
    norm = _np_tree(normalizer or {})
    g = _Graph(onnx)
    act = str(module.activation)
    H, P = (int(d) for d in observation_spec["proprio"][0])
    A = int(module.action_size)
    inputs = [g.h.make_tensor_value_info("proprio", TensorProto.FLOAT, ["batch", H, P])]

    # 1. normalization of the proprio history (the only normalized key the actor reads).
    x = "proprio"
    if "proprio" in norm:
        mean = norm["proprio"]["mean"]
        std = np.sqrt(norm["proprio"]["var"] + np.float32(NORM_EPS)).astype(np.float32)
        x = g.op("Sub", [x, g.const(mean, "proprio_mean")])
        x = g.op("Div", [x, g.const(std, "proprio_std")])
        if obs_clip and obs_clip > 0:
            x = g.op("Clip", [x, g.const(-obs_clip, "clip_lo"), g.const(obs_clip, "clip_hi")])
    proprio_flat = g.op("Reshape", [x, g.const([-1, H * P], "flat_shape", np.int64)],
                        name="proprio_flat")

    feats = [proprio_flat]
    outputs = [g.h.make_tensor_value_info("action", TensorProto.FLOAT, ["batch", A])]
    if module.has_lidar:
        N = int(observation_spec["lidar"][0][0])
        G = int(module.gru_size)
        inputs += [g.h.make_tensor_value_info("lidar", TensorProto.FLOAT, ["batch", N, 3]),
                   g.h.make_tensor_value_info("lidar_mask", TensorProto.BOOL, ["batch", N]),
                   g.h.make_tensor_value_info("gru_state", TensorProto.FLOAT, ["batch", G])]
        outputs.append(g.h.make_tensor_value_info("gru_state_out", TensorProto.FLOAT,
                                                  ["batch", G]))
        # 2. PointNet encoder with masked pooling.
        enc = p["point_encoder"]["chunks"]["enc"]
        h = "lidar"
        for i in range(len(module.point_hidden)):
            h = g.act(g.dense(h, enc[f"point_{i}"], f"point_{i}"), act)
        axis1 = g.const([1], "axis1", np.int64)
        m = g.op("Unsqueeze", ["lidar_mask", g.const([2], "axis2", np.int64)], name="mask3")
        mf = g.op("Cast", [m], name="mask_f", to=TensorProto.FLOAT)
        count = g.op("ReduceSum", [mf, axis1], name="count", keepdims=0)          # [B, 1]
        valid = g.op("Greater", [count, g.const(0.0, "zero")], name="valid")     # [B, 1]
        hmax = g.op("ReduceMax", [g.op("Where", [m, h, g.const(-np.inf, "neg_inf")]), axis1],
                    name="hmax_raw", keepdims=0)
        hmax = g.op("Where", [valid, hmax, g.const(0.0, "zero")], name="hmax")
        hsum = g.op("ReduceSum", [g.op("Where", [m, h, g.const(0.0, "zero")]), axis1],
                    name="hsum", keepdims=0)
        hmean = g.op("Div", [hsum, g.op("Max", [count, g.const(1.0, "one")])], name="hmean")
        z = g.op("Concat", [hmax, hmean], name="pooled", axis=-1)
        emb = g.act(g.dense(z, enc["embed"], "embed"), act)
        # 3. GRU step (flax.linen.GRUCell).
        c = p["gru"]["cell"]
        hprev = "gru_state"
        r = g.op("Sigmoid", [g.op("Add", [g.dense(emb, c["ir"], "gru_ir"),
                                          g.dense(hprev, c["hr"], "gru_hr")])], name="gru_r")
        zg = g.op("Sigmoid", [g.op("Add", [g.dense(emb, c["iz"], "gru_iz"),
                                           g.dense(hprev, c["hz"], "gru_hz")])], name="gru_z")
        n = g.op("Tanh", [g.op("Add", [g.dense(emb, c["in"], "gru_in"),
                                       g.op("Mul", [r, g.dense(hprev, c["hn"], "gru_hn")])])],
                 name="gru_n")
        one_minus_z = g.op("Sub", [g.const(1.0, "one"), zg])
        hnew = g.op("Add", [g.op("Mul", [one_minus_z, n]), g.op("Mul", [zg, hprev])],
                    out="gru_state_out")
        feats = [hnew] + feats
    # 4. actor MLP -> Gaussian mean.
    y = g.op("Concat", feats, name="actor_in", axis=-1)
    ap = p["actor"]
    for i in range(len(module.actor_hidden)):
        y = g.act(g.dense(y, ap[f"hidden_{i}"], f"actor_hidden_{i}"), act)
    y = g.dense(y, ap["out"], "actor_out")
    g.op("Identity", [y], out="action")

    graph = g.h.make_graph(g.nodes, "shc_actor", inputs, outputs, initializer=g.inits)
    model = g.h.make_model(graph, producer_name="shc.deploy",
                           opset_imports=[g.h.make_opsetid("", OPSET)])
    model.ir_version = IR_VERSION
    if metadata is not None:
        entry = model.metadata_props.add()
        entry.key, entry.value = "shc", json.dumps(metadata)
    onnx.checker.check_model(model)
    return model


# --------------------------------------------------------------------------------------
# checkpoint -> (module, params, meta)


def _read_checkpoint(checkpoint_dir: str, step: int | None):
    """(meta, networks, policy params, obs_clip) of an export / checkpoint / workdir."""
    from shc.agents import checkpoint as ckpt_lib

    path = os.fspath(checkpoint_dir)
    if not os.path.exists(path):
        raise ExportError(f"checkpoint directory {path!r} does not exist")
    if not os.path.isdir(path):
        raise ExportError(f"--checkpoint must be a directory (a policy export, an Orbax "
                          f"checkpoint folder or a training workdir); {path!r} is a file")
    if os.path.exists(os.path.join(path, ckpt_lib.POLICY_FILE)):
        try:  # the meta load_policy reads too (checked, a half-written re-export resolved)
            meta, _ = ckpt_lib._read_export(path)  # noqa: SLF001
        except ckpt_lib.CheckpointError as e:
            raise ExportError(str(e)) from e
        if step is not None and step != meta.get("step"):
            raise ExportError(f"--step {step}: {path} is a policy export of step "
                              f"{meta.get('step')} (it holds that step only; --step selects "
                              "among Orbax checkpoints)")
    else:
        cdir = ckpt_lib._find_checkpoint_dir(path)  # noqa: SLF001
        if cdir is None:
            raise ExportError(f"{path} holds neither a policy export "
                              f"({ckpt_lib.POLICY_FILE}) nor Orbax checkpoints "
                              "(numbered step folders, or checkpoints/ in a workdir)")
        ckpt = ckpt_lib.Checkpointer(cdir, max_to_keep=None)
        meta = dict(ckpt.read_meta(step))
        meta.setdefault("step", ckpt._resolve(step))  # noqa: SLF001
    _, params, _ = ckpt_lib.load_policy(path, step)  # checks CRCs / shapes
    networks, _, obs_clip = ckpt_lib._networks_from_meta(meta)  # noqa: SLF001
    return meta, networks, params, obs_clip


# --------------------------------------------------------------------------------------
# JSON description


def _proprio_layout(P: int, nu: int) -> list[dict]:
    fields = [("joint_pos", nu, "rad", "joint position minus the default pose (q - q_default)"),
              ("joint_vel", nu, "rad/s", "joint velocity"),
              ("joint_acc", nu, "rad/s^2", "(joint_vel - previous joint_vel) / ctrl_dt; 0 in "
               "the first frame of an episode"),
              ("prev_action", nu, "policy units", "the previous action (raw policy output, "
               "before action_scale); 0 in the first frame"),
              ("base_lin_vel", 3, "m/s", "pelvis linear velocity, pelvis (body) frame"),
              ("base_ang_vel", 3, "rad/s", "pelvis angular velocity, pelvis (body) frame"),
              ("gravity", 3, "unit vector", "world -z expressed in the pelvis frame"),
              ("base_height", 1, "m", "pelvis height above the floor"),
              ("command", 3, "m/s, m/s, rad/s", "velocity command (vx, vy, wz), pelvis frame")]
    out, start = [], 0
    for name, n, unit, desc in fields:
        out.append({"name": name, "start": start, "stop": start + n, "unit": unit,
                    "description": desc})
        start += n
    if start != P:
        return []  # not the G1 layout (e.g. the toy env)
    return out


def _robot_description(env_cfg: Mapping) -> dict | None:
    """Default pose, joint order and PD gains from the compiled scene (Menagerie)."""
    try:
        import mujoco

        from shc.envs import obstacles as obs_lib
        from shc.envs import robot
        kinds = {v: k for k, v in obs_lib.KIND_NAMES.items()}
        slots = tuple(kinds[s] for s in env_cfg.get("slots", [])) or obs_lib.DEFAULT_SLOTS
        m, info = robot.compile_scene(strip_meshes=True, contacts="feet", slot_kinds=slots)
    except Exception as e:  # noqa: BLE001 - any failure to compile the scene
        raise ExportError(f"the robot model is unavailable at export time ({type(e).__name__}: "
                          f"{e}); the description needs its default pose, joint order and PD "
                          "gains (set MENAGERIE_ROOT, or export with --no-robot)") from e
    names = [mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_ACTUATOR, i) for i in range(m.nu)]
    return {
        "model": "mujoco_menagerie/unitree_g1 (scene_mjx.xml)",
        "joint_names": [mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_JOINT, int(j))
                        for j in m.actuator_trnid[:, 0]],
        "actuator_names": names,
        "default_pose_keyframe": "knees_bent",
        "default_joint_pos": [float(v) for v in info.default_qpos[7:]],
        "default_base_height": float(info.default_qpos[2]),
        "kp": [float(v) for v in m.actuator_gainprm[:, 0]],
        "kd": [float(-v) for v in m.actuator_biasprm[:, 2]],
        "joint_lower": [float(v) for v in info.joint_lower],
        "joint_upper": [float(v) for v in info.joint_upper],
    }


def describe(meta: Mapping, networks, obs_clip: float, with_robot: bool = True) -> dict:
    """The JSON description of an exported policy (see the module doc)."""
    from shc.envs import commands as cmd_lib
    from shc.envs import robot as robot_lib

    spec = {k: (list(s), str(d)) for k, (s, d) in meta["spec"]["observation_spec"].items()}
    cfg = meta.get("config", {})
    env = dict(cfg.get("env", {}))
    module = networks.module
    H, P = spec["proprio"][0]
    A = int(meta["spec"]["action_size"])
    kind = env.get("kind", "g1")
    inputs = [{"name": "proprio", "shape": ["batch", H, P], "dtype": "float32",
               "description": f"proprioception history: {H} frames, oldest first (row "
                              f"{H - 1} is the current step); raw (un-normalized) values, "
                              "the normalizer is folded into the graph; at an episode "
                              "start every row holds the first frame (as in training), "
                              "not zeros",
               "history_at_episode_start": "the first frame repeated in all rows",
               "history_length": H, "frame_size": P,
               "frame_layout": _proprio_layout(P, A)}]
    outputs = [{"name": "action", "shape": ["batch", A], "dtype": "float32",
                "description": "deterministic action (Gaussian mean); joint targets = "
                               "default_joint_pos + action_scale * action"}]
    d = {"format": EXPORT_FORMAT, "format_version": EXPORT_VERSION, "opset": OPSET,
         "env_kind": kind, "activation": module.activation, "obs_clip": float(obs_clip),
         "normalized_inputs": ["proprio"], "input_order": [], "inputs": inputs,
         "outputs": outputs, "action_size": A, "step": meta.get("step")}
    if module.has_lidar:
        N = spec["lidar"][0][0]
        G = int(module.gru_size)
        inputs += [
            {"name": "lidar", "shape": ["batch", N, 3], "dtype": "float32", "unit": "m",
             "frame": "LiDAR sensor frame: the 'lidar' site on torso_link at mount_pos / "
                      "mount_rpy (the G1's Mid-360 is mounted upside down); beams at "
                      "(azimuth, elevation) of the pattern are (cos e cos a, cos e sin a, "
                      "sin e) in this frame",
             "description": "one policy step of the scan pattern: points at the measured "
                            "range along each nominal beam direction; invalid rows are 0"},
            {"name": "lidar_mask", "shape": ["batch", N], "dtype": "bool",
             "description": "True where the ray returned a valid point"},
            {"name": "gru_state", "shape": ["batch", G], "dtype": "float32",
             "description": "GRU hidden state: zeros at an episode start, else the previous "
                            "step's gru_state_out"}]
        outputs.append({"name": "gru_state_out", "shape": ["batch", G], "dtype": "float32",
                        "description": "GRU hidden state after this step"})
        d["gru_size"] = G
        from shc.lidar import sensor
        lcfg = sensor.default_config().to_dict()
        lcfg.update({k: v for k, v in dict(env.get("lidar", {})).items() if k != "enabled"})
        obs_pts = int(lcfg.get("obs_points", 0) or 0)
        if obs_pts:
            if obs_pts != int(N):
                raise ValueError(f"env.lidar.obs_points={obs_pts} but the policy's lidar input "
                                 f"has {N} points")
        elif int(lcfg["n_rays"]) != int(N):
            lcfg["n_rays_config"] = lcfg["n_rays"]
            lcfg["n_rays"] = int(N)
        d["lidar"] = {
            "site": robot_lib.LIDAR_SITE, "parent_body": "torso_link",
            "mount_pos": list(robot_lib.LIDAR_MOUNT_POS),
            "mount_rpy": [float(v) for v in robot_lib.LIDAR_MOUNT_RPY],
            "mount_quat_wxyz": [float(v) for v in robot_lib.rpy_to_quat(*robot_lib.LIDAR_MOUNT_RPY)],
            "pattern": lcfg["pattern"], "n_rays": int(lcfg["n_rays"]), "obs_points": int(N),
            "grouping": ("each step casts n_rays rays; the policy input keeps, of every "
                         "n_rays / obs_points consecutive rays, the valid return of least "
                         "range (a group without one: zero point, mask False)"),
            "window": "step k fires rows (k * n_rays) mod T ... of the pattern table "
                      "(T = 800000 for mid360; mujoco_lidar/scan_mode/mid360.npy: azimuth, "
                      "elevation in radians); k = 0 at the episode start (as evaluation "
                      "runs; training starts each episode at a random multiple of n_rays, "
                      "EnvParams.lidar_random_phase)",
            "returns": "ground plane and obstacles (the robot is self-filtered)"
                       + ("; robot links except the torso occlude" if lcfg.get("self_occlusion")
                          else ""),
            "sensor": lcfg}
    d["input_order"] = [i["name"] for i in inputs]
    if kind == "g1":
        ctrl_dt = float(env.get("ctrl_dt", 0.02))
        d.update({
            "control": {"ctrl_dt": ctrl_dt, "rate_hz": 1.0 / ctrl_dt,
                        "sim_dt": float(env.get("sim_dt", 0.004)),
                        "action_scale": float(env.get("action_scale", 0.5)),
                        "target": "ctrl = default_joint_pos + action_scale * action (position "
                                  "actuators, joint order = robot.actuator_names)"},
            "task": {"goal_radius": float(env.get("goal_radius", 0.5)),
                     "min_base_height": float(env.get("min_base_height", 0.45)),
                     "min_up": float(env.get("min_up", 0.5)),
                     "axis_z": [float(v) for v in env.get("axis_z", (0.0, 1.3))],
                     "slots": list(env.get("slots", [])),
                     "command": "shc.envs.commands.goal_command (walk to the goal at "
                                "goal_speed, the body-frame velocity scaled along its "
                                "direction into command_bounds; saturated proportional yaw)",
                     "command_bounds": {"lin_x": list(cmd_lib.GOAL_LIN_X),
                                        "lin_y": list(cmd_lib.GOAL_LIN_Y)}}})
        if with_robot:
            d["robot"] = _robot_description(env)
    return d


# --------------------------------------------------------------------------------------
# entry point


def export_onnx(checkpoint_dir: str, out_path: str, step: int | None = None,
                with_robot: bool = True) -> tuple[str, str]:
    """Write ``out_path`` (ONNX) and ``out_path + '.json'``; returns both paths."""
    from shc.agents import checkpoint as ckpt_lib
    from shc.deploy import meta_path

    meta, networks, params, obs_clip = _read_checkpoint(checkpoint_dir, step)
    desc = describe(meta, networks, obs_clip, with_robot=with_robot)
    model = build_onnx_model(networks.module, networks.observation_spec, params["params"],
                             params.get("normalizer", {}), obs_clip, metadata=desc)
    out_path = os.fspath(out_path)
    parent = os.path.dirname(os.path.abspath(out_path))
    os.makedirs(parent, exist_ok=True)
    # Both files are written in full before either replaces its old self; the model
    # carries the description too, and OnnxPolicy refuses a pair that disagrees, so a
    # kill between the two renames cannot go unnoticed.
    jpath = meta_path(out_path)
    ckpt_lib.replace_together([(out_path, model.SerializeToString()),
                               (jpath, json.dumps(desc, indent=1).encode())])
    return out_path, jpath


def verify(checkpoint_dir: str, onnx_path: str, steps: int = 20, seed: int = 0,
           step: int | None = None, as_trained: bool = False) -> float:
    """Max |ONNX - JAX| over a random episode of ``steps`` inputs (GRU state carried).

    The graph computes in float32, so the reference is the checkpoint's network with its
    point encoder in float32 (``agent.network.encoder_dtype``; a policy trained with a
    bfloat16 encoder gets the same parameters in float32). ``as_trained=True`` compares
    with the network exactly as configured instead: for a bfloat16 encoder that is the
    rounding the training ran with, not an export error."""
    import copy

    import jax

    from shc.agents import checkpoint as ckpt_lib
    from shc.agents.learner import make_policy_fn
    from shc.deploy.policy import OnnxPolicy

    meta, networks, params, obs_clip = _read_checkpoint(checkpoint_dir, step)
    if not as_trained:
        meta = copy.deepcopy(meta)
        net = meta["config"].setdefault("agent", {}).setdefault("network", {})
        net["encoder_dtype"] = "float32"
        networks, _, obs_clip = ckpt_lib._networks_from_meta(meta)  # noqa: SLF001
    policy_fn, carry = make_policy_fn(networks, obs_clip), networks.init_carry(())
    pol = OnnxPolicy(onnx_path)
    fn = jax.jit(policy_fn)
    rng = np.random.default_rng(seed)
    err = 0.0
    for t in range(steps):
        obs = random_obs(pol.observation_shapes, rng, t)
        full = dict(obs)  # the critic-only inputs (privileged) do not change the action
        for k, (shape, dtype) in networks.observation_spec.items():
            full.setdefault(k, np.zeros(shape, dtype))
        a_j, carry = fn(params, carry, full)
        a_o = pol(obs)
        err = max(err, float(np.max(np.abs(np.asarray(a_j) - a_o))))
        if "gru" in carry:
            err = max(err, float(np.max(np.abs(np.asarray(carry["gru"]) - pol.state[0]))))
    return err


def encoder_dtype(checkpoint_dir: str, step: int | None = None) -> str:
    """The dtype the checkpoint's point encoder was trained with (float32 | bfloat16)."""
    meta, _, _, _ = _read_checkpoint(checkpoint_dir, step)
    net = meta.get("config", {}).get("agent", {}).get("network", {})
    return str(net.get("encoder_dtype", "float32"))


def random_obs(shapes: Mapping[str, tuple], rng: np.random.Generator, t: int = 0) -> dict:
    """Random unbatched observations of the given shapes (a masked-out subset of points;
    every 7th frame has no valid point at all)."""
    obs = {"proprio": rng.normal(size=shapes["proprio"]).astype(np.float32)}
    if "lidar" in shapes:
        n = shapes["lidar"][0]
        pts = rng.uniform(-5.0, 5.0, size=(n, 3)).astype(np.float32)
        mask = rng.uniform(size=n) < 0.6
        if t % 7 == 6:
            mask[:] = False
        pts[~mask] = 0.0
        obs["lidar"], obs["lidar_mask"] = pts, mask
    return obs


def main(argv=None) -> int:
    import argparse
    import sys

    ap = argparse.ArgumentParser(prog="python -m shc.export", description=__doc__.split("\n")[0])
    ap.add_argument("--checkpoint", required=True,
                    help="policy export dir (policy.msgpack), Orbax checkpoint dir or workdir")
    ap.add_argument("--out", required=True, help="output .onnx path (JSON written beside it)")
    ap.add_argument("--step", type=int, default=None, help="checkpoint step (default latest)")
    ap.add_argument("--no-verify", action="store_true",
                    help="skip the JAX-vs-ONNX check on random inputs")
    ap.add_argument("--tolerance", type=float, default=1e-5)
    ap.add_argument("--no-robot", action="store_true",
                    help="leave the robot description (default pose, joint order, PD gains "
                         "from the Menagerie model) out of the JSON")
    args = ap.parse_args(argv)
    from shc.agents.checkpoint import CheckpointError
    try:
        onnx_path, json_path = export_onnx(args.checkpoint, args.out, args.step,
                                           with_robot=not args.no_robot)
    except (ExportError, CheckpointError, ModuleNotFoundError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    print(f"wrote {onnx_path}\nwrote {json_path}")
    if not args.no_verify:
        err = verify(args.checkpoint, onnx_path, step=args.step)
        ok = err <= args.tolerance
        dt = encoder_dtype(args.checkpoint, args.step)
        print(f"verify: max |onnx - jax| over 20 random steps = {err:.3g} "
              f"({'ok' if ok else 'FAILED'}, tolerance {args.tolerance:g}"
              + (f"; the JAX reference runs the {dt}-trained point encoder in float32, as "
                 "the graph does)" if dt != "float32" else ")"))
        if dt != "float32":
            err_t = verify(args.checkpoint, onnx_path, step=args.step, as_trained=True)
            print(f"  against the policy as trained ({dt} point encoder): {err_t:.3g} "
                  f"(its rounding; not checked)")
        if not ok:
            return 1
    return 0


if __name__ == "__main__":  # python -m shc.export is the documented entry point
    raise SystemExit(main())
