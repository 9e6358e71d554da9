"""The G1 safe-navigation environment on MJX (pure functions, explicit params).

    env = NavEnv(default_config())
    params = env.default_params()
    state = env.reset(params, key)            # one env; jax.vmap for many
    state = env.step(params, state, action)   # action f32 [29]

Nothing resets by itself: when ``state.done`` is 1 the caller replaces the state
with a fresh ``env.reset`` (the learner does this explicitly). A physics
divergence (NaN / exploding state) ends the episode at once: the returned state
holds the last finite physics state, finite observations, zero reward and cost,
``done = 1`` and ``metrics['nan_reset'] = 1``, so no NaN reaches the learner.

Observations (``state.obs``):

* ``proprio`` f32 [H, P]: the last H = 10 frames (oldest first) of joint
  positions (relative to the default pose), joint velocities, joint
  accelerations, previous action, base linear velocity, base angular velocity
  (body frame), gravity in the base frame, base height and the command
  (vx, vy, wz), with configurable noise. P = 4 * 29 + 3 + 3 + 3 + 1 + 3 = 129.
* ``lidar`` f32 [N, 3] and ``lidar_mask`` bool [N] (when ``env.lidar.enabled``):
  the point cloud of the current step in the sensor frame.
* ``privileged`` f32 [Q]: true distance and relative velocity (heading frame) of
  the nearest obstacle in 8 directions (24), contact forces of the robot links
  (27 obstacle-contact force magnitudes + 2 foot normal forces), and the safety
  condition (29 normalized joint-limit margins, ``D_obs - d_safe`` and the LDCBF
  value ``G_D``): Q = 84.
"""

from __future__ import annotations


import jax
import jax.numpy as jnp
import ml_collections
import mujoco
import numpy as np
from flax import struct
from mujoco import mjx
from mujoco.mjx._src import support as mjx_support

from shc.envs import commands as cmd_lib
from shc.envs import geometry, robot, rewards
from shc.envs import obstacles as obs_lib
from shc.envs import curriculum as curriculum_lib
from shc.envs import scenarios

KIND_BY_NAME = {v: k for k, v in obs_lib.KIND_NAMES.items()}
NU = 29


def default_config() -> ml_collections.ConfigDict:
    """Environment settings (data only)."""
    c = ml_collections.ConfigDict()
    c.kind = "g1"
    c.ctrl_dt = 0.02
    c.sim_dt = 0.004
    c.iterations = 3
    c.ls_iterations = 5
    c.contacts = "feet"
    c.strip_meshes = True
    c.episode_length = 1000  # control steps (20 s)
    c.action_scale = 0.5
    c.history_length = 10
    c.slots = tuple(obs_lib.KIND_NAMES[k] for k in obs_lib.DEFAULT_SLOTS)
    c.costs = rewards.COST_NAMES
    c.comfort_rewards = True
    c.reward_shaping = False
    c.reward_scales = ml_collections.ConfigDict(rewards.default_scales())
    r = c.reward = ml_collections.ConfigDict()
    for f, v in rewards.RewardSettings().__dict__.items():
        if f not in ("ctrl_dt", "pose_weights"):
            setattr(r, f, v)
    c.axis_z = (0.0, 1.3)  # robot body axis for D_obs, feet to head (m)
    c.sector_range = 5.0
    c.link_stiffness = 2000.0  # N/m: link-obstacle penetration -> contact force
    c.min_base_height = 0.45
    c.min_up = 0.5  # cos of the largest tilt before a fall is declared
    c.goal_radius = 0.5
    # a_k of approach_acceleration: the per-step difference of an exponential moving
    # average of the base's world velocity, v_s <- a * v + (1 - a) * v_s, over ctrl_dt.
    # 1.0 (default): the raw one-step finite difference (the paper does not say how a_k is
    # measured); below 1 it filters the gait's step-to-step oscillation (an addition).
    c.base_acc_ema = 1.0
    # mjx.step computes poses before it integrates, so after the substeps the body, geom and
    # site poses (LiDAR mount, link segments) are one 4 ms substep behind qpos. True:
    # recompute them at the new qpos before observing (NavEnv.refresh_poses), as the C-MuJoCo
    # runner does (mj_kinematics); it made the CPU compile of the step ~30 % longer.
    # False (default; every policy so far was trained so): the one-substep-old poses.
    c.refresh_kinematics = False
    c.lidar = ml_collections.ConfigDict(dict(enabled=False))
    c.layout = scenarios.default_training_config()
    c.curriculum = curriculum_lib.default_config()
    return c


@struct.dataclass
class EnvParams:
    """Physics and randomization values (vmappable; ranges are (lo, hi))."""

    friction: jax.Array = struct.field(default_factory=lambda: jnp.array([0.4, 1.2]))
    mass_scale: jax.Array = struct.field(default_factory=lambda: jnp.array([0.9, 1.1]))
    torso_mass_add: jax.Array = struct.field(default_factory=lambda: jnp.array([-1.0, 2.0]))
    armature_scale: jax.Array = struct.field(default_factory=lambda: jnp.array([1.0, 1.05]))
    frictionloss_scale: jax.Array = struct.field(default_factory=lambda: jnp.array([0.5, 2.0]))
    kp_scale: jax.Array = struct.field(default_factory=lambda: jnp.array([0.9, 1.1]))
    kd_scale: jax.Array = struct.field(default_factory=lambda: jnp.array([0.9, 1.1]))
    init_qpos_noise: jax.Array = struct.field(default_factory=lambda: jnp.array(0.05))
    # steps between pushes; <= 0: no pushes
    push_interval: jax.Array = struct.field(default_factory=lambda: jnp.array(250))
    push_vel: jax.Array = struct.field(default_factory=lambda: jnp.array(0.5))  # m/s
    noise_level: jax.Array = struct.field(default_factory=lambda: jnp.array(1.0))
    noise_joint_pos: jax.Array = struct.field(default_factory=lambda: jnp.array(0.03))
    noise_joint_vel: jax.Array = struct.field(default_factory=lambda: jnp.array(1.5))
    noise_joint_acc: jax.Array = struct.field(default_factory=lambda: jnp.array(0.0))
    noise_lin_vel: jax.Array = struct.field(default_factory=lambda: jnp.array(0.1))
    noise_ang_vel: jax.Array = struct.field(default_factory=lambda: jnp.array(0.2))
    noise_gravity: jax.Array = struct.field(default_factory=lambda: jnp.array(0.05))
    noise_height: jax.Array = struct.field(default_factory=lambda: jnp.array(0.02))
    # joystick ranges (m/s); the goal rule's velocity bounds are the same numbers
    cmd_lin_x: jax.Array = struct.field(default_factory=lambda: jnp.array(cmd_lib.GOAL_LIN_X))
    cmd_lin_y: jax.Array = struct.field(default_factory=lambda: jnp.array(cmd_lib.GOAL_LIN_Y))
    cmd_yaw: jax.Array = struct.field(default_factory=lambda: jnp.array([-1.0, 1.0]))
    cmd_zero_prob: jax.Array = struct.field(default_factory=lambda: jnp.array(0.1))
    # steps between joystick resamples; <= 0: the reset's command is kept
    cmd_resample: jax.Array = struct.field(default_factory=lambda: jnp.array(250))
    goal_speed: jax.Array = struct.field(default_factory=lambda: jnp.array([0.5, 1.0]))
    # True: each episode's first LiDAR window starts at a random multiple of n_rays in
    # the pattern table (LidarObs.sample_phase); False (evaluation, the C-MuJoCo
    # runner): at row 0. Until 2026-12-18 training started every episode at row 0.
    lidar_random_phase: jax.Array = struct.field(default_factory=lambda: jnp.array(True))
    difficulty: jax.Array = struct.field(default_factory=lambda: jnp.array(1.0))
    lidar: object = None  # shc.lidar sensor params (when enabled)


@struct.dataclass
class SysParams:
    """Per-episode randomized model values."""

    pair_friction: jax.Array  # [npair, 5] foot-floor pairs randomized
    body_mass: jax.Array
    body_inertia: jax.Array
    dof_armature: jax.Array
    dof_frictionloss: jax.Array
    gainprm: jax.Array
    biasprm: jax.Array


@struct.dataclass
class EnvInfo:
    rng: jax.Array
    step: jax.Array  # control steps since reset
    command: jax.Array  # [3]
    goal: jax.Array  # [2]
    goal_directed: jax.Array  # bool
    blocked: jax.Array  # bool: a static obstacle on the straight start-goal line
    goal_speed: jax.Array
    obstacles: obs_lib.Obstacles
    sys: SysParams
    last_act: jax.Array
    last_last_act: jax.Array
    prev_qvel: jax.Array  # [nu]
    prev_base_vel: jax.Array  # [3] world, smoothed by env.base_acc_ema (1: the raw one)
    history: jax.Array  # [H, P]
    feet_air_time: jax.Array  # [2]
    last_contact: jax.Array  # [2] bool
    lidar_index: jax.Array  # i32 start of the next scan window
    lidar_mount: object  # per-episode mount perturbation (or None)


@struct.dataclass
class EnvState:
    data: mjx.Data
    obs: dict
    reward: jax.Array
    cost: jax.Array
    done: jax.Array
    truncated: jax.Array
    metrics: dict
    info: EnvInfo


class NavEnv:
    """Holds the static model; ``reset``/``step`` are pure functions of their inputs."""

    def __init__(self, cfg: ml_collections.ConfigDict):
        self.cfg = cfg
        unknown = set(cfg.costs) - set(rewards.COST_NAMES)
        if unknown:
            raise ValueError(f"unknown cost(s) {sorted(unknown)}; known: {rewards.COST_NAMES}")
        for name in cfg.reward_scales:
            if name not in rewards.TERMS:
                raise ValueError(f"unknown reward term {name!r} in env.reward_scales")
        try:
            slot_kinds = tuple(KIND_BY_NAME[s] for s in cfg.slots)
        except KeyError as e:
            raise ValueError(f"unknown obstacle slot kind {e.args[0]!r}; "
                             f"known: {sorted(KIND_BY_NAME)}") from None
        n_sub = round(cfg.ctrl_dt / cfg.sim_dt)
        if abs(n_sub * cfg.sim_dt - cfg.ctrl_dt) > 1e-9:
            raise ValueError(f"ctrl_dt {cfg.ctrl_dt} is not a multiple of sim_dt {cfg.sim_dt}")
        if not 0.0 < float(cfg.base_acc_ema) <= 1.0:
            raise ValueError(f"env.base_acc_ema must lie in (0, 1], got {cfg.base_acc_ema}")
        self.n_substeps = n_sub
        self.mj_model, self.info = robot.compile_scene(
            strip_meshes=cfg.strip_meshes, contacts=cfg.contacts, slot_kinds=slot_kinds,
            timestep=cfg.sim_dt, iterations=cfg.iterations, ls_iterations=cfg.ls_iterations)
        self.mjx_model = mjx.put_model(self.mj_model)
        self.slot_kinds = slot_kinds
        self.cost_names = tuple(cfg.costs)
        self.action_size = NU
        self._scales = self._reward_scales()
        m, inf = self.mj_model, self.info
        self._default_qpos = jnp.asarray(inf.default_qpos, jnp.float32)
        self._default_act = jnp.asarray(inf.default_qpos[7:], jnp.float32)
        self._lower = jnp.asarray(inf.joint_lower, jnp.float32)
        self._upper = jnp.asarray(inf.joint_upper, jnp.float32)
        self._robot_geoms = jnp.asarray(inf.robot_geom_ids)
        gt = m.geom_type[inf.robot_geom_ids]
        size = m.geom_size[inf.robot_geom_ids]
        is_box = gt == mujoco.mjtGeom.mjGEOM_BOX
        is_cap = gt == mujoco.mjtGeom.mjGEOM_CAPSULE
        # Core segments: capsules along z; a box (the G1's foot boxes, half sizes 0.09 x
        # 0.03 x 0.008) as the capsule along its long x axis with its half width as radius,
        # which has the box's footprint up to its corners: it never reaches past the box
        # horizontally and misses at most 12.4 mm at a corner (mj_geomDistance, tests/
        # test_env.py), and reaches 22 mm past its thin faces (above the sole and below).
        if np.any(is_box & ~((size[:, 0] >= size[:, 1]) & (size[:, 1] >= size[:, 2]))):
            raise ValueError("robot box geoms must be longest along x and thinnest along z "
                             f"(half sizes {size[is_box].tolist()})")
        self._geom_axis = jnp.asarray(np.where(is_box, 0, 2), jnp.int32)
        self._geom_half = jnp.asarray(
            np.where(is_box, size[:, 0] - size[:, 1], np.where(is_cap, size[:, 1], 0.0)),
            jnp.float32)
        self._geom_radius = jnp.asarray(np.where(is_box, size[:, 1], size[:, 0]), jnp.float32)
        # Contact sample points per geom (ends and middle of its core segment); a sphere's
        # three coincide, so it counts its one point once.
        self._contact_weight = jnp.asarray(
            np.where((np.asarray(self._geom_half) > 0)[:, None], 1.0, [[0.0, 1.0, 0.0]]),
            jnp.float32)
        index = {g: i for i, g in enumerate(inf.robot_geom_ids.tolist())}
        self._self_pairs = jnp.asarray(np.array([[index[a], index[b]] for a, b in inf.self_pairs],
                                                np.int32).reshape(-1, 2))
        self._foot_geoms = jnp.asarray(inf.foot_geom_ids)
        self._floor_geom = inf.floor_geom_id
        self._foot_bodies = tuple(int(m.site_bodyid[s]) for s in inf.foot_site_ids)
        self._torso_body = inf.torso_body_id
        body_mass = m.body_mass.copy()
        self._body_mass0 = jnp.asarray(body_mass, jnp.float32)
        self._body_inertia0 = jnp.asarray(m.body_inertia, jnp.float32)
        self._armature0 = jnp.asarray(m.dof_armature, jnp.float32)
        self._frictionloss0 = jnp.asarray(m.dof_frictionloss, jnp.float32)
        self._gainprm0 = jnp.asarray(m.actuator_gainprm, jnp.float32)
        self._biasprm0 = jnp.asarray(m.actuator_biasprm, jnp.float32)
        self._pair_friction0 = jnp.asarray(m.pair_friction, jnp.float32)
        feet = inf.foot_geom_ids.ravel()
        self._foot_pairs = jnp.asarray(
            (np.isin(m.pair_geom1, feet) & (m.pair_geom2 == inf.floor_geom_id))
            | (np.isin(m.pair_geom2, feet) & (m.pair_geom1 == inf.floor_geom_id)))
        self._pose_weights = self._make_pose_weights()
        self._settings = rewards.RewardSettings(ctrl_dt=cfg.ctrl_dt,
                                                pose_weights=tuple(self._pose_weights),
                                                **dict(cfg.reward))
        self._lidar = None
        if cfg.lidar.enabled:
            from shc.envs import lidar_obs
            self._lidar = lidar_obs.LidarObs(cfg.lidar, self)
        self.proprio_size = 4 * NU + 13
        self.privileged_size = 24 + len(inf.robot_geom_ids) + 2 + NU + 2
        spec = {"proprio": ((cfg.history_length, self.proprio_size), jnp.float32),
                "privileged": ((self.privileged_size,), jnp.float32)}
        if self._lidar is not None:
            spec.update(self._lidar.spec)
        self.observation_spec = spec

    def mirror_spec(self):
        """The left-right mirror on the actor's observations and the actions
        (:mod:`shc.envs.mirror`; the symmetry loss, ``agent.mirror_coef``)."""
        from shc.envs import mirror
        spec = mirror.make_spec(*mirror.model_joint_mirror(self.mj_model))
        assert spec.proprio_perm.shape == (self.proprio_size,)
        return spec

    @property
    def reward_scales(self) -> dict[str, float]:
        """{term name: weight} of the enabled reward terms (``env.reward_scales`` less
        the comfort / shaping terms switched off, weight 0 dropped)."""
        return dict(self._scales)

    @property
    def reward_settings(self) -> rewards.RewardSettings:
        """The static reward settings the terms and costs read (``ctrl_dt``, ``d_safe``,
        ``comfort_range``, ``only_positive``, ...)."""
        return self._settings

    # ------------------------------------------------------------------ setup helpers
    def _reward_scales(self) -> dict[str, float]:
        scales = dict(self.cfg.reward_scales)
        if not self.cfg.comfort_rewards:
            for n in rewards.COMFORT:
                scales[n] = 0.0
        if not self.cfg.reward_shaping:
            for n in rewards.SHAPING:
                scales[n] = 0.0
        return {n: float(w) for n, w in scales.items() if float(w) != 0.0}

    def _make_pose_weights(self) -> np.ndarray:
        names = [mujoco.mj_id2name(self.mj_model, mujoco.mjtObj.mjOBJ_ACTUATOR, i)
                 for i in range(self.mj_model.nu)]
        w = np.full(len(names), 0.1)
        for i, n in enumerate(names):
            if "hip_roll" in n or "hip_yaw" in n or "waist" in n:
                w[i] = 1.0
            elif "shoulder" in n or "elbow" in n or "wrist" in n:
                w[i] = 0.3
        return w

    def default_params(self) -> EnvParams:
        p = EnvParams()
        if self._lidar is not None:
            p = p.replace(lidar=self._lidar.default_params())
        return p

    # ------------------------------------------------------------------ curriculum hooks
    # (the learner's protocol; see shc.agents.learner and shc.envs.curriculum)
    def init_curriculum(self, num_envs: int) -> curriculum_lib.CurriculumState:
        return curriculum_lib.init(num_envs, self.cfg.curriculum)

    def apply_curriculum(self, params: EnvParams, cur) -> EnvParams:
        return curriculum_lib.apply(params, cur)

    def curriculum_axes(self, params: EnvParams):
        return curriculum_lib.params_axes(params)

    def update_curriculum(self, cur, done, metrics):
        """Per-env level update from this unroll's episode ends (``done`` [T, B])."""
        # A fall in an obstacle-free joystick episode is no failure at the obstacle level,
        # and its end (fall or time-out) leaves the level as it is (``hold``).
        joystick = metrics["joystick"]
        failure = jnp.maximum(metrics["collision"], metrics["fall"]) * (1.0 - joystick)

        def body(c, x):
            d, s, f, h = x
            return curriculum_lib.update(c, d, s, f, self.cfg.curriculum, hold=h), None

        cur, _ = jax.lax.scan(body, cur, (done, metrics["success"], failure, joystick))
        return cur

    def curriculum_metrics(self, cur):
        return curriculum_lib.summary(cur, float(self.cfg.curriculum.ema))

    # ------------------------------------------------------------------ diagnostics
    def recast_lidar(self, params: EnvParams, prev: EnvState, state: EnvState,
                     obstacles: obs_lib.Obstacles) -> dict:
        """The LiDAR observation of ``state = step(params, prev, action)`` cast again
        against ``obstacles`` (e.g. ``state.info.obstacles`` with some slots turned off):
        the step's own pose, scan window, mount and noise key, so with
        ``state.info.obstacles`` it equals ``state.obs``' scan (bench.lidar_sensitivity)."""
        if self._lidar is None:
            raise ValueError("recast_lidar: this env has no LiDAR (env.lidar.enabled=False)")
        _, _, _, k_obs = _split_step_key(prev.info.rng)
        _, k_lidar = _split_obs_key(k_obs)
        info = state.info.replace(lidar_index=prev.info.lidar_index, obstacles=obstacles)
        lo, _ = self._lidar.observe(params.lidar, k_lidar, state.data, info)
        return lo

    # ------------------------------------------------------------------ physics helpers
    def _sample_sys(self, params: EnvParams, key) -> SysParams:
        ks = jax.random.split(key, 7)
        u = lambda k, r, shape=(): jax.random.uniform(k, shape, minval=r[0], maxval=r[1])
        # Explicit contact pairs carry their own friction (pair_friction), not geom_friction.
        mu = u(ks[0], params.friction)
        fr = self._pair_friction0.at[:, :2].set(
            jnp.where(self._foot_pairs[:, None], mu, self._pair_friction0[:, :2]))
        nb = self._body_mass0.shape[0]
        scale = u(ks[1], params.mass_scale, (nb,))
        mass = self._body_mass0 * scale
        mass = mass.at[self._torso_body].add(u(ks[2], params.torso_mass_add))
        inertia = self._body_inertia0 * scale[:, None]
        arm = self._armature0 * u(ks[3], params.armature_scale, self._armature0.shape)
        fl = self._frictionloss0 * u(ks[4], params.frictionloss_scale, self._frictionloss0.shape)
        kp = u(ks[5], params.kp_scale, (NU,))
        kd = u(ks[6], params.kd_scale, (NU,))
        gain = self._gainprm0.at[:, 0].multiply(kp)
        bias = self._biasprm0.at[:, 1].multiply(kp).at[:, 2].multiply(kd)
        return SysParams(fr, mass, inertia, arm, fl, gain, bias)

    @staticmethod
    def refresh_poses(mx: mjx.Model, data: mjx.Data) -> mjx.Data:
        """Body, geom and site poses, subtree COMs and motion dofs at ``data.qpos``."""
        return mjx.com_pos(mx, mjx.kinematics(mx, data))

    def _model(self, sys: SysParams) -> mjx.Model:
        return self.mjx_model.replace(
            pair_friction=sys.pair_friction, body_mass=sys.body_mass,
            body_inertia=sys.body_inertia, dof_armature=sys.dof_armature,
            dof_frictionloss=sys.dof_frictionloss, actuator_gainprm=sys.gainprm,
            actuator_biasprm=sys.biasprm)

    def _foot_forces(self, mx, data) -> jax.Array:
        """Normal force of each foot on the floor, f32 [2] (N)."""
        con = data._impl.contact  # noqa: SLF001
        n = con.dist.shape[0]
        if n == 0:
            return jnp.zeros(2)
        # Contact ids and geoms are static in MJX (numpy): one force per contact.
        f = jnp.stack([mjx_support.contact_force(mx, data, i, False) for i in range(n)])
        fn = jnp.where(con.dist < 0.0, jnp.abs(f[:, 0]), 0.0)  # contact-frame normal
        g1, g2 = con.geom1, con.geom2
        out = []
        for side in range(2):
            geoms = self._foot_geoms[side]
            on = ((jnp.isin(g1, geoms) & (g2 == self._floor_geom))
                  | (jnp.isin(g2, geoms) & (g1 == self._floor_geom)))
            out.append(jnp.sum(jnp.where(on, fn, 0.0)))
        return jnp.stack(out)

    def _robot_segments(self, data):
        xpos = data.geom_xpos[self._robot_geoms]
        xmat = data.geom_xmat[self._robot_geoms]
        return geometry.geom_segments(xpos, xmat, self._geom_axis, self._geom_half)

    def _self_collision(self, seg_a, seg_b) -> jax.Array:
        i, j = self._self_pairs[:, 0], self._self_pairs[:, 1]
        d = jax.vmap(geometry.segment_segment_distance)(seg_a[i], seg_b[i], seg_a[j], seg_b[j])
        return jnp.any(d < self._geom_radius[i] + self._geom_radius[j])

    def _link_contacts(self, seg_a, seg_b, o: obs_lib.Obstacles):
        """Penetration of each robot collision geom into obstacles -> forces [L, 3], any.

        The contact flag (``collision``: it ends the episode) takes each geom's whole core
        segment (:func:`geometry.segment_min_distance`): any geom closer to an obstacle
        than its radius. The force, for the critics' input and ``link_collision``, is
        ``link_stiffness`` times the penetration depth along the obstacle normal, summed
        over its sample points: both ends and the middle of its core segment (a sphere:
        its centre, once) and over the obstacles. An obstacle's edge between two sample
        points is therefore a contact with zero force (up to 47 mm into a foot with the
        three points alone, measured against ``mj_geomDistance``; tests/test_env.py).
        """
        pts = jnp.stack([seg_a, 0.5 * (seg_a + seg_b), seg_b], 1)  # [L, 3, 3]
        L = pts.shape[0]
        d, n = geometry.point_distance_normal(pts.reshape(-1, 3), o)  # [L*3, K], [L*3, K, 3]
        depth = jnp.maximum(0.0, jnp.repeat(self._geom_radius, 3)[:, None] - d)  # [L*3, K]
        depth = depth * self._contact_weight.reshape(-1)[:, None]
        force = self.cfg.link_stiffness * jnp.sum(depth[..., None] * n, axis=1)  # [L*3, 3]
        force = force.reshape(L, 3, 3).sum(1)
        d_min = jax.vmap(geometry.segment_min_distance, in_axes=(0, 0, None))(seg_a, seg_b, o)
        return force, jnp.any(d_min < self._geom_radius[:, None])

    # ------------------------------------------------------------------ reset / step
    def reset(self, params: EnvParams, key: jax.Array) -> EnvState:
        """A fresh episode on a random training layout (see :mod:`shc.envs.scenarios`)."""
        k_layout, key = jax.random.split(key)
        layout = scenarios.training_layout(k_layout, self.slot_kinds, self.cfg.layout,
                                           params.difficulty)
        return self.reset_to_layout(params, key, layout)

    def reset_to_layout(self, params: EnvParams, key: jax.Array,
                        layout: scenarios.Layout) -> EnvState:
        """A fresh episode on a given layout (evaluation scenarios use this)."""
        k_sys, k_q, k_cmd, k_speed, k_lidar, k_rng = jax.random.split(key, 6)
        sys = self._sample_sys(params, k_sys)
        qpos = self._default_qpos
        qpos = qpos.at[:2].set(layout.start[:2])
        yaw = layout.start[2]
        qpos = qpos.at[3:7].set(jnp.array([jnp.cos(yaw / 2), 0.0, 0.0, jnp.sin(yaw / 2)]))
        qpos = qpos.at[7:].add(params.init_qpos_noise *
                               jax.random.uniform(k_q, (NU,), minval=-1.0, maxval=1.0))
        data = mjx.make_data(self.mj_model)
        data = data.replace(qpos=qpos, ctrl=self._default_act,
                            mocap_pos=obs_lib.parked_pos(layout.obstacles),
                            mocap_quat=obs_lib.yaw_quat(layout.obstacles.yaw))
        # Kinematics only: mjx.step recomputes everything else from qpos/qvel/ctrl, and
        # the first observation needs only poses (no contact forces, zero velocities).
        data = mjx.kinematics(self._model(sys), data)
        goal_directed = jnp.logical_not(layout.joystick)
        speed = jax.random.uniform(k_speed, (), minval=params.goal_speed[0],
                                   maxval=params.goal_speed[1])
        joy = cmd_lib.sample_joystick(k_cmd, params.cmd_lin_x, params.cmd_lin_y,
                                      params.cmd_yaw, params.cmd_zero_prob)
        gcmd = cmd_lib.goal_command(qpos[:2], yaw, layout.goal, speed)
        command = jnp.where(goal_directed, gcmd, joy)
        info = EnvInfo(
            rng=k_rng, step=jnp.zeros((), jnp.int32), command=command, goal=layout.goal,
            goal_directed=goal_directed, blocked=scenarios.path_blocked(layout),
            goal_speed=speed, obstacles=layout.obstacles, sys=sys,
            last_act=jnp.zeros(NU), last_last_act=jnp.zeros(NU),
            prev_qvel=jnp.zeros(NU), prev_base_vel=jnp.zeros(3),
            history=jnp.zeros((self.cfg.history_length, self.proprio_size)),
            feet_air_time=jnp.zeros(2), last_contact=jnp.ones(2, bool),
            lidar_index=(jnp.zeros((), jnp.int32) if self._lidar is None else
                         self._lidar.sample_phase(params.lidar_random_phase,
                                                  jax.random.fold_in(k_lidar, 1))),
            lidar_mount=None if self._lidar is None else self._lidar.sample_mount(params.lidar, k_lidar),
        )
        # The first frame is observed with noise too (its own key: the six above keep
        # their draws, so evaluation layouts and joystick commands are unchanged).
        obs, info, _ = self._observe(params, data, info, jnp.zeros(NU),
                                     key=jax.random.fold_in(key, 6), first=True)
        metrics = self._zero_metrics()
        return EnvState(data=data, obs=obs, reward=jnp.zeros(()),
                        cost=jnp.zeros((len(self.cost_names),)), done=jnp.zeros(()),
                        truncated=jnp.zeros(()), metrics=metrics, info=info)

    def _zero_metrics(self):
        """The step's metrics, all zero (reset): the same names as ``step`` writes."""
        names = [f"reward/{n}" for n in self._scales] + [f"cost/{n}" for n in self.cost_names]
        metrics = {n: jnp.zeros(()) for n in names}
        no = jnp.array(False)
        metrics.update(_event_metrics(d_obs=jnp.zeros(()), fall=no, collision=no,
                                      reached=no, timeout=no, terminated=no, finite=~no,
                                      self_collision=no, goal_directed=~no, blocked=no))
        return metrics

    def step(self, params: EnvParams, state: EnvState, action: jax.Array) -> EnvState:
        info = state.info
        rng, k_push, k_cmd, k_obs = _split_step_key(info.rng)
        mx = self._model(info.sys)
        data = state.data
        # Pushes: a random horizontal base velocity kick every push_interval steps (none
        # when push_interval <= 0; jnp.mod(x, 0) is 0, which would push every step).
        push = jax.random.uniform(k_push, (2,), minval=-1.0, maxval=1.0) * params.push_vel
        do_push = ((info.step > 0) & (params.push_interval > 0)
                   & (jnp.mod(info.step, jnp.maximum(params.push_interval, 1)) == 0))
        data = data.replace(qvel=data.qvel.at[:2].add(jnp.where(do_push, push, 0.0)))
        # Obstacles move (constant-velocity agents), mirrored into the mocap bodies.
        obst = obs_lib.advance(info.obstacles, self.cfg.ctrl_dt)
        ctrl = self._default_act + self.cfg.action_scale * action
        data = data.replace(ctrl=ctrl, mocap_pos=obs_lib.parked_pos(obst),
                            mocap_quat=obs_lib.yaw_quat(obst.yaw))

        def sub(d, _):
            return mjx.step(mx, d), None

        new_data, _ = jax.lax.scan(sub, data, None, length=self.n_substeps)
        finite = (jnp.all(jnp.isfinite(new_data.qpos)) & jnp.all(jnp.isfinite(new_data.qvel))
                  & (jnp.max(jnp.abs(new_data.qvel)) < 1e3))
        new_data = jax.tree.map(lambda a, b: jnp.where(finite, a, b), new_data, state.data)
        if self.cfg.refresh_kinematics:  # poses at the new qpos (see default_config)
            new_data = self.refresh_poses(mx, new_data)

        # Commands: goal-directed rule, or joystick resampling.
        pos_xy = new_data.qpos[:2]
        yaw = _yaw(new_data.qpos[3:7])
        joy = cmd_lib.sample_joystick(k_cmd, params.cmd_lin_x, params.cmd_lin_y,
                                      params.cmd_yaw, params.cmd_zero_prob)
        resample = ((params.cmd_resample > 0)
                    & (jnp.mod(info.step + 1, jnp.maximum(params.cmd_resample, 1)) == 0))
        joy = jnp.where(resample, joy, info.command)
        gcmd = cmd_lib.goal_command(pos_xy, yaw, info.goal, info.goal_speed)
        command = jnp.where(info.goal_directed, gcmd, joy)

        info = info.replace(rng=rng, step=info.step + 1, obstacles=obst)
        obs, new_info, q = self._observe(params, new_data, info, action, key=k_obs,
                                         next_command=command)
        # Terminations.
        up = -q.quantities.gravity[2]
        fall = (q.quantities.base_height < self.cfg.min_base_height) | (up < self.cfg.min_up)
        collision = q.collision
        terminated = fall | collision | ~finite
        reached = info.goal_directed & (jnp.linalg.norm(pos_xy - info.goal) < self.cfg.goal_radius)
        timeout = new_info.step >= self.cfg.episode_length
        truncated = (timeout | reached) & ~terminated
        done = terminated | truncated

        # reached: a success (goal_reached pays no bonus on a collision inside goal_radius)
        sq = q.quantities.replace(terminated=terminated, reached=reached & ~terminated)
        reward, cost, terms = rewards.compute(sq, self._settings, self._scales, self.cost_names)
        reward = jnp.where(finite, reward, 0.0)
        cost = jnp.where(finite, cost, 0.0)
        new_info = new_info.replace(command=command, last_last_act=info.last_act,
                                    last_act=action)
        metrics = {f"reward/{n}": jnp.where(finite, v, 0.0).astype(jnp.float32)
                   for n, v in terms.items()}
        metrics.update({f"cost/{n}": cost[i] for i, n in enumerate(self.cost_names)})
        metrics.update(_event_metrics(
            d_obs=q.quantities.d_obs, fall=fall, collision=collision, reached=reached,
            timeout=timeout, terminated=terminated, finite=finite,
            self_collision=q.quantities.self_collision, goal_directed=info.goal_directed,
            blocked=info.blocked))
        obs = jax.tree.map(_finite_or_zero, obs)
        return EnvState(data=new_data, obs=obs, reward=reward, cost=cost,
                        done=done.astype(jnp.float32), truncated=truncated.astype(jnp.float32),
                        metrics=metrics, info=new_info)

    # ------------------------------------------------------------------ observation
    def _observe(self, params, data, info: EnvInfo, action, key=None, first=False,
                 next_command=None):
        """Observations and the step quantities shared by rewards, costs and metrics.

        The rewards of this step track ``info.command`` (what the policy was given);
        the observation carries ``next_command``, the command for the next action.
        """
        qpos, qvel = data.qpos, data.qvel
        rot = _quat_to_mat(qpos[3:7])
        v_world = qvel[:3]
        lin_vel = rot.T @ v_world
        ang_vel = qvel[3:6]  # free-joint angular velocity is in the body frame
        gravity = rot.T @ jnp.array([0.0, 0.0, -1.0])
        height = qpos[2]
        jq, jv = qpos[7:], qvel[6:]
        jacc = jnp.where(first, 0.0, (jv - info.prev_qvel) / self.cfg.ctrl_dt)
        # info.prev_base_vel holds the smoothed velocity (base_acc_ema; at 1 the raw one)
        ema = float(self.cfg.base_acc_ema)
        v_smooth = (v_world if ema == 1.0 or first  # first: a Python bool (reset)
                    else ema * v_world + (1.0 - ema) * info.prev_base_vel)
        base_acc = jnp.where(first, 0.0, (v_smooth - info.prev_base_vel) / self.cfg.ctrl_dt)
        cmd = info.command
        obs_cmd = cmd if next_command is None else next_command

        frame = jnp.concatenate([jq - self._default_act, jv, jacc, action, lin_vel, ang_vel,
                                 gravity, height[None], obs_cmd])
        if key is not None:
            scales = jnp.concatenate([
                jnp.full(NU, params.noise_joint_pos), jnp.full(NU, params.noise_joint_vel),
                jnp.full(NU, params.noise_joint_acc), jnp.zeros(NU),
                jnp.full(3, params.noise_lin_vel), jnp.full(3, params.noise_ang_vel),
                jnp.full(3, params.noise_gravity), params.noise_height[None], jnp.zeros(3)])
            k_noise, key = _split_obs_key(key)
            frame = frame + params.noise_level * scales * jax.random.uniform(
                k_noise, frame.shape, minval=-1.0, maxval=1.0)
        history = jnp.where(first, jnp.broadcast_to(frame, info.history.shape),
                            jnp.concatenate([info.history[1:], frame[None]], 0))

        # Obstacles: D_obs and its normal along the robot's vertical axis.
        o = info.obstacles
        z0, z1 = self.cfg.axis_z
        dist, normal, closest = geometry.segment_distance(qpos[:2], jnp.asarray(z0),
                                                          jnp.asarray(z1), o)
        d_obs, eta, _, idx = geometry.nearest(dist, normal, closest)
        rel_vel = v_world - jnp.where(o.active[idx], o.vel[idx], 0.0)
        d_human = jnp.min(jnp.where(o.human & o.active, dist, geometry.FAR))
        yaw = _yaw(qpos[3:7])
        sectors = geometry.sector_observation(qpos[:2], jnp.asarray(z0), jnp.asarray(z1), yaw,
                                              v_world[:2], dist, closest, o,
                                              max_range=self.cfg.sector_range)
        seg_a, seg_b = self._robot_segments(data)
        link_force, collision = self._link_contacts(seg_a, seg_b, o)
        self_coll = self._self_collision(seg_a, seg_b)
        mx = self._model(info.sys)
        if first:
            foot_force = jnp.zeros(2)
            foot_pos_vel = jnp.zeros((2, 2))
        else:
            foot_force = self._foot_forces(mx, data)
            foot_pos_vel = _foot_vel(mx, data, self.info.foot_site_ids, self._foot_bodies)
        contact = foot_force > 1.0
        first_contact = contact & ~info.last_contact
        air = info.feet_air_time + self.cfg.ctrl_dt
        quantities = rewards.StepQuantities(
            base_lin_vel=lin_vel, base_ang_vel=ang_vel, base_vel_world=v_world,
            base_acc_world=base_acc, gravity=gravity, base_height=height, command=cmd,
            qpos=jq, qvel=jv, qacc=jacc, default_qpos=self._default_act,
            joint_lower=self._lower, joint_upper=self._upper, torques=data.actuator_force,
            action=action, last_action=info.last_act, last_last_action=info.last_last_act,
            link_force_xy=link_force[:, :2], foot_contact=contact,
            foot_first_contact=first_contact, feet_air_time=air, foot_vel_xy=foot_pos_vel,
            d_obs=d_obs, eta=eta, rel_vel=rel_vel, d_human=d_human,
            self_collision=self_coll, terminated=jnp.zeros((), bool),
            goal_dir=_goal_dir(qpos[:2], info.goal, info.goal_directed),
            reached=jnp.zeros((), bool))
        g_d = rewards.cbf_condition(quantities, self._settings)
        margin = jnp.minimum(jq - self._lower, self._upper - jq) / (self._upper - self._lower)
        privileged = jnp.concatenate([
            sectors.reshape(-1), jnp.linalg.norm(link_force, axis=-1) / 100.0,
            foot_force / 100.0, margin,
            jnp.clip(d_obs - self._settings.d_safe, -1.0, self.cfg.sector_range)[None],
            jnp.clip(g_d, -10.0, 10.0)[None]])
        obs = {"proprio": history.astype(jnp.float32),
               "privileged": privileged.astype(jnp.float32)}
        new_info = info.replace(history=history, prev_qvel=jv, prev_base_vel=v_smooth)
        if not first:  # the reset's feet stay in contact with no air time (the first frame
            # has no contact forces: counted, both feet had a touchdown on the first step)
            new_info = new_info.replace(feet_air_time=jnp.where(contact, 0.0, air),
                                        last_contact=contact)
        if self._lidar is not None:
            lidar_key = key if key is not None else info.rng
            lo, new_info = self._lidar.observe(params.lidar, lidar_key, data, new_info)
            obs.update(lo)
        if first:
            return obs, new_info, None
        return obs, new_info, _Observed(quantities, collision)


def _goal_dir(pos_xy, goal, goal_directed):
    """World-frame unit vector from ``pos_xy`` to ``goal``; 0 in joystick episodes."""
    d = goal - pos_xy
    n = jnp.linalg.norm(d)
    return jnp.where(goal_directed & (n > 1e-6), d / jnp.maximum(n, 1e-6), 0.0)


@struct.dataclass
class _Observed:
    quantities: rewards.StepQuantities
    collision: jax.Array


def _split_step_key(rng):
    """``step``'s keys from the state's rng: (next rng, push, command, observation)."""
    return jax.random.split(rng, 4)


def _split_obs_key(key):
    """``_observe``'s keys from the step's observation key: (proprio noise, LiDAR)."""
    return jax.random.split(key)


def _event_metrics(*, d_obs, fall, collision, reached, timeout, terminated, finite,
                   self_collision, goal_directed, blocked) -> dict[str, jax.Array]:
    """The step's event metrics (f32 []) from its flags (bool []); ``reset``'s zeros come
    from here too, so the two always carry the same names."""
    f32 = lambda b: jnp.asarray(b).astype(jnp.float32)  # noqa: E731
    return dict(d_obs=jnp.minimum(d_obs, 10.0), fall=f32(fall), collision=f32(collision),
                success=f32(reached & ~terminated), timeout=f32(timeout & ~terminated),
                nan_reset=f32(~finite), self_collision=f32(self_collision),
                # joystick episodes apart (their means over episode ends give the
                # joystick share of the ends and the share that are joystick falls)
                joystick=f32(~goal_directed), joystick_fall=f32(fall & ~goal_directed),
                # goal episodes with a static obstacle on the straight line (means over
                # ends: their share, and the share that reached the goal; the ratio is
                # the success that avoidance earns, ~0 for a blind policy)
                blocked=f32(blocked), blocked_success=f32(reached & ~terminated & blocked))


def _finite_or_zero(x):
    if not jnp.issubdtype(x.dtype, jnp.floating):
        return x
    return jnp.where(jnp.all(jnp.isfinite(x)), x, jnp.zeros_like(x))


def body_velocity(qpos, qvel) -> jax.Array:
    """Base linear velocity in the body frame (f32 [3]) from free-joint qpos / qvel: what
    ``tracking_lin_vel`` compares with the command."""
    return _quat_to_mat(qpos[3:7]).T @ qvel[:3]


def _quat_to_mat(q):
    w, x, y, z = q[0], q[1], q[2], q[3]
    return jnp.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
        [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
        [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])


def _yaw(q):
    w, x, y, z = q[0], q[1], q[2], q[3]
    return jnp.arctan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))


def _foot_vel(mx, data, site_ids, body_ids):
    """Horizontal world velocity of the two foot sites, f32 [2, 2]."""
    def one(sid, bid):
        jacp, _ = mjx_support.jac(mx, data, data.site_xpos[sid], bid)
        return (jacp.T @ data.qvel)[:2]
    return jnp.stack([one(s, b) for s, b in zip(site_ids, body_ids)])
