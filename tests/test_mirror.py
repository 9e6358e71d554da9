"""The left-right mirror (shc.envs.mirror) against MuJoCo's own kinematics and dynamics,
and the symmetry loss by hand."""

import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

from shc.agents import losses
from shc.envs import mirror, robot

S = np.diag([1.0, -1.0, 1.0])


@pytest.fixture(scope="module")
def g1():
    m, info = robot.compile_scene()
    perm, sign = mirror.model_joint_mirror(m)
    return m, info, perm, sign


def _random_pose(m, rng):
    q = m.qpos0.copy()
    q[:3] = rng.uniform(-1, 1, 3) + [0, 0, 1]
    quat = rng.normal(size=4)
    q[3:7] = quat / np.linalg.norm(quat)
    jnt = m.actuator_trnid[:, 0]
    lo, hi = m.jnt_range[jnt, 0], m.jnt_range[jnt, 1]
    q[7:] = rng.uniform(lo, hi)
    return q


def test_joint_map_of_the_g1(g1):
    m, info, perm, sign = g1
    names = [m.joint(int(j)).name for j in m.actuator_trnid[:, 0]]
    i = names.index("left_hip_roll_joint")
    assert names[perm[i]] == "right_hip_roll_joint" and sign[i] == -1
    i = names.index("left_knee_joint")
    assert names[perm[i]] == "right_knee_joint" and sign[i] == 1
    i = names.index("waist_yaw_joint")
    assert perm[i] == i and sign[i] == -1
    i = names.index("waist_pitch_joint")
    assert perm[i] == i and sign[i] == 1
    np.testing.assert_array_equal(perm[perm], np.arange(len(perm)))  # an involution
    # The joint limits map onto each other and the default pose onto itself (so an action,
    # an offset from it, mirrors like a joint position).
    jnt = m.actuator_trnid[:, 0]
    lo, hi = m.jnt_range[jnt, 0], m.jnt_range[jnt, 1]
    mlo = np.where(sign > 0, lo[perm], -hi[perm])
    mhi = np.where(sign > 0, hi[perm], -lo[perm])
    np.testing.assert_allclose(mlo, lo, atol=1e-6)
    np.testing.assert_allclose(mhi, hi, atol=1e-6)
    d0 = info.default_qpos[7:]
    np.testing.assert_allclose(d0[perm] * sign, d0, atol=1e-9)


def test_mirrored_pose_puts_every_body_at_its_partners_reflection(g1):
    m, info, perm, sign = g1
    rng = np.random.default_rng(0)
    d, dm = mujoco.MjData(m), mujoco.MjData(m)
    bodies = [m.body(b).name for b in range(m.nbody)]
    partner = [bodies.index(mirror.partner_name(n)) for n in bodies]
    robot_bodies = [b for b in range(1, m.nbody) if m.body_rootid[b] == m.body_rootid[
        bodies.index("pelvis")]]
    for _ in range(5):
        q = _random_pose(m, rng)
        qm, _ = mirror.mirror_free_joint(q, np.zeros(m.nv), perm, sign)
        d.qpos[:], dm.qpos[:] = q, qm
        mujoco.mj_kinematics(m, d)
        mujoco.mj_kinematics(m, dm)
        for b in robot_bodies:
            p = partner[b]
            np.testing.assert_allclose(dm.xpos[p], S @ d.xpos[b], atol=1e-4,
                                       err_msg=bodies[b])
            np.testing.assert_allclose(dm.xmat[p].reshape(3, 3),
                                       S @ d.xmat[b].reshape(3, 3) @ S, atol=1e-4,
                                       err_msg=bodies[b])
        # The LiDAR mount: in the torso's sagittal plane (to its 0.03 mm y offset), and the
        # mirrored sensor frame is S R S, so a world point p seen at x = R^T (p - c) is seen
        # from the mirrored pose, mirrored, at (S R S)^T (S p - S c) = S x: y -> -y.
        s = info.lidar_site_id
        np.testing.assert_allclose(dm.site_xpos[s], S @ d.site_xpos[s], atol=1e-4)
        r, rm = d.site_xmat[s].reshape(3, 3), dm.site_xmat[s].reshape(3, 3)
        np.testing.assert_allclose(rm, S @ r @ S, atol=1e-4)
        p = rng.normal(size=3)
        x = r.T @ (p - d.site_xpos[s])
        xm = rm.T @ (S @ p - dm.site_xpos[s])
        np.testing.assert_allclose(xm, mirror.REFLECT * x, atol=2e-4)


def _wrong_angular(q, v, perm, sign):  # the angular velocity taken for a polar vector
    qm, vm = mirror.mirror_free_joint(q, v, perm, sign)
    vm[3:6] = v[3:6] * mirror.REFLECT
    return qm, vm


def test_mirrored_motion_is_the_reflection_of_the_motion(g1):
    """C MuJoCo's dynamics from a state and from its mirror image, with mirrored position
    targets: the two motions stay each other's reflection (the qpos and qvel maps). In the
    air: the Menagerie G1 is symmetric only to ~0.7 mm (link inertia centres) and ~0.5 mm
    (foot contact capsules), which the stiff foot contacts amplify (the mirrored standing
    pose's joint accelerations differ by 0.5 rad/s^2); a wrong map differs far more."""
    m, info, perm, sign = g1
    errs = {}
    for name, fn in (("mirror", mirror.mirror_free_joint), ("wrong", _wrong_angular)):
        rng = np.random.default_rng(1)
        d, dm = mujoco.MjData(m), mujoco.MjData(m)
        q = info.default_qpos.copy()
        q[7:] += rng.uniform(-0.05, 0.05, m.nu)
        q[:3] += [0.3, 0.2, 2.0]  # lifted: no contact
        v = 0.5 * rng.normal(size=m.nv)
        d.qpos[:], d.qvel[:] = q, v
        dm.qpos[:], dm.qvel[:] = fn(q, v, perm, sign)
        for t in range(30):
            u = info.default_qpos[7:] + 0.2 * np.sin(0.3 * t + np.arange(m.nu))
            d.ctrl[:] = u
            dm.ctrl[:] = u[perm] * sign
            mujoco.mj_step(m, d)
            mujoco.mj_step(m, dm)
        assert d.ncon == 0 and dm.ncon == 0
        qm, vm = mirror.mirror_free_joint(d.qpos, d.qvel, perm, sign)
        errs[name] = (np.abs(dm.qpos - qm).max(), np.abs(dm.qvel - vm).max())
    assert errs["mirror"][0] < 5e-4 and errs["mirror"][1] < 0.03, errs
    assert errs["wrong"][0] > 20 * errs["mirror"][0], errs
    assert errs["wrong"][1] > 20 * errs["mirror"][1], errs


def test_proprio_and_lidar_maps():
    perm, sign = np.array([1, 0, 2]), np.array([-1.0, -1.0, 1.0])  # a 3-joint toy
    pp, ps = mirror.proprio_mirror(perm, sign)
    assert len(pp) == 4 * 3 + 13
    x = np.arange(25.0) + 1
    y = x[pp] * ps
    np.testing.assert_array_equal(y[:3], [-2, -1, 3])        # joint positions
    np.testing.assert_array_equal(y[9:12], [-11, -10, 12])    # previous action
    np.testing.assert_array_equal(y[12:15], [13, -14, 15])    # base linear velocity
    np.testing.assert_array_equal(y[15:18], [-16, 17, -18])   # base angular velocity
    np.testing.assert_array_equal(y[18:21], [19, -20, 21])    # gravity
    np.testing.assert_array_equal(y[21:], [22, 23, -24, -25])  # height, command
    spec = mirror.make_spec(perm, sign)
    obs = {"proprio": jnp.asarray(np.stack([x, 2 * x]))[None], "lidar":
           jnp.asarray([[[1.0, 2.0, 3.0]]]), "lidar_mask": jnp.asarray([[True]])}
    mo = mirror.mirror_obs(spec, obs)
    np.testing.assert_array_equal(mo["proprio"][0, 1], 2 * y)
    np.testing.assert_array_equal(mo["lidar"], [[[1.0, -2.0, 3.0]]])
    assert mo["lidar_mask"] is obs["lidar_mask"]
    back = mirror.mirror_obs(spec, mo)  # an involution
    np.testing.assert_array_equal(back["proprio"], obs["proprio"])
    np.testing.assert_array_equal(mirror.mirror_action(spec, jnp.asarray([1.0, 2.0, 3.0])),
                                  [-2.0, -1.0, 3.0])


def test_unpaired_or_asymmetric_joints_fail_clearly():
    with pytest.raises(ValueError, match="no mirror partner 'right_knee'"):
        mirror.joint_mirror(["left_knee"], np.array([[0.0, 1.0, 0.0]]))
    with pytest.raises(ValueError, match="not mirror-symmetric"):
        mirror.joint_mirror(["left_a", "right_a"],
                            np.array([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0]]))


def test_mirror_loss_by_hand():
    spec = mirror.make_spec(np.array([1, 0]), np.array([1.0, -1.0]))
    mean = jnp.asarray([[[1.0, 2.0], [0.0, 0.0]]])          # [T=1, B=2, A=2]
    mean_m = jnp.asarray([[[2.0, -1.0], [1.0, 3.0]]])
    w = jnp.asarray([[1.0, 3.0]])
    # mirror(mean) = [[2, -1], [0, 0]]: env 0 agrees, env 1 is off by (1, 3): 0.5 (1 + 9) = 5
    loss = losses.mirror_loss(mean, mean_m, spec.action_perm, spec.action_sign, w)
    np.testing.assert_allclose(loss, (1.0 * 0.0 + 3.0 * 5.0) / 4.0, rtol=1e-6)


# -- the learner's symmetry loss on the toy CMDP ------------------------------------------

def _toy_learner(coef, agent_kw=None, **env_kw):
    import copy

    from configs import g1 as g1_configs
    from shc.agents import learner as learner_lib
    from shc.envs.toy import ToyEnv

    cfg = copy.deepcopy(g1_configs.get_config("toy"))
    with cfg.unlocked():
        cfg.agent.mirror_coef = coef
        cfg.agent.update(agent_kw or {})
        cfg.env.update(env_kw)
    env = ToyEnv(cfg.env)
    return env, learner_lib.make_learner(env, cfg)


def _asymmetry(learner, env, state, traj):
    """Mean of 0.5 |mean(mirror(o)) - M(mean(o))|^2 over the rollout's observations."""
    from shc.agents import normalizer as norm_lib

    nets, spec = learner.networks, env.mirror_spec()
    clip = float(learner.cfg.agent.obs_clip)
    obs_n = norm_lib.normalize(state.normalizer, traj["obs"], clip)
    obs_m = norm_lib.normalize(state.normalizer, mirror.mirror_obs(spec, traj["obs"]), clip)
    c0 = nets.init_carry((traj["first"].shape[1],))
    out, _ = nets.apply(state.params, obs_n, c0, traj["first"], critics=False)
    out_m, _ = nets.apply(state.params, obs_m, c0, traj["first"], critics=False)
    return float(losses.mirror_loss(out["mean"], out_m["mean"], spec.action_perm,
                                    spec.action_sign))


def test_rollout_carries_the_gru_along_the_mirrored_episode():
    import jax

    from shc.agents import normalizer as norm_lib

    env, learner = _toy_learner(1.0, episode_length=6)  # time-outs inside the unroll
    assert learner.networks.has_lidar
    state = learner.init(jax.random.PRNGKey(0))
    ts = learner.train_step
    traj, new_ro, _ = ts.collect(state, ts.env_params)
    assert float(np.max(traj["first"][1:])) == 1.0
    spec = env.mirror_spec()
    obs_m = norm_lib.normalize(state.normalizer, mirror.mirror_obs(spec, traj["obs"]),
                               float(learner.cfg.agent.obs_clip))
    _, carry = learner.networks.apply(state.params, obs_m, state.rollout.carry_mirror,
                                      traj["first"], critics=False)
    np.testing.assert_allclose(np.asarray(new_ro.carry_mirror["gru"]),
                               np.asarray(carry["gru"]), atol=1e-5)
    # ... and not the carry of the unmirrored episode
    assert np.abs(np.asarray(new_ro.carry_mirror["gru"]) - np.asarray(new_ro.carry["gru"])
                  ).max() > 1e-3
    state, m = ts(state)
    assert np.isfinite(float(m["loss/mirror"]))


def test_mirror_stride_takes_every_kth_row_of_envs():
    """mirror_stride = 2: the rollout carries the mirrored GRU for the envs of rows 0, 2,
    4, ... only (as the full run does for them; the others keep their initial carry), and
    the loss is the asymmetry over those envs (at learning rate 0, so that every
    minibatch sees the same parameters: the mean over minibatches is the mean over
    the envs, each of which is in one minibatch per epoch)."""
    import jax

    kw = dict(learning_rate=0.0)
    env, full = _toy_learner(1.0, agent_kw=kw, episode_length=6)
    _, half = _toy_learner(1.0, agent_kw=dict(kw, mirror_stride=2), episode_length=6)
    B, M = int(full.cfg.train.num_envs), int(full.cfg.agent.num_minibatches)
    rows = np.arange(B) // M
    sub, rest = np.nonzero(rows % 2 == 0)[0], np.nonzero(rows % 2 == 1)[0]
    out = {}
    for name, lrn, envs in (("full", full, np.arange(B)), ("half", half, sub)):
        state = lrn.init(jax.random.PRNGKey(0))
        traj, ro, _ = lrn.train_step.collect(state, lrn.train_step.env_params)
        want = _asymmetry(lrn, env, state, jax.tree.map(lambda x: x[:, envs], traj))
        _, m = lrn.train_step(state)  # (donates state)
        out[name] = (np.asarray(ro.carry_mirror["gru"]), float(m["loss/mirror"]), want)
    (c_full, loss_full, want_full), (c_half, loss_half, want_half) = out["full"], out["half"]
    np.testing.assert_allclose(c_half[sub], c_full[sub], atol=1e-6)
    np.testing.assert_array_equal(c_half[rest], 0.0)
    assert np.abs(c_full[rest]).max() > 1e-3
    assert loss_full == pytest.approx(want_full, rel=1e-4)
    assert loss_half == pytest.approx(want_half, rel=1e-4)
    assert abs(loss_half - loss_full) > 1e-3 * loss_full  # a different set of envs
    with pytest.raises(ValueError, match="mirror_stride=3 must divide the rows"):
        _toy_learner(1.0, agent_kw=dict(mirror_stride=3))
    with pytest.raises(ValueError, match="mirror_stride=0 must be a whole number"):
        _toy_learner(1.0, agent_kw=dict(mirror_stride=0))


def test_symmetry_loss_makes_the_policy_mirror_symmetric():
    """The toy's hazard offset makes one detour shorter: without the loss the policy
    learns a side; with it its actions stay (close to) the mirror of the mirrored ones."""
    import jax

    asym = {}
    for coef in (0.0, 10.0):
        env, learner = _toy_learner(coef)
        state = learner.init(jax.random.PRNGKey(0))
        for _ in range(25):
            state, m = learner.train_step(state)
        traj, _, _ = learner.train_step.collect(state, learner.train_step.env_params)
        asym[coef] = _asymmetry(learner, env, state, traj)
    assert asym[10.0] < 0.1 * asym[0.0], asym


def test_mirror_coef_needs_an_env_with_a_mirror():
    from configs import g1 as g1_configs
    from shc.agents import learner as learner_lib
    from shc.envs.toy import ToyEnv

    class NoMirror:
        def __init__(self, env):
            self._env = env

        def __getattr__(self, name):
            if name == "mirror_spec":
                raise AttributeError(name)
            return getattr(self._env, name)

    cfg = g1_configs.get_config("toy")
    with cfg.unlocked():
        cfg.agent.mirror_coef = 0.5
    with pytest.raises(ValueError, match="mirror_coef=0.5 needs an env with a left-right"):
        learner_lib.make_learner(NoMirror(ToyEnv(cfg.env)), cfg)
    with cfg.unlocked():
        cfg.agent.mirror_coef = -1.0
    with pytest.raises(ValueError, match="must be >= 0"):
        learner_lib.make_learner(ToyEnv(cfg.env), cfg)
