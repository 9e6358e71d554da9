"""Metrics, scripted references and the evaluation sweep (CPU, tiny settings)."""

import dataclasses
import json
import os
import subprocess
import sys

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

from shc import evaluate, metrics, scripted
from shc.envs import geometry, nav, scenarios
from shc.envs import obstacles as obs_lib

DT = 0.02


# -------------------------------------------------------------------------- metrics
def _pillar_pass(k, lateral):
    """A trajectory far (2.8 m) from a box pillar, then k steps beside its side face at
    ``lateral`` m (D_obs from :mod:`shc.envs.geometry`), then far again."""
    o = obs_lib.empty((obs_lib.BOX,)).replace(
        pos=jnp.array([[0.0, 0.0, 0.75]]), size=jnp.array([[0.5, 0.2, 0.75]]),
        active=jnp.array([True]))
    far = np.stack([np.linspace(-3, 3, 10), np.full(10, 3.0)], -1)
    near = np.stack([np.linspace(-0.4, 0.4, k), np.full(k, 0.2 + lateral)], -1)
    xy = np.concatenate([far, near, far[::-1]], 0)
    d = jax.jit(jax.vmap(lambda p: jnp.min(geometry.segment_distance(
        p, jnp.asarray(0.0), jnp.asarray(1.3), o)[0])))(jnp.asarray(xy, jnp.float32))
    return np.asarray(d), xy


def test_time_in_unsafe_and_uncomfortable_space_by_hand():
    k = 7
    d, xy = _pillar_pass(k, 0.5)
    alive = np.ones(len(d), bool)
    np.testing.assert_allclose(d[10:10 + k], 0.5, atol=1e-5)
    assert np.isclose(metrics.time_unsafe(d, alive, DT), k * DT, rtol=1e-6)
    assert float(metrics.time_uncomfortable(d, alive, DT)) == 0.0
    assert float(metrics.min_d_obs(d, alive)) == pytest.approx(0.5, abs=1e-5)

    k2 = 5
    d2, _ = _pillar_pass(k2, 0.9)
    alive2 = np.ones(len(d2), bool)
    np.testing.assert_allclose(d2[10:10 + k2], 0.9, atol=1e-5)
    assert float(metrics.time_unsafe(d2, alive2, DT)) == 0.0
    assert np.isclose(metrics.time_uncomfortable(d2, alive2, DT), k2 * DT, rtol=1e-6)

    # Band edges: 0.6 is uncomfortable (not unsafe), 1.2 is neither.
    edge = np.array([0.59, 0.6, 1.19, 1.2, 5.0])
    ones = np.ones(5, bool)
    assert np.isclose(metrics.time_unsafe(edge, ones, DT), DT)
    assert np.isclose(metrics.time_uncomfortable(edge, ones, DT), 2 * DT)
    # Steps after the episode ended do not count.
    d = np.full(10, 0.5)
    alive = np.arange(10) < 4
    assert np.isclose(metrics.time_unsafe(d, alive, DT), 4 * DT)


def test_path_speed_time_and_comfort_by_hand():
    T = 50
    t = np.arange(1, T + 1) * DT
    a = 0.5  # constant acceleration along x from rest at x = 0
    x = 0.5 * a * t ** 2
    xy = np.stack([x, np.zeros(T)], -1)
    vel = np.stack([a * t, np.zeros(T), np.zeros(T)], -1)
    alive = np.ones(T, bool)
    assert np.isclose(metrics.path_length(xy, alive, start_xy=np.zeros(2)), x[-1], rtol=1e-5)
    assert np.isclose(metrics.mean_speed(xy, alive, DT, start_xy=np.zeros(2)), x[-1] / (T * DT),
                      rtol=1e-5)
    assert np.isclose(metrics.accel_rms(vel, alive, DT), a, rtol=1e-4)
    assert float(metrics.jerk_rms(vel, alive, DT)) < 1e-2
    assert np.isclose(metrics.episode_time(alive, DT), T * DT)
    assert np.isclose(metrics.time_to_goal(alive, True, DT), T * DT)
    assert np.isnan(metrics.time_to_goal(alive, False, DT))
    # Padding after the end is ignored.
    alive2 = np.arange(T) < 20
    xy2 = xy.copy()
    xy2[20:] = 99.0
    assert np.isclose(metrics.path_length(xy2, alive2, np.zeros(2)), x[19], rtol=1e-5)
    # Approach speed: D_obs shrinking 0.02 m per step (1 m/s), then growing again; only
    # steps within INTERACTION_RANGE (2.4 m) count.
    d = np.concatenate([3.0 - 0.02 * np.arange(60), 1.82 + 0.02 * np.arange(1, 21)])
    mean, mx = metrics.approach_speed(d, np.ones(len(d), bool), DT)
    assert np.isclose(mx, 1.0, rtol=1e-3)
    assert np.isclose(mean, 29 / 49, rtol=1e-3)  # 29 approaching steps in range, 20 leaving
    mean, mx = metrics.approach_speed(d, np.arange(len(d)) < 20, DT)  # never in range
    assert float(mean) == 0.0 and float(mx) == 0.0


def test_outcome_priorities():
    alive = np.array([1, 1, 1, 0], bool)
    z = np.zeros(4, bool)
    hit = np.array([0, 0, 1, 0], bool)
    late = np.array([0, 0, 0, 1], bool)  # after the end: ignored
    o = metrics.outcome(alive, hit, z, z)
    assert bool(o["success"]) and not bool(o["timeout"])
    o = metrics.outcome(alive, hit, hit, z)  # reached while colliding: a collision
    assert bool(o["collision"]) and not bool(o["success"])
    o = metrics.outcome(alive, late, z, late)
    assert bool(o["timeout"]) and not bool(o["success"]) and not bool(o["fall"])
    o = metrics.outcome(alive, z, z, hit)
    assert bool(o["fall"]) and sum(bool(v) for v in o.values()) == 1


def test_tracking_errors_by_hand():
    """Two commands (a change at t = 4), a 2-step settle window and a dead last step:
    only t = 2, 3 and 6 count. The other steps carry wild velocities that would show."""
    cmd = np.array([[0.5, 0.0, 0.2]] * 4 + [[1.0, 0.0, -0.5]] * 4)
    lin = np.full((8, 2), 9.0)
    yaw = np.full(8, 9.0)
    lin[2], yaw[2] = (0.2, 0.4), 0.5  # errors ||(0.3, -0.4)|| = 0.5 and 0.3
    lin[3], yaw[3] = (0.5, 0.0), 0.2  # 0 and 0
    lin[6], yaw[6] = (0.4, 0.8), 0.1  # ||(0.6, -0.8)|| = 1.0 and 0.6
    alive = np.arange(8) < 7  # t = 7 is after the episode ended
    e = metrics.tracking_errors(cmd, lin, yaw, alive, 2)
    assert int(e["tracked_steps"]) == 3 and e["tracked_steps"].dtype == jnp.int32
    assert float(e["lin_vel_error"]) == pytest.approx(0.5, abs=1e-6)  # (0.5 + 0 + 1) / 3
    assert float(e["yaw_rate_error"]) == pytest.approx(0.3, abs=1e-6)  # (0.3 + 0 + 0.6) / 3
    # settle 0: every running step counts.
    e0 = metrics.tracking_errors(cmd, lin, yaw, np.ones(8, bool), 0)
    assert int(e0["tracked_steps"]) == 8
    # The same under jit + vmap (as in the sweep), trial 1 with the last change at t = 6.
    cmd2 = cmd.copy()
    cmd2[6:] = (0.0, 0.0, 0.0)
    f = jax.jit(jax.vmap(lambda *a: metrics.tracking_errors(*a, 2)))
    eb = f(np.stack([cmd, cmd2]), np.stack([lin, lin]), np.stack([yaw, yaw]),
           np.stack([alive, alive]))
    np.testing.assert_array_equal(eb["tracked_steps"], [3, 2])  # trial 1: t = 2, 3
    np.testing.assert_allclose(eb["lin_vel_error"], [0.5, 0.25], atol=1e-6)
    np.testing.assert_allclose(eb["yaw_rate_error"], [0.3, 0.15], atol=1e-6)
    # No step counts (settle window longer than the run, or nothing ran): NaN, 0 steps.
    for e in (metrics.tracking_errors(cmd, lin, yaw, alive, 9),
              metrics.tracking_errors(cmd, lin, yaw, np.zeros(8, bool), 0)):
        assert np.isnan(e["lin_vel_error"]) and np.isnan(e["yaw_rate_error"])
        assert int(e["tracked_steps"]) == 0


# --------------------------------------------------------------- scripted references
# The scripted batch below, the layout test and the CLI test use the same scenarios,
# trial counts and seed, so they share compiled programs (in process, and through the
# persistent compilation cache with the CLI subprocess).
BATCH = dict(scenarios=["suspended", "ablation"], trials=12, ablation_runs=2, seed=7)


def _batch(scenarios=None, max_steps=None):
    b = BATCH
    return evaluate.make_batch(scenarios or b["scenarios"], b["trials"], b["ablation_runs"],
                               b["seed"], obs_lib.DEFAULT_SLOTS, DT, max_steps)


@pytest.fixture(scope="module")
def scripted_runs():
    """Both scripted planners on 12 suspended layouts (+ 2 ablation runs), full time limit."""
    batch = _batch()
    cfg = evaluate.default_env_config()
    out = {}
    for p in evaluate.scripted_policies("scripted"):
        traj, m = evaluate.run_policy(p, batch, goal_speed=0.8, env_cfg=cfg)
        sl = batch.slices["suspended"]
        out[p.planner] = (jax.tree.map(lambda x: x[sl], traj),
                          {k: v[sl] for k, v in m.items()})
    return out


def test_blind_walks_into_the_platform_and_potential_field_goes_around(scripted_runs):
    _, mb = scripted_runs["blind"]
    assert np.all(mb["collision"]) and not np.any(mb["success"])
    traj, mp = scripted_runs["potential_field"]
    assert mp["success"].mean() >= 0.8 and not np.any(mp["collision"])
    assert np.all(mp["min_d_obs"] > scripted.default_config().body_radius)
    ok = mp["success"]
    assert np.all(mp["time_to_goal"][ok] > 5.0 / 1.0)  # >= 5 m at <= 1 m/s
    assert np.all(mp["path_length"][ok] > 5.0)
    assert np.all(mp["mean_speed"][ok] <= 1.0 + 1e-4)
    # The episode ended on the goal and stayed ended: frozen position, no alive steps after.
    i = int(np.flatnonzero(ok)[0])
    alive = traj.alive[i]
    last = int(np.flatnonzero(alive)[-1])
    assert not alive[last + 1:].any()
    np.testing.assert_allclose(traj.xy[i, last:], np.broadcast_to(traj.xy[i, last],
                                                                    traj.xy[i, last:].shape))
    assert bool(traj.reached[i, last])


def _capsules(pos, vel=None):
    """Two capsule slots (r 0.25, half length 0.6) at ``pos`` [2, 3], both active."""
    o = obs_lib.empty((obs_lib.CAPSULE, obs_lib.CAPSULE))
    return o.replace(pos=jnp.asarray(pos, jnp.float32), active=jnp.ones(2, bool),
                     size=jnp.array([[0.25, 0.6, 0.0], [0.25, 0.6, 0.0]]),
                     vel=jnp.zeros((2, 3)) if vel is None else jnp.asarray(vel, jnp.float32))


def _plan(o, pos, vel, dt=DT):
    cfg = scripted.default_config()
    v, _, _ = scripted.plan_velocity("potential_field", cfg, jnp.asarray(pos, jnp.float32),
                                     jnp.float32(0.0), jnp.asarray(vel, jnp.float32),
                                     jnp.array([5.0, 0.0]), o, 1.0, (0.0, 1.3), dt,
                                     scripted.init_memory(o))
    return np.asarray(v), cfg


def test_potential_field_filter_holds_inside_the_safe_distance():
    """The CBF filter comes after the speed cap: (v - v_obs) . eta >= -gamma (D - safe)
    holds for a capsule 0.30 m to the side (inside safe_distance 0.45) while moving at
    max_speed past it (a speed clip after the filter shrank the normal part: 0.29 < 0.30);
    the second capsule is far and static."""
    o = _capsules([[0.0, 0.55, 0.6], [30.0, 30.0, 0.6]])
    v, cfg = _plan(o, [0.0, 0.0], [1.0, 0.0])
    d = 0.55 - 0.25  # axis to capsule surface, horizontally
    need = cfg.cbf_gamma * (cfg.safe_distance - d)  # away from it, along -y
    assert -v[1] >= need - 1e-6, (v, need)


def test_potential_field_look_ahead_is_for_moving_obstacles_only():
    """A static capsule's repulsion is the same whether or not some other obstacle,
    30 m away, moves (one global 'moving' flag counted every static slot twice)."""
    near = [1.0, 0.3, 0.6]
    still = _capsules([near, [30.0, 30.0, 0.6]])
    far_moving = _capsules([near, [30.0, 30.0, 0.6]], vel=[[0, 0, 0], [0.5, 0, 0]])
    a, _ = _plan(still, [0.0, 0.0], [0.0, 0.0], dt=1.0)  # dt 1 s: no acceleration cap
    b, _ = _plan(far_moving, [0.0, 0.0], [0.0, 0.0], dt=1.0)
    np.testing.assert_allclose(a, b, atol=1e-6)
    # ... and a capsule coming at the robot does add its look-ahead repulsion
    coming = _capsules([near, [30.0, 30.0, 0.6]], vel=[[-0.5, 0, 0], [0, 0, 0]])
    c, _ = _plan(coming, [0.0, 0.0], [0.0, 0.0], dt=1.0)
    assert not np.allclose(a, c, atol=1e-3)


def test_unknown_planner_fails_clearly():
    with pytest.raises(ValueError, match=r"unknown scripted planner 'teleport'.*blind"):
        evaluate.make_kinematic_sweep("teleport", scripted.default_config(), 10, dt=DT)


# --------------------------------------------------------------------- MJX sweep
def test_mjx_sweep_zero_action_policy(g1_env):
    """The MJX sweep (one jit: vmap over trials of a scan over steps) with a zero-action
    policy: shapes, finite metrics, time-limit and termination freezing."""
    lay = scenarios.make_layouts("suspended", scenarios.trial_keys("suspended", 0, 2))
    # Trial 1: a box around the start: the robot touches it on the first step.
    o = lay.obstacles
    o = o.replace(pos=o.pos.at[1, 1].set(jnp.array([lay.start[1, 0], lay.start[1, 1], 0.6])),
                  size=o.size.at[1, 1].set(jnp.array([0.3, 0.3, 0.6])),
                  yaw=o.yaw.at[1, 1].set(0.0), active=o.active.at[1, 1].set(True))
    lay = lay.replace(obstacles=o)

    def policy_fn(params, carry, obs):
        return jnp.zeros(g1_env.action_size) * params["scale"], carry + 1

    sweep = evaluate.make_mjx_sweep(g1_env, policy_fn, 4)
    p = evaluate.eval_params(g1_env)
    keys = jax.random.split(jax.random.PRNGKey(0), 2)
    traj, m = jax.device_get(sweep(p, {"scale": jnp.float32(1.0)}, jnp.zeros(()), lay, keys,
                                   jnp.array([3, 4])))
    assert traj.d_obs.shape == (2, 4) and traj.xy.shape == (2, 4, 2)
    assert traj.vel.shape == (2, 4, 3)
    np.testing.assert_array_equal(traj.alive, [[1, 1, 1, 0], [1, 0, 0, 0]])
    for k in metrics.METRIC_NAMES:
        assert m[k].shape == (2,)
    # Trial 0: ran into its 3-step limit (a time-out), frozen afterwards.
    assert bool(m["timeout"][0]) and not bool(m["collision"][0])
    np.testing.assert_allclose(traj.xy[0, 3], traj.xy[0, 2])
    assert np.isclose(m["episode_time"][0], 3 * g1_env.cfg.ctrl_dt)
    np.testing.assert_allclose(traj.xy[0, 0], lay.start[0, :2], atol=0.05)
    assert 1.5 < m["min_d_obs"][0] < 4.0  # the platform, 2.5-3.5 m ahead (centre)
    # Trial 1: collision on the first step, then frozen.
    assert bool(m["collision"][1]) and not bool(m["success"][1])
    np.testing.assert_allclose(traj.xy[1, 1:], np.broadcast_to(traj.xy[1, 0], (3, 2)))
    assert m["time_unsafe"][1] == pytest.approx(g1_env.cfg.ctrl_dt)
    for k in ("time_unsafe", "time_uncomfortable", "path_length", "mean_speed", "accel_rms"):
        assert np.all(np.isfinite(m[k])), k


# ------------------------------------------------------------ gait check (joystick)
def test_body_velocity_agrees_with_mujoco(g1_env):
    """``nav.body_velocity`` (and the yaw rate ``qvel[5]`` the gait check records) against
    ``mj_objectVelocity`` of the pelvis in its own frame. mjOBJ_XBODY is the body frame
    at the body origin (the free joint's anchor); mjOBJ_BODY would be the inertial frame
    at the centre of mass, another point and orientation."""
    m = g1_env.mj_model
    pelvis = g1_env.info.pelvis_body_id
    assert m.jnt_type[0] == mujoco.mjtJoint.mjJNT_FREE and m.jnt_bodyid[0] == pelvis
    rng = np.random.default_rng(0)
    d = mujoco.MjData(m)
    res = np.zeros(6)
    qpos, qvel, ref = [], [], []
    for _ in range(3):
        d.qpos[:] = g1_env.info.default_qpos
        q = rng.normal(size=4)
        d.qpos[3:7] = q / np.linalg.norm(q)
        d.qvel[:] = rng.normal(size=m.nv)
        mujoco.mj_forward(m, d)
        mujoco.mj_objectVelocity(m, d, mujoco.mjtObj.mjOBJ_XBODY, pelvis, res, 1)
        qpos.append(d.qpos.copy())
        qvel.append(d.qvel.copy())
        ref.append(res.copy())  # [angular (3), linear (3)], body frame
    qpos, qvel, ref = np.array(qpos), np.array(qvel), np.array(ref)
    v = np.asarray(jax.vmap(nav.body_velocity)(jnp.asarray(qpos, jnp.float32),
                                               jnp.asarray(qvel, jnp.float32)))
    np.testing.assert_allclose(v, ref[:, 3:], atol=1e-5)
    assert np.abs(v - qvel[:, :3]).max() > 0.1  # a rotated frame, not the world's
    np.testing.assert_allclose(qvel[:, 3:6], ref[:, :3], atol=1e-9)  # yaw rate = qvel[5]


def test_joystick_layouts_and_keys():
    keys = scenarios.joystick_keys(0, 4)
    np.testing.assert_array_equal(keys, scenarios.joystick_keys(0, 4))
    np.testing.assert_array_equal(keys[:2], scenarios.joystick_keys(0, 2))
    other = np.asarray(scenarios.joystick_keys(1, 4))
    assert not np.any(np.all(np.asarray(keys) == other, -1))
    assert len({tuple(k) for k in np.asarray(keys).tolist()}) == 4
    # A stream of its own: not the keys of any scenario's trials.
    scen_keys = np.asarray(scenarios.trial_keys("suspended", 0, 4))
    assert not np.any(np.all(np.asarray(keys) == scen_keys, -1))
    lay = jax.vmap(scenarios.joystick_layout)(keys)
    assert not np.any(lay.obstacles.active)
    assert lay.obstacles.active.shape == (4, len(obs_lib.DEFAULT_SLOTS))
    assert np.all(lay.joystick)
    np.testing.assert_array_equal(lay.start[:, :2], 0.0)
    yaw = np.asarray(lay.start[:, 2])
    assert np.all(np.abs(yaw) <= np.pi) and len(set(yaw.tolist())) == 4
    np.testing.assert_array_equal(lay.goal, 0.0)
    lay2 = jax.vmap(scenarios.joystick_layout)(keys)
    np.testing.assert_array_equal(lay2.start, lay.start)
    small = scenarios.joystick_layout(keys[0], (obs_lib.BOX, obs_lib.CAPSULE))
    assert small.obstacles.kind.tolist() == [obs_lib.BOX, obs_lib.CAPSULE]
    assert not np.any(small.obstacles.active) and bool(small.joystick)


def _zero_policy(name="zero"):
    """An MJX policy holding the default pose (zero action), in the default G1 env."""
    def policy_fn(params, carry, obs):
        return jnp.zeros(nav.NU) * params["scale"], carry + 1

    return evaluate.Policy(name=name, kind="mjx", policy_fn=policy_fn,
                           params={"scale": jnp.float32(1.0)}, init_carry=jnp.zeros(()),
                           env_cfg=evaluate.default_env_config(), source="test")


def _zero_action_reference(env, yaw, num_steps):
    """C MuJoCo rollout of the zero action from the env's reset pose (nominal params):
    the pelvis body-frame xy velocity and yaw rate after each control step [T, 3]."""
    m = env.mj_model
    d, probe = mujoco.MjData(m), mujoco.MjData(m)
    d.qpos[:] = env.info.default_qpos
    d.qpos[3:7] = (np.cos(yaw / 2), 0.0, 0.0, np.sin(yaw / 2))
    d.ctrl[:] = env.info.default_qpos[7:]
    d.mocap_pos[:] = np.asarray(obs_lib.parked_pos(obs_lib.empty(env.slot_kinds)))
    res, out = np.zeros(6), []
    for _ in range(num_steps):
        for _ in range(env.n_substeps):
            mujoco.mj_step(m, d)
        probe.qpos[:], probe.qvel[:], probe.mocap_pos[:] = d.qpos, d.qvel, d.mocap_pos
        mujoco.mj_forward(m, probe)
        mujoco.mj_objectVelocity(m, probe, mujoco.mjtObj.mjOBJ_XBODY,
                                 env.info.pelvis_body_id, res, 1)
        out.append((res[3], res[4], res[2]))
    return np.array(out)


def test_joystick_gait_check_end_to_end(g1_env, monkeypatch, tmp_path):
    """``evaluate(..., [], joystick_trials=2)`` with a zero-action MJX policy (the one G1
    compile of these tests): 15-step episodes, 5 settle steps, commands either zero or
    (0.5, 0, 0.3) (the env's ranges narrowed), errors against a C MuJoCo rollout."""
    monkeypatch.setattr(scenarios, "JOYSTICK_TIME_S", 0.3)
    monkeypatch.setattr(evaluate, "JOYSTICK_SETTLE_S", 0.1)
    base_params = evaluate.eval_params
    monkeypatch.setattr(evaluate, "eval_params", lambda env, *a, **k: base_params(
        env, *a, **k).replace(cmd_lin_x=jnp.array([0.5, 0.5]), cmd_lin_y=jnp.zeros(2),
                              cmd_yaw=jnp.array([0.3, 0.3]), cmd_zero_prob=jnp.array(0.5)))
    logs = []
    seed = 1  # draws a zero command for one trial and (0.5, 0, 0.3) for the other
    out = evaluate.evaluate([_zero_policy()] + evaluate.scripted_policies("blind"), [],
                            joystick_trials=2, seed=seed, out_dir=str(tmp_path), log=logs.append)
    assert any("zero: 2 joystick trials x 15 steps" in s for s in logs)
    st = out["settings"]
    assert st["scenarios"] == [] and st["max_steps"] == {} and st["joystick_trials"] == 2
    assert st["joystick_time_s"] == 0.3 and st["joystick_settle_s"] == 0.1
    assert out["scenarios"] == {} and out["plots"] == []
    assert out["results"]["scripted-blind"] == {}  # scripted planners do not walk
    joy = out["results"]["zero"]["joystick"]
    sm, trials = joy["summary"], joy["trials"]
    assert set(out["results"]["zero"]) == {"joystick"}
    assert len(trials) == 2 and all(set(t) == set(evaluate.JOYSTICK_METRICS) for t in trials)
    assert sm["trials"] == 2 and 0.0 <= sm["fall_rate"] <= 1.0
    assert sm["fall_rate"] == 0.0 and sm["diverged_rate"] == 0.0  # 0.3 s standing
    for t in trials:
        assert not t["fall"] and not t["diverged"]
        assert t["episode_time"] == pytest.approx(0.3, abs=1e-6)
        assert t["tracked_steps"] == 10  # steps 5..14
    speeds = [t["command_speed"] for t in trials]
    assert sorted(speeds) == pytest.approx([0.0, 0.5], abs=1e-6), speeds
    # Reference: the same zero-action rollout in C MuJoCo from each trial's heading; a
    # zero-action policy moves the same whatever the command.
    yaws = np.asarray(jax.vmap(scenarios.joystick_layout)(
        scenarios.joystick_keys(seed, 2)).start[:, 2])
    for t, yaw in zip(trials, yaws):
        ref = _zero_action_reference(g1_env, float(yaw), 15)[5:]
        cmd = np.array([0.5, 0.0, 0.3]) if t["command_speed"] > 0.25 else np.zeros(3)
        np.testing.assert_allclose([t["end_cmd_x"], t["end_cmd_y"], t["end_cmd_yaw"]], cmd,
                                   atol=1e-6)
        lin_ref = np.linalg.norm(cmd[:2] - ref[:, :2], axis=-1).mean()
        yaw_ref = np.abs(cmd[2] - ref[:, 2]).mean()
        assert t["lin_vel_error"] == pytest.approx(lin_ref, abs=2e-3)
        assert t["yaw_rate_error"] == pytest.approx(yaw_ref, abs=2e-3)
        if not cmd.any():  # standing still on a zero command: small errors
            assert t["lin_vel_error"] < 0.25 and t["yaw_rate_error"] < 0.05
    assert sm["lin_vel_error"]["mean"] == pytest.approx(
        np.mean([t["lin_vel_error"] for t in trials]), rel=1e-5)
    assert sm["command_speed"]["mean"] == pytest.approx(0.25, abs=1e-6)
    md = out["markdown"]
    assert md.startswith("### Gait: flat-ground joystick episodes (2 x")
    assert "Success rates" not in md and "### Details" not in md
    row = next(line for line in md.splitlines() if line.startswith("| zero |"))
    assert row.startswith("| zero | 0% | 0.3 | ")
    assert f"| {sm['lin_vel_error']['mean']:.2f} |" in row and row.endswith("| 0.25 |")
    assert "scripted-blind" not in md
    res = json.loads((tmp_path / "results.json").read_text())
    assert res["results"]["zero"]["joystick"]["summary"] == sm
    assert (tmp_path / "results.md").read_text() == md
    assert not list(tmp_path.glob("*.png"))


def test_command_grid_holds_each_command_against_c_mujoco(g1_env):
    """``bench.command_grid``: one trial per fixed command (15 steps, 5 settle steps) of
    the zero-action policy; the env gives exactly the pinned command every step (checked
    inside ``run_grid``), and errors and mean velocities match a C MuJoCo rollout."""
    from bench import command_grid

    cmds = command_grid.grid_commands([0.5, -0.3], [0.0, 0.2], [0.4])
    np.testing.assert_allclose(cmds, [[0.5, 0.0, 0.4], [0.5, 0.2, 0.4],
                                      [-0.3, 0.0, 0.4], [-0.3, 0.2, 0.4]], atol=1e-7)
    m = command_grid.run_grid(_zero_policy(), cmds[[0, 3]], seconds=0.3, seed=2, settle_s=0.1)
    yaws = np.asarray(jax.vmap(scenarios.joystick_layout)(
        scenarios.joystick_keys(2, 2)).start[:, 2])
    for i, (cmd, yaw) in enumerate(zip(cmds[[0, 3]], yaws)):
        ref = _zero_action_reference(g1_env, float(yaw), 15)[5:]
        assert not m["fall"][i] and not m["diverged"][i]
        assert m["episode_time"][i] == pytest.approx(0.3, abs=1e-6)
        assert m["tracked_steps"][i] == 10
        assert m["lin_vel_error"][i] == pytest.approx(
            np.linalg.norm(cmd[:2] - ref[:, :2], axis=-1).mean(), abs=2e-3)
        assert m["yaw_rate_error"][i] == pytest.approx(np.abs(cmd[2] - ref[:, 2]).mean(),
                                                       abs=2e-3)
        np.testing.assert_allclose([m["mean_vx"][i], m["mean_vy"][i], m["mean_yaw_rate"][i]],
                                   ref.mean(0), atol=2e-3)
    md = command_grid.markdown(cmds[[0, 3]], m, 0.3).splitlines()
    assert len(md) == 4 and md[2].startswith("| +0.50 | +0.00 | +0.40 | no | 0.3 | ")
    assert md[3].startswith("| -0.30 | +0.20 | +0.40 | no | 0.3 | ")
    with pytest.raises(evaluate.ArgumentError, match="commands must be"):
        command_grid.run_grid(_zero_policy(), np.zeros((2, 2)), seconds=0.3)
    with pytest.raises(evaluate.ArgumentError, match="numbers"):
        command_grid._floats("0.5,fast")


def test_gait_table_lists_the_commands_of_the_falls():
    def trial(fall, cmd):
        return dict(fall=fall, diverged=False, episode_time=3.0, lin_vel_error=0.3,
                    yaw_rate_error=0.2, tracked_steps=100, command_speed=0.5,
                    end_cmd_x=cmd[0], end_cmd_y=cmd[1], end_cmd_yaw=cmd[2])

    trials = [trial(True, (-0.47, 0.36, -0.72)), trial(False, (0.5, 0.0, 0.1)),
              trial(True, (-0.561, -0.44, 0.44))]
    sm = evaluate.summarize_joystick({k: np.array([t[k] for t in trials])
                                      for k in evaluate.JOYSTICK_METRICS})
    out = {"settings": {"scenarios": [], "joystick_trials": 3, "joystick_time_s": 20.0,
                        "joystick_settle_s": 1.0},
           "results": {"pol": {"joystick": {"summary": sm, "trials": trials}},
                       "steady": {"joystick": {"summary": sm, "trials": trials[1:2]}}}}
    md = evaluate.markdown_tables(out)
    assert "| pol | 67% |" in md
    assert ("pol: commands (vx m/s, vy m/s, yaw rate rad/s) at the falls: "
            "(-0.47, +0.36, -0.72), (-0.56, -0.44, +0.44)") in md
    assert "steady: commands" not in md  # no fall, no line


def test_tables_put_the_papers_numbers_beside_ours():
    # Two made-up trials per scenario: our column shows their success rate; the paper's
    # Table II / III numbers follow as "paper: <method>" columns and rows.
    def m(success, unsafe):
        ms = {k: np.zeros(2) for k in metrics.METRIC_NAMES}
        ms["success"], ms["time_unsafe"] = np.array(success, float), np.array(unsafe, float)
        return evaluate.summarize(ms)

    scs = ["suspended", "narrow", "cluttered", "dynamic", "ablation"]
    out = {"settings": {"scenarios": scs, "trials": 2, "ablation_runs": 2},
           "results": {"ours": {s: {"summary": m([1, 0], [0.5, 1.5])} for s in scs}}}
    md = evaluate.markdown_tables(out)
    assert ("| Scenario | ours | paper: PPO-RewardShaping | paper: P3O | paper: P3O-CBF |"
            in md)
    assert "| (a) Suspended Obstacle | 50% | 20% | 90% | 83% |" in md
    assert "| (b) Narrow Passage | 50% | 0% | 33% | 60% |" in md
    assert "| (c) Cluttered Static Course | 50% | 93% | 100% | 100% |" in md
    assert "| (d) Dynamic Agents | 50% | 56% | 70% | 86% |" in md
    assert "| ours | 1.00 ± 0.50 s | 0.00 ± 0.00 s | 50% |" in md
    assert "| paper: PPO-RewardShaping | 1.7 s | 3.4 s | n/a |" in md
    assert "| paper: P3O | 1.2 s | 3.1 s | n/a |" in md
    assert "| paper: P3O-CBF | 0.8 s | 2.2 s | n/a |" in md


def test_joystick_arguments_fail_clearly():
    with pytest.raises(ValueError, match="nothing to evaluate: no scenario and no joystick"):
        evaluate.evaluate([_zero_policy()], [])
    with pytest.raises(ValueError, match="joystick trials need a checkpoint policy"):
        evaluate.evaluate(evaluate.scripted_policies(), ["suspended"], joystick_trials=2)
    with pytest.raises(ValueError, match="joystick trials need a checkpoint policy"):
        evaluate.evaluate(evaluate.scripted_policies("blind"), [], joystick_trials=1)
    with pytest.raises(ValueError, match="joystick trials must be >= 0"):
        evaluate.evaluate([_zero_policy()], [], joystick_trials=-1)
    assert evaluate.parse_scenarios(" none ") == []
    with pytest.raises(ValueError, match="unknown scenario 'none'"):
        evaluate.parse_scenarios("none,suspended")
    args = evaluate.build_parser().parse_args(["--scenarios", "none", "--joystick", "3"])
    assert args.joystick == 3 and evaluate.parse_scenarios(args.scenarios) == []
    assert evaluate.build_parser().parse_args([]).joystick == 0
    # the CLI prints them as errors, not tracebacks
    with pytest.raises(SystemExit, match="error: joystick trials need a checkpoint policy"):
        evaluate.main(["--policy", "blind", "--scenarios", "none", "--joystick", "2"])


# ---------------------------------------------------------------- driver and CLI
def test_same_seed_same_layouts_for_every_policy():
    a = _batch()
    b = _batch(scenarios=a.scenarios[::-1])
    for s in a.scenarios:
        for x, y in zip(jax.tree.leaves(a.layouts), jax.tree.leaves(b.layouts)):
            np.testing.assert_array_equal(np.asarray(x)[a.slices[s]], np.asarray(y)[b.slices[s]])
    np.testing.assert_array_equal(a.keys[a.slices["ablation"]], b.keys[b.slices["ablation"]])
    assert a.limits.tolist() == [1000] * 14 and a.num_steps == 1000
    c = _batch(max_steps=40)
    assert c.limits.tolist() == [40] * 14 and c.num_steps == 40


def test_env_config_from_checkpoint_json(tmp_path):
    cfg = {"env": {"goal_radius": 0.7, "slots": ["box"] * 6 + ["capsule"] * 6 +
                   ["cylinder"] * 2 + ["sphere"] * 2, "layout": {"joystick_prob": 0.0},
                   "lidar": {"enabled": False, "num_points": 7}},
           "agent": {"algo": "p3o"}}
    (tmp_path / "config.json").write_text(json.dumps(cfg))
    (tmp_path / "policy").mkdir()
    for d in (tmp_path, tmp_path / "policy"):
        c = evaluate.load_env_config(str(d))
        assert c.goal_radius == 0.7 and c.layout.joystick_prob == 0.0
        assert c.layout.goal_distance == (4.0, 7.0)  # defaults fill what is missing
        assert isinstance(c.slots, tuple) and c.lidar.num_points == 7
        assert evaluate.slot_kinds_of(c) == obs_lib.DEFAULT_SLOTS
    c = evaluate.eval_env_config(c, 1250)
    assert c.episode_length == 1251


def test_cli_bad_arguments_fail_clearly():
    with pytest.raises(SystemExit, match="unknown scenario 'stairs'"):
        evaluate.main(["--policy", "scripted", "--scenarios", "suspended,stairs"])
    with pytest.raises(SystemExit, match="nothing to evaluate"):
        evaluate.main(["--scenarios", "suspended"])
    for extra, msg in ((["--scenarios", "narrow,narrow"], "scenarios must be unique"),
                       (["--scenarios", "narrow", "--trials", "0"], "trials per scenario"),
                       (["--scenarios", "ablation", "--ablation-runs", "0"], "ablation runs"),
                       (["--scenarios", "narrow", "--max-steps", "0"], "max steps must be"),
                       (["--scenarios", "narrow", "--num-devices", "999"],
                        "--num-devices: num_devices=999 but only"),
                       (["--scenarios", "narrow", "--goal-speed", "0"], "goal speed must be"),
                       (["--scenarios", "narrow", "--goal-speed", "nan"], "goal speed must be"),
                       (["--scenarios", "narrow", "--plot-trials", "-1"], "plot trials must"),
                       (["--scenarios", ","], "--scenarios ',' names no scenario"),
                       (["--scenarios", "narrow", "--joystick-seconds", "5"],
                        "a joystick episode length needs joystick trials")):
        with pytest.raises(SystemExit, match=f"error: {msg}"):
            evaluate.main(["--policy", "blind"] + extra)
    # a checkpoint named like a scripted reference clashes (it silently replaced it)
    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    loco = os.path.join(root, "training", "locomotion", "policy")
    with pytest.raises(SystemExit, match="policy names must be unique"):
        evaluate.main(["--checkpoint", f"scripted-blind={loco}", "--policy", "scripted",
                       "--scenarios", "narrow"])
    # policies of another control rate than the sweep's are refused (their step limits
    # and times would be those of the first policy's rate)
    fast = _zero_policy("fast")
    fast.env_cfg.unlock()
    fast.env_cfg.ctrl_dt = 0.04
    with pytest.raises(ValueError, match="policy fast: its env steps every 0.04 s"):
        evaluate.evaluate([_zero_policy(), fast], ["narrow"], trials=1)


def test_outputs_are_replaced_whole_and_record_what_ran(tmp_path):
    """results.json records the episode limit that ran (--max-steps), joystick lengths in
    whole control steps; --plot-trials 0 writes no plot, and an earlier run's plots of
    other scenarios are removed; a results dict that cannot be written as JSON leaves
    the old files as they were."""
    (tmp_path / "trajectories_narrow.png").write_bytes(b"old")
    out = evaluate.evaluate(evaluate.scripted_policies("blind"), ["ablation"],
                            ablation_runs=1, max_steps=40, out_dir=str(tmp_path),
                            plot_trials=0, log=lambda s: None)
    res = json.loads((tmp_path / "results.json").read_text())
    assert res["scenarios"]["ablation"]["time_limit_s"] == pytest.approx(0.8)
    assert out["plots"] == [] and not list(tmp_path.glob("trajectories_*.png"))
    assert not list(tmp_path.glob("*.tmp*"))
    before = (tmp_path / "results.json").read_text(), (tmp_path / "results.md").read_text()
    with pytest.raises(TypeError):  # e.g. a source that is not JSON
        evaluate.evaluate([dataclasses.replace(evaluate.scripted_policies("blind")[0],
                                               source=object())], ["ablation"],
                          ablation_runs=1, max_steps=40, out_dir=str(tmp_path),
                          log=lambda s: None)
    assert ((tmp_path / "results.json").read_text(),
            (tmp_path / "results.md").read_text()) == before


def test_cli_scripted_writes_table_json_and_plots(tmp_path):
    out = tmp_path / "eval"
    b = BATCH
    cmd = [sys.executable, "-m", "shc.evaluate", "--policy", "scripted", "--scenarios",
           ",".join(b["scenarios"]), "--trials", str(b["trials"]), "--ablation-runs",
           str(b["ablation_runs"]), "--seed", str(b["seed"]), "--out", str(out),
           "--plot-trials", "2"]
    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    r = subprocess.run(cmd, cwd=root, capture_output=True, text=True, timeout=240)
    assert r.returncode == 0, r.stderr[-3000:]
    assert "Success rates (%)" in r.stdout and "| (a) Suspended Obstacle |" in r.stdout
    assert "Time in Unsafe Space" in r.stdout and "scripted-blind" in r.stdout
    res = json.loads((out / "results.json").read_text())
    assert set(res["results"]) == {"scripted-potential_field", "scripted-blind"}
    trials = res["results"]["scripted-blind"]["suspended"]["trials"]
    assert len(trials) == 12 and set(metrics.METRIC_NAMES) <= set(trials[0])
    assert all(t["collision"] for t in trials)
    assert res["results"]["scripted-potential_field"]["suspended"]["summary"][
        "success_rate"] >= 0.8
    assert len(res["results"]["scripted-blind"]["ablation"]["trials"]) == 2
    assert res["settings"]["max_steps"] == {"suspended": 1000, "ablation": 1000}
    assert len(res["scenarios"]["suspended"]["layouts"]) == 12
    assert (out / "results.md").read_text().startswith("### Success rates")
    for s in b["scenarios"]:
        png = (out / f"trajectories_{s}.png").read_bytes()
        assert png[:8] == b"\x89PNG\r\n\x1a\n"
