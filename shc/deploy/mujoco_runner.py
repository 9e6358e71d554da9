"""Sim2sim: an exported ONNX policy walking an evaluation scenario in C MuJoCo.

    python -m shc.deploy.mujoco_runner --policy policy.onnx --scenario suspended \
        [--seed 0] [--trial 0] [--seconds 20] [--goal-speed 0.8] [--no-lidar-noise] \
        [--viewer] [--video out.mp4] [--json result.json] [--keep-going]
    python -m shc.deploy.mujoco_runner --policy policy.onnx --scenario flat \
        --command 0.5,0,0 [--seconds 10]      # the gait check under one fixed command

A plain Python / NumPy 50 Hz loop on ``mujoco.MjData`` (no JAX environment):

* Scene: the Menagerie ``unitree_g1`` model WITH its visual meshes and all 49 contact
  pairs of the shipped scene, plus the scenario's obstacles as mocap bodies whose geoms
  (sized to the layout) collide with the robot's collision geoms (robot geoms get
  ``conaffinity`` bit 1, obstacle geoms ``contype`` bit 1, so obstacles touch the robot
  but neither the floor nor each other and robot self-contacts stay the shipped pairs).
  The MuJoCo default solver iterations (100 / 50) replace the MJX training settings
  (3 / 5); the timestep is the policy's ``sim_dt``.
* Layout: ``shc.envs.scenarios.make_layout`` for trial key ``trial_keys(name, seed)[trial]``
  (the layout of ``shc.evaluate``'s trial ``--trial``, default 0), converted to NumPy once.
  People and other moving obstacles advance at constant velocity each control step (mocap
  poses). ``--scenario flat --command VX,VY,WZ`` is the gait check instead: the
  obstacle-free joystick layout (``scenarios.joystick_layout``, as ``bench.command_grid``
  uses for trial ``--trial``) under one fixed command, ended only by a fall or a
  divergence; its metrics are those of the MJX gait check (``gait``: fall, time walked,
  tracking errors after the first second, velocities reached).
* Observations: the proprio history exactly as ``shc.envs.nav`` builds it (no
  observation noise: evaluation settings), the LiDAR from ``mj_multiRay`` over the
  Mid-360 rolling window with the sensor model in NumPy (:mod:`shc.deploy.lidar_np`;
  noise as in the policy's config unless ``--no-lidar-noise``), commands from the goal
  rule (``goal_command`` re-implemented in NumPy) at ``--goal-speed``.
* Action: ``ctrl = default pose + action_scale * action``, held for ``ctrl_dt / sim_dt``
  physics steps.
* Episode end (as in the env): a robot-obstacle contact (any penetrating contact between a
  robot geom and an obstacle geom), a fall (pelvis below ``min_base_height`` or tilted
  beyond ``min_up``), a physics divergence, the goal (within ``goal_radius``) or the time
  limit. ``--keep-going`` steps on to the time limit (the metrics still stop at the end).
* Metrics: :func:`shc.metrics.trial_metrics` on the recorded NumPy trajectory (``D_obs``
  from the robot's vertical axis, re-implemented in NumPy from :mod:`shc.envs.geometry`).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import sys
import time


import mujoco
import numpy as np

from shc.deploy import lidar_np
from shc.deploy.policy import OnnxPolicy

OBSTACLE_BIT = 2
FLAT = "flat"  # obstacle-free ground under a fixed --command (the gait check's layout)
SETTLE_S = 1.0  # as shc.evaluate.JOYSTICK_SETTLE_S: the first second is left out of tracking
FAR = 1.0e3
DEFAULT_GOAL_SPEED = 0.8  # m/s, as shc.evaluate
BOX, CAPSULE, CYLINDER, SPHERE = 0, 1, 2, 3  # shc.envs.obstacles kinds
# The warnings C MuJoCo raises (and then resets the state) on a NaN / huge state.
_BAD_STATE_WARNINGS = tuple(int(w) for w in (
    mujoco.mjtWarning.mjWARN_BADQPOS, mujoco.mjtWarning.mjWARN_BADQVEL,
    mujoco.mjtWarning.mjWARN_BADQACC))


# ----------------------------------------------------------------------------- numpy task
def goal_command(pos_xy, yaw, goal_xy, speed, lin_x, lin_y, yaw_gain=1.5, max_yaw_rate=1.0,
                 slow_radius=1.0) -> np.ndarray:
    """NumPy twin of :func:`shc.envs.commands.goal_command` -> (vx, vy, wz) body frame;
    ``lin_x`` / ``lin_y`` (lo, hi): the bounds the velocity is scaled into along its
    direction (the export's ``task.command_bounds``)."""
    d = np.asarray(goal_xy, np.float64) - np.asarray(pos_xy, np.float64)
    dist = float(np.hypot(d[0], d[1]))
    c, s = np.cos(yaw), np.sin(yaw)
    db = np.array([c * d[0] + s * d[1], -s * d[0] + c * d[1]])
    v = speed * min(1.0, dist / slow_radius)
    vb = db / max(dist, 1e-6) * v
    scale = 1.0
    for vi, (lo, hi) in zip(vb, (lin_x, lin_y)):
        bound = hi if vi > 0 else -lo
        scale = min(scale, 1.0, bound / max(abs(vi), 1e-9))
    vb = vb * scale
    wz = np.clip(yaw_gain * np.arctan2(db[1], db[0]), -max_yaw_rate, max_yaw_rate)
    return np.array([vb[0], vb[1], wz])


def axis_distance(p_xy, z0, z1, obst: dict) -> np.ndarray:
    """NumPy twin of ``shc.envs.geometry.segment_distance`` (distances only) [K]."""
    k, s, pos, yaw = obst["kind"], obst["size"], obst["pos"], obst["yaw"]
    is_box, is_cap, is_cyl, is_sph = k == BOX, k == CAPSULE, k == CYLINDER, k == SPHERE
    rect = np.where(is_box[:, None], s[:, :2], 0.0)
    r_disc = np.where(is_cyl, s[:, 0], 0.0)
    hz = np.where(is_box, s[:, 2], np.where(is_cap | is_cyl, s[:, 1], 0.0))
    r_round = np.where(is_cap | is_sph, s[:, 0], 0.0)
    c, sn = np.cos(yaw), np.sin(yaw)
    d = np.asarray(p_xy)[None, :] - pos[:, :2]
    q = np.stack([c * d[:, 0] + sn * d[:, 1], -sn * d[:, 0] + c * d[:, 1]], -1)
    exy = np.linalg.norm(q - np.clip(q, -rect, rect), axis=-1)
    e = np.maximum(exy - r_disc, 0.0)
    gap_up = z0 - (pos[:, 2] + hz)
    gap_dn = (pos[:, 2] - hz) - z1
    dz = np.where(gap_up > 0, gap_up, np.where(gap_dn > 0, -gap_dn, 0.0))
    dist = np.sqrt(e ** 2 + dz ** 2) - r_round
    return np.where(obst["active"], dist, FAR)


def _quat_to_mat(q) -> np.ndarray:
    m = np.zeros(9)
    mujoco.mju_quat2Mat(m, np.asarray(q, np.float64))
    return m.reshape(3, 3)


def _yaw(q) -> float:
    w, x, y, z = q
    return float(np.arctan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z)))


# ----------------------------------------------------------------------------- scene
@dataclasses.dataclass
class Scene:
    model: mujoco.MjModel
    obstacle_geoms: np.ndarray
    obstacle_mocap: np.ndarray
    robot_geoms: np.ndarray
    floor_geom: int
    lidar_site: int
    torso_body: int
    pelvis_body: int
    default_qpos: np.ndarray


def build_scene(slot_kinds, obstacles: dict | None = None, sim_dt: float = 0.004,
                iterations: int = 100, ls_iterations: int = 50) -> Scene:
    """The full G1 scene (meshes, Menagerie contacts) with colliding obstacle slots.

    ``obstacles`` (NumPy layout fields ``size``, ``active``): active slots get their
    layout size (the spec is rebuilt, so MuJoCo's bounding volumes are right).
    """
    from shc.envs import robot

    spec = robot.build_spec(strip_meshes=False, contacts="menagerie",
                            slot_kinds=tuple(slot_kinds), timestep=sim_dt,
                            iterations=iterations, ls_iterations=ls_iterations)
    for i in range(len(slot_kinds)):
        g = spec.geom(f"obstacle_{i}_geom")
        if obstacles is not None and bool(obstacles["active"][i]):
            g.size = [float(v) for v in obstacles["size"][i]]
        g.contype, g.conaffinity = OBSTACLE_BIT, 0
        g.margin = 0.0
    # Robot collision geoms (groups 3 / 4, primitives) also collide with obstacles. Done on
    # the spec so that the compiled per-body contype / conaffinity masks include the bit.
    for g in spec.geoms:
        if g.group in (3, 4) and g.type != mujoco.mjtGeom.mjGEOM_MESH:
            g.conaffinity = int(g.conaffinity) | OBSTACLE_BIT
    m = spec.compile()
    name2id = lambda t, n: mujoco.mj_name2id(m, t, n)  # noqa: E731
    obst = np.array([name2id(mujoco.mjtObj.mjOBJ_GEOM, f"obstacle_{i}_geom")
                     for i in range(len(slot_kinds))], np.int32)
    bodies = np.array([name2id(mujoco.mjtObj.mjOBJ_BODY, f"obstacle_{i}")
                       for i in range(len(slot_kinds))], np.int32)
    robot_geoms = np.array([g for g in range(m.ngeom) if m.geom_bodyid[g] != 0
                            and g not in set(obst.tolist())
                            and m.geom_type[g] != mujoco.mjtGeom.mjGEOM_MESH
                            and m.geom_group[g] in (3, 4)], np.int32)
    if not np.all(m.geom_conaffinity[robot_geoms] & OBSTACLE_BIT):
        raise RuntimeError("internal: robot collision geoms lack the obstacle contact bit")
    return Scene(model=m, obstacle_geoms=obst, obstacle_mocap=m.body_mocapid[bodies].copy(),
                 robot_geoms=robot_geoms, floor_geom=name2id(mujoco.mjtObj.mjOBJ_GEOM, "floor"),
                 lidar_site=name2id(mujoco.mjtObj.mjOBJ_SITE, robot.LIDAR_SITE),
                 torso_body=name2id(mujoco.mjtObj.mjOBJ_BODY, "torso_link"),
                 pelvis_body=name2id(mujoco.mjtObj.mjOBJ_BODY, "pelvis"),
                 default_qpos=np.array(m.key("knees_bent").qpos))


def scenario_layout(name: str, seed: int, slot_kinds, trial: int = 0) -> dict:
    """The layout of trial ``trial`` for ``seed`` as NumPy arrays (JAX used once here):
    an evaluation scenario's (``shc.evaluate``'s trial), or for :data:`FLAT` the gait
    check's obstacle-free joystick layout (``shc.evaluate --joystick``, ``bench.command_grid``:
    the origin, that trial's random heading)."""
    import jax

    from shc.envs import scenarios as scen

    if name not in scen.SCENARIOS and name != FLAT:
        raise ValueError(f"unknown scenario {name!r}; known scenarios: "
                         f"{', '.join(scen.SCENARIOS)}, {FLAT} (obstacle-free, --command)")
    if trial < 0:
        raise ValueError(f"trial must be >= 0, got {trial}")
    if name == FLAT:
        key = scen.joystick_keys(seed, trial + 1)[trial]
        lay = jax.tree.map(np.asarray, scen.joystick_layout(key, tuple(slot_kinds)))
        limit = float(scen.JOYSTICK_TIME_S)
    else:
        key = scen.trial_keys(name, seed, trial + 1)[trial]
        lay = jax.tree.map(np.asarray, scen.make_layout(name, key, tuple(slot_kinds)))
        limit = float(scen.TIME_LIMIT_S[name])
    o = lay.obstacles
    return {"obstacles": {f: np.array(getattr(o, f)) for f in
                          ("kind", "pos", "yaw", "size", "vel", "active", "human")},
            "start": np.array(lay.start, np.float64), "goal": np.array(lay.goal, np.float64),
            "joystick": bool(lay.joystick), "time_limit_s": limit}


# ----------------------------------------------------------------------------- runner
class MujocoRunner:
    """One sim2sim episode: ``reset()``, then ``step()`` at the control rate, or ``run()``."""

    def __init__(self, policy: str | OnnxPolicy, scenario: str, seed: int = 0,
                 goal_speed: float = DEFAULT_GOAL_SPEED, lidar_noise: bool = True,
                 iterations: int = 100, ls_iterations: int = 50, command=None,
                 trial: int = 0):
        from shc.envs import obstacles as obs_lib

        if scenario == FLAT and command is None:
            raise ValueError(f"scenario {FLAT!r} needs a fixed command (--command VX,VY,WZ)")
        if scenario != FLAT and command is not None:
            raise ValueError(f"--command drives the obstacle-free {FLAT!r} scenario only; "
                             "the evaluation scenarios command the walk to their goal")
        if command is not None:  # (3,): fixed; (T, 3): row t from control step t on
            command = np.asarray(command, np.float64)
            if (command.ndim not in (1, 2) or command.shape[-1] != 3 or command.size == 0
                    or not np.all(np.isfinite(command))):
                raise ValueError(f"command must be 3 finite numbers (vx, vy m/s body frame, "
                                 f"yaw rate rad/s), or a [T, 3] schedule of them; got shape "
                                 f"{command.shape}")
            command = command.reshape(-1, 3)
        self.fixed_command = command

        self.policy = policy if isinstance(policy, OnnxPolicy) else OnnxPolicy(policy)
        meta = self.policy.meta
        if meta.get("env_kind", "g1") != "g1" or "control" not in meta:
            raise ValueError(f"{self.policy.path} is a {meta.get('env_kind')!r} policy; the "
                             "MuJoCo runner drives G1 policies only")
        ctl, task = meta["control"], meta["task"]
        self.ctrl_dt, self.sim_dt = float(ctl["ctrl_dt"]), float(ctl["sim_dt"])
        self.n_sub = int(round(self.ctrl_dt / self.sim_dt))
        self.action_scale = float(ctl["action_scale"])
        self.goal_radius = float(task["goal_radius"])
        self.min_height, self.min_up = float(task["min_base_height"]), float(task["min_up"])
        self.axis_z = tuple(float(v) for v in task["axis_z"])
        if "command_bounds" not in task:
            raise ValueError(f"{self.policy.path}'s metadata has no task.command_bounds (an "
                             "export older than the bounded goal rule of 2026-12-18); export "
                             "it again: python -m shc.export --checkpoint DIR --out "
                             "policy.onnx")
        self.cmd_bounds = tuple(tuple(float(b) for b in task["command_bounds"][k])
                                for k in ("lin_x", "lin_y"))
        kinds = {v: k for k, v in obs_lib.KIND_NAMES.items()}
        try:
            self.slot_kinds = tuple(kinds[s] for s in task.get("slots", [])) or obs_lib.DEFAULT_SLOTS
        except KeyError as e:
            raise ValueError(f"policy metadata names an unknown obstacle kind {e}") from None
        self.scenario, self.seed, self.goal_speed = scenario, int(seed), float(goal_speed)
        self.trial = int(trial)
        self.layout = scenario_layout(scenario, seed, self.slot_kinds, self.trial)
        self.scene = build_scene(self.slot_kinds, self.layout["obstacles"], self.sim_dt,
                                 iterations, ls_iterations)
        m = self.model = self.scene.model
        self.data = mujoco.MjData(m)
        self.nu = m.nu
        self.default_act = self.scene.default_qpos[7:].copy()
        H, P = self.policy.observation_shapes["proprio"]
        if P != 4 * self.nu + 13 or self.policy.action_size != self.nu:
            raise ValueError(f"policy proprio frame has {P} features / {self.policy.action_size} "
                             f"actions; the G1 scene has {self.nu} actuators "
                             f"(expects {4 * self.nu + 13} / {self.nu})")
        self.history_length = H
        robot_meta = meta.get("robot") or {}
        if "default_joint_pos" in robot_meta and not np.allclose(
                robot_meta["default_joint_pos"], self.default_act, atol=1e-6):
            print("warning: the policy's default pose differs from this model's knees_bent "
                  "keyframe; using the model's", file=sys.stderr)
        # LiDAR.
        self.has_lidar = "lidar" in self.policy.observation_shapes
        self.lidar_noise = False
        if self.has_lidar:
            lm = meta["lidar"]
            self.obs_points = int(self.policy.observation_shapes["lidar"][0])
            n = int(lm["sensor"].get("n_rays", self.obs_points))
            self.pattern = lidar_np.ScanPattern.from_config(lm["sensor"], n)
            self.sensor = lidar_np.SensorModel.from_config(lm["sensor"])
            if not lidar_noise:
                self.sensor = self.sensor.noise_free()
            self.lidar_noise = bool(lidar_noise)
            s = self.scene
            occl = bool(lm["sensor"].get("self_occlusion", False))
            self.lidar = lidar_np.MjLidar(
                m, s.lidar_site, np.concatenate([[s.floor_geom], s.obstacle_geoms]),
                groups=(0, 1, 3, 4) if occl else (0, 1),
                exclude_body=s.torso_body if occl else -1)
        self._is_obst = np.zeros(m.ngeom, bool)
        self._is_obst[self.scene.obstacle_geoms] = True
        self._is_robot = np.zeros(m.ngeom, bool)
        self._is_robot[self.scene.robot_geoms] = True
        self.reset()

    # -- episode ------------------------------------------------------------------
    def reset(self) -> dict:
        m, d, lay = self.model, self.data, self.layout
        mujoco.mj_resetData(m, d)
        qpos = self.scene.default_qpos.copy()
        x, y, yaw = lay["start"]
        qpos[:2] = (x, y)
        qpos[3:7] = (np.cos(yaw / 2), 0.0, 0.0, np.sin(yaw / 2))
        d.qpos[:] = qpos
        d.ctrl[:] = self.default_act
        self.obst = {k: v.copy() for k, v in lay["obstacles"].items()}
        self._set_mocap()
        mujoco.mj_forward(m, d)
        self.rng = np.random.default_rng(self.seed)
        self.t = 0
        self.lidar_index = 0
        self.mount = None
        if self.has_lidar and self.lidar_noise:
            self.mount = lidar_np.sample_mount(self.sensor, self.rng)
        self.prev_qvel = np.zeros(self.nu)
        self.last_action = np.zeros(self.nu)
        self.command = self._command(qpos[:2], yaw)
        self.history = None
        self.policy.reset()
        self.obs = self._observe(np.zeros(self.nu), first=True)
        self.done = False
        self.record = {k: [] for k in ("d_obs", "xy", "vel", "alive", "reached", "collision",
                                       "fall", "diverged", "cmd", "lin_vel", "yaw_rate")}
        return self.obs

    def _command(self, pos_xy, yaw) -> np.ndarray:
        """The command in the observation of control step ``self.t``."""
        if self.fixed_command is not None:  # a schedule's last row holds after its end
            return self.fixed_command[min(self.t, len(self.fixed_command) - 1)].copy()
        return goal_command(pos_xy, yaw, self.layout["goal"], self.goal_speed, *self.cmd_bounds)

    def _set_mocap(self):
        o, s = self.obst, self.scene
        park = np.array([100.0, 100.0, -50.0])
        pos = np.where(o["active"][:, None], o["pos"], park)
        yaw = o["yaw"]
        quat = np.stack([np.cos(yaw / 2), 0 * yaw, 0 * yaw, np.sin(yaw / 2)], -1)
        self.data.mocap_pos[s.obstacle_mocap] = pos
        self.data.mocap_quat[s.obstacle_mocap] = quat

    def _observe(self, action, first=False) -> dict:
        d = self.data
        qpos, qvel = d.qpos.copy(), d.qvel.copy()
        rot = _quat_to_mat(qpos[3:7])
        jv = qvel[6:]
        jacc = np.zeros(self.nu) if first else (jv - self.prev_qvel) / self.ctrl_dt
        frame = np.concatenate([qpos[7:] - self.default_act, jv, jacc, action,
                                rot.T @ qvel[:3], qvel[3:6], rot.T @ np.array([0.0, 0, -1]),
                                [qpos[2]], self.command]).astype(np.float32)
        if first:
            self.history = np.repeat(frame[None], self.history_length, 0)
        else:
            self.history = np.concatenate([self.history[1:], frame[None]], 0)
        self.prev_qvel = jv
        obs = {"proprio": self.history.copy()}
        if self.has_lidar:
            dirs = self.pattern.directions(self.lidar_index)
            rng = self.rng if self.lidar_noise else None
            pts, mask = self.lidar.scan(d, dirs, self.sensor, rng=rng, mount=self.mount)
            pts, mask = lidar_np.nearest_per_group(pts, mask, self.obs_points)
            self.lidar_index = self.pattern.advance(self.lidar_index)
            obs["lidar"], obs["lidar_mask"] = pts, mask
        return obs

    def _obstacle_contact(self) -> bool:
        d = self.data
        n = d.ncon
        if n == 0:
            return False
        g = d.contact.geom[:n]
        pen = d.contact.dist[:n] <= 0.0
        hit = ((self._is_obst[g[:, 0]] & self._is_robot[g[:, 1]])
               | (self._is_obst[g[:, 1]] & self._is_robot[g[:, 0]]))
        return bool(np.any(hit & pen))

    def step(self) -> dict:
        """One control step (policy, obstacles, physics, observation, events)."""
        m, d = self.model, self.data
        action = np.asarray(self.policy(self.obs), np.float64)
        cmd = self.command.copy()  # the one in the observation the action came from
        alive = not self.done
        o = self.obst
        o["pos"] = o["pos"] + np.where(o["active"][:, None], o["vel"] * self.ctrl_dt, 0.0)
        self._set_mocap()
        d.ctrl[:] = self.default_act + self.action_scale * action
        collision, blown_up = False, False
        for _ in range(self.n_sub):
            before = [d.warning[w].number for w in _BAD_STATE_WARNINGS]
            mujoco.mj_step(m, d)
            # C MuJoCo resets the state to the model's zero pose when it finds a NaN /
            # huge value, so the state after the step is finite again: its warning
            # counters are what tell of the blow-up.
            if any(d.warning[w].number > b for w, b in zip(_BAD_STATE_WARNINGS, before)):
                blown_up = True
                break
            collision |= self._obstacle_contact()
        finite = bool(not blown_up and np.all(np.isfinite(d.qpos))
                      and np.all(np.isfinite(d.qvel)) and np.max(np.abs(d.qvel)) < 1e3)
        if finite:
            # Poses and contacts of the new state: sensor / site poses for the
            # observation, and the contacts after the last substep (mj_step's contacts
            # are those of the state before its integration; the env checks the state
            # it ends in).
            mujoco.mj_fwdPosition(m, d)
            collision |= self._obstacle_contact()
        self.t += 1
        qpos = d.qpos
        pos_xy = qpos[:2].copy()
        if finite:  # as the env: the new observation carries the command for the next action
            self.command = self._command(pos_xy, _yaw(qpos[3:7]))
        obs = self._observe(action.astype(np.float32)) if finite else self.obs
        rot = _quat_to_mat(qpos[3:7]) if finite else np.eye(3)
        up = rot[2, 2]
        fall = finite and (qpos[2] < self.min_height or up < self.min_up)
        reached = (not self.layout["joystick"]) and \
            float(np.linalg.norm(pos_xy - self.layout["goal"])) < self.goal_radius
        d_obs = float(np.min(axis_distance(pos_xy, self.axis_z[0], self.axis_z[1], o)))
        terminated = collision or fall or not finite
        rec = {"d_obs": min(d_obs, 10.0), "xy": pos_xy, "vel": d.qvel[:3].copy(),
               "alive": alive, "reached": alive and reached and not terminated,
               "collision": alive and collision, "fall": alive and fall,
               "diverged": alive and not finite, "cmd": cmd,
               # body-frame base velocity and yaw rate after the step (as the gait check)
               "lin_vel": (rot.T @ d.qvel[:3])[:2].copy() if finite else np.zeros(2),
               "yaw_rate": float(d.qvel[5]) if finite else 0.0}
        for k, v in rec.items():
            self.record[k].append(v)
        if terminated or reached:
            self.done = True
        self.obs = obs
        self.last_action = action
        return {"action": action, "obs": obs, "done": self.done, **rec}

    def trajectory(self):
        from shc import metrics as metrics_lib
        r = {k: list(v) for k, v in self.record.items()
             if k not in ("cmd", "lin_vel", "yaw_rate")}  # the gait check's (gait_metrics)
        # Pad short episodes with not-alive rows (the metrics ignore them; their
        # pairwise differences need at least two rows).
        while r["alive"] and len(r["alive"]) < 3:
            for k in r:
                r[k].append(r[k][-1] if k in ("d_obs", "xy", "vel") else False)
        return metrics_lib.Trajectory(
            d_obs=np.asarray(r["d_obs"], np.float32), xy=np.asarray(r["xy"], np.float32),
            vel=np.asarray(r["vel"], np.float32), alive=np.asarray(r["alive"], bool),
            reached=np.asarray(r["reached"], bool), collision=np.asarray(r["collision"], bool),
            fall=np.asarray(r["fall"], bool), diverged=np.asarray(r["diverged"], bool),
            start_xy=np.asarray(self.layout["start"][:2], np.float32))

    def gait_metrics(self) -> dict:
        """The gait check's metrics of the episode so far, as ``shc.evaluate``'s joystick
        trials and ``bench.command_grid`` compute them in MJX: fall, diverged,
        episode_time, the ``shc.metrics.tracking_errors`` (the first second after each
        command change left out) and the velocities reached (mean_vx / mean_vy /
        mean_yaw_rate)."""
        from shc import metrics as metrics_lib
        r = self.record
        if not r["alive"]:
            return {}
        alive = np.asarray(r["alive"], bool)
        m = metrics_lib.tracking_errors(np.asarray(r["cmd"], np.float32),
                                        np.asarray(r["lin_vel"], np.float32),
                                        np.asarray(r["yaw_rate"], np.float32), alive,
                                        int(round(SETTLE_S / self.ctrl_dt)))
        vx, vy = np.asarray(m.pop("mean_lin_vel"), np.float64)
        out = {"fall": bool(np.any(alive & np.asarray(r["fall"]))),
               "diverged": bool(np.any(alive & np.asarray(r["diverged"]))),
               "episode_time": float(metrics_lib.episode_time(alive, self.ctrl_dt)),
               "mean_vx": float(vx), "mean_vy": float(vy)}
        out.update({k: (int(v) if k == "tracked_steps" else float(v)) for k, v in m.items()})
        return out

    def metrics(self) -> dict:
        from shc import metrics as metrics_lib
        if not self.record["alive"]:
            return {}
        out = metrics_lib.trajectory_metrics(self.trajectory(), self.ctrl_dt)
        out = {k: (bool(v) if np.asarray(v).dtype == bool else float(v)) for k, v in out.items()}
        if self.scenario == FLAT:  # no goal: the gait check's metrics instead
            out = {"gait": self.gait_metrics(), **{k: out[k] for k in ("fall", "min_d_obs")
                                                   if k in out}}
        return out

    def run(self, seconds: float | None = None, keep_going: bool = False, viewer: bool = False,
            video: str | None = None, realtime: bool | None = None) -> dict:
        """Reset and run an episode; returns the metrics and a summary."""
        seconds = self.layout["time_limit_s"] if seconds is None else float(seconds)
        if not seconds > 0:
            raise ValueError(f"--seconds must be positive, got {seconds}")
        steps = int(round(seconds / self.ctrl_dt))
        frames, renderer, cam, view = [], None, None, None
        if video:
            renderer, cam = _make_renderer(self.model, self.scene.pelvis_body)
        if viewer:
            view = _open_viewer(self.model, self.data)
        self.reset()
        realtime = viewer if realtime is None else realtime
        t0 = time.time()
        try:
            for i in range(steps):
                tick = time.time()
                self.step()
                if renderer is not None:
                    renderer.update_scene(self.data, camera=cam)
                    frames.append(renderer.render())
                if view is not None:
                    if not view.is_running():
                        break
                    view.sync()
                if realtime:
                    time.sleep(max(0.0, self.ctrl_dt - (time.time() - tick)))
                if self.done and not keep_going:
                    break
        finally:
            if view is not None:
                view.close()
        wall = time.time() - t0
        if video:
            import mediapy
            mediapy.write_video(video, frames, fps=round(1.0 / self.ctrl_dt))
        return {"scenario": self.scenario, "seed": self.seed, "trial": self.trial,
                "command": (None if self.fixed_command is None
                            else self.fixed_command[0].tolist() if len(self.fixed_command) == 1
                            else f"schedule of {len(self.fixed_command)} steps"),
                "steps": self.t,
                "sim_seconds": self.t * self.ctrl_dt, "wall_seconds": wall,
                "lidar_noise": self.has_lidar and self.lidar_noise,
                "goal": self.layout["goal"].tolist(), "start": self.layout["start"].tolist(),
                "final_xy": self.data.qpos[:2].tolist(), "metrics": self.metrics()}


def _has_display() -> bool:
    if sys.platform in ("darwin", "win32"):
        return True
    return bool(os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY"))


def _open_viewer(model, data):
    if not _has_display():
        raise RuntimeError("--viewer needs a display (DISPLAY / WAYLAND_DISPLAY is not set); "
                           "use --video out.mp4 to render offscreen instead")
    import mujoco.viewer
    return mujoco.viewer.launch_passive(model, data)


def _make_renderer(model, track_body: int):
    try:
        import mediapy  # noqa: F401
    except ModuleNotFoundError as e:
        raise RuntimeError("--video needs the 'mediapy' package (pip install mediapy; it also "
                           "needs ffmpeg on PATH)") from e
    try:
        renderer = mujoco.Renderer(model, height=480, width=640)
    except Exception as e:  # noqa: BLE001
        raise RuntimeError(f"offscreen rendering is unavailable ({e}); on a headless machine "
                           "set MUJOCO_GL=egl (GPU) or MUJOCO_GL=osmesa") from e
    cam = mujoco.MjvCamera()
    cam.type = mujoco.mjtCamera.mjCAMERA_TRACKING
    cam.trackbodyid = int(track_body)
    cam.distance, cam.elevation, cam.azimuth = 4.0, -20.0, 135.0
    return renderer, cam


def _strict_json(tree):
    """NaN / inf floats -> None, recursively (strict JSON)."""
    if isinstance(tree, dict):
        return {k: _strict_json(v) for k, v in tree.items()}
    if isinstance(tree, float) and not np.isfinite(tree):
        return None
    return tree


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m shc.deploy.mujoco_runner",
                                 description="Sim2sim of an exported ONNX policy in C MuJoCo.")
    ap.add_argument("--policy", required=True, help="exported .onnx (python -m shc.export)")
    ap.add_argument("--scenario", required=True,
                    help="suspended | narrow | cluttered | dynamic | ablation | flat "
                         "(obstacle-free ground under a fixed --command)")
    ap.add_argument("--seed", type=int, default=0, help="layout seed (as shc.evaluate)")
    ap.add_argument("--trial", type=int, default=0,
                    help="which trial's layout of that seed (default 0)")
    ap.add_argument("--command", default=None,
                    help="VX,VY,WZ: a fixed command (m/s body frame, rad/s) for the whole "
                         "episode; only with --scenario flat (the gait check in C MuJoCo)")
    ap.add_argument("--seconds", type=float, default=None,
                    help="episode length (default: the scenario's time limit)")
    ap.add_argument("--goal-speed", type=float, default=DEFAULT_GOAL_SPEED)
    ap.add_argument("--no-lidar-noise", action="store_true",
                    help="noise-free LiDAR (as shc.evaluate); default: the policy's sensor model")
    ap.add_argument("--keep-going", action="store_true",
                    help="keep stepping after the episode ended (metrics stop at the end)")
    ap.add_argument("--iterations", type=int, default=100)
    ap.add_argument("--ls-iterations", type=int, default=50)
    ap.add_argument("--viewer", action="store_true", help="open the interactive viewer")
    ap.add_argument("--video", default=None, help="render offscreen to this .mp4 (mediapy)")
    ap.add_argument("--json", default=None, help="write the result JSON here")
    args = ap.parse_args(argv)
    try:
        if args.video:  # fail before the episode, not after it
            try:
                import mediapy  # noqa: F401
            except ModuleNotFoundError:
                raise RuntimeError("--video needs the 'mediapy' package (pip install mediapy)")
        if args.json:  # fail before the episode, not after it
            parent = os.path.dirname(os.path.abspath(args.json))
            if not os.path.isdir(parent):
                raise FileNotFoundError(f"--json {args.json}: folder {parent} does not exist")
        if args.viewer and not _has_display():
            raise RuntimeError("--viewer needs a display (DISPLAY / WAYLAND_DISPLAY is not "
                               "set); use --video out.mp4 to render offscreen instead")
        command = None
        if args.command is not None:
            try:
                command = [float(v) for v in args.command.split(",")]
            except ValueError:
                raise ValueError(f"--command must be VX,VY,WZ (numbers), got {args.command!r}")
        runner = MujocoRunner(args.policy, args.scenario, args.seed, goal_speed=args.goal_speed,
                              lidar_noise=not args.no_lidar_noise, iterations=args.iterations,
                              ls_iterations=args.ls_iterations, command=command,
                              trial=args.trial)
        res = runner.run(args.seconds, keep_going=args.keep_going, viewer=args.viewer,
                         video=args.video)
    except (ValueError, RuntimeError, FileNotFoundError, ModuleNotFoundError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    res["metrics"] = _strict_json(res["metrics"])
    text = json.dumps(res, indent=1)
    print(text)
    if args.json:
        from shc.agents.checkpoint import atomic_write

        try:
            atomic_write(args.json, text)
        except OSError as e:
            print(f"error: cannot write --json {args.json}: {e}", file=sys.stderr)
            return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
