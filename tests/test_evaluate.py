"""Metrics, scripted references and the evaluation sweep (CPU, tiny settings)."""

import json
import os
import subprocess
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from shc import evaluate, metrics, scripted
from shc.envs import geometry, scenarios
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
