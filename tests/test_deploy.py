"""ONNX export and the C-MuJoCo sim2sim runner (shc.deploy), CPU only."""

import json
import os

import jax
import jax.numpy as jnp
import numpy as np
import pytest

pytest.importorskip("onnx")
pytest.importorskip("onnxruntime")

from shc.agents import checkpoint as ckpt_lib  # noqa: E402
from shc.agents import networks as nets_lib  # noqa: E402
from shc.agents import normalizer as norm_lib  # noqa: E402
from shc.deploy import meta_path, onnx_export  # noqa: E402
from shc.deploy.policy import OnnxPolicy, PolicyInputError  # noqa: E402

N_RAYS = 1024
G1_NET = dict(point_hidden=(16, 16), lidar_embed=16, gru_size=16, actor_hidden=(32, 32),
              critic_hidden=(32,), activation="elu")


def _g1_spec(n_rays=N_RAYS):
    return {"proprio": ((10, 129), jnp.float32), "lidar": ((n_rays, 3), jnp.float32),
            "lidar_mask": ((n_rays,), jnp.bool_), "privileged": ((84,), jnp.float32)}


def _write_export(directory, spec, action_size, net, env_cfg, cost_names, *, seed=0,
                  out_gain=1.0, random_norm=True, step=None):
    """An inference export (shc.agents.checkpoint.export_policy) of untrained networks.

    ``out_gain`` scales the actor's output layer (its init is 0.01-scaled) so that the
    parity test compares O(1) actions; ``random_norm`` gives the normalizer non-trivial
    statistics so that its folding into the graph is tested.
    """
    networks = nets_lib.make_networks(spec, action_size, len(cost_names), net)
    params = networks.init(jax.random.PRNGKey(seed))
    params["actor"]["out"]["kernel"] = params["actor"]["out"]["kernel"] * out_gain
    norm = norm_lib.init_normalizer(spec, ["proprio", "privileged"])
    if random_norm:
        rng = np.random.default_rng(seed)
        shape = spec["proprio"][0]
        norm["proprio"] = {"mean": jnp.asarray(0.3 * rng.normal(size=shape), jnp.float32),
                           "var": jnp.asarray(rng.uniform(0.2, 3.0, size=shape), jnp.float32),
                           "count": jnp.float32(100.0)}
    cfg = {"env": env_cfg, "agent": {"network": net, "obs_clip": 5.0}}
    sp = {"observation_spec": {k: [list(s), str(jnp.dtype(d))] for k, (s, d) in spec.items()},
          "action_size": int(action_size), "cost_names": list(cost_names)}
    return ckpt_lib.export_policy(str(directory), params, norm, cfg, sp, step=step)


G1_ENV = {"kind": "g1", "ctrl_dt": 0.02, "sim_dt": 0.004, "action_scale": 0.5,
          "goal_radius": 0.5, "min_base_height": 0.45, "min_up": 0.5, "axis_z": [0.0, 1.3],
          "lidar": {"enabled": True, "n_rays": N_RAYS, "pattern": "mid360"}}


@pytest.fixture(scope="module")
def g1_export(tmp_path_factory):
    d = tmp_path_factory.mktemp("g1")
    ckpt = _write_export(d / "export", _g1_spec(), 29, G1_NET, G1_ENV,
                         ("cbf", "distance", "joint_limit", "self_collision"), out_gain=100.0,
                         step=7)
    onnx_path, _ = onnx_export.export_onnx(ckpt, str(d / "policy.onnx"))
    return ckpt, onnx_path


@pytest.fixture(scope="module")
def g1_untrained(tmp_path_factory):
    """An untrained (as initialized) G1 policy for the runner."""
    d = tmp_path_factory.mktemp("g1u")
    ckpt = _write_export(d / "export", _g1_spec(), 29, G1_NET, G1_ENV,
                         ("cbf", "distance", "joint_limit", "self_collision"),
                         random_norm=False)
    onnx_path, _ = onnx_export.export_onnx(ckpt, str(d / "policy.onnx"), with_robot=False)
    return onnx_path


def _parity(ckpt, onnx_path, steps=20, seed=1):
    policy_fn, params, carry = ckpt_lib.load_policy(ckpt)
    spec = json.load(open(os.path.join(ckpt, ckpt_lib.POLICY_META)))["spec"]["observation_spec"]
    fn = jax.jit(policy_fn)
    pol = OnnxPolicy(onnx_path)
    rng = np.random.default_rng(seed)
    max_a = max_h = 0.0
    scale = 0.0
    for t in range(steps):
        obs = onnx_export.random_obs(pol.observation_shapes, rng, t)
        full = dict(obs)
        for k, (shape, dtype) in spec.items():
            full.setdefault(k, np.zeros(shape, dtype))
        a_j, carry = fn(params, carry, full)
        a_o = pol(obs)
        max_a = max(max_a, float(np.max(np.abs(np.asarray(a_j) - a_o))))
        scale = max(scale, float(np.max(np.abs(a_o))))
        if pol.has_state:
            max_h = max(max_h, float(np.max(np.abs(np.asarray(carry["gru"]) - pol.state[0]))))
    return max_a, max_h, scale, pol


def test_export_parity_g1(g1_export):
    """ONNX == JAX over a 20-step random episode (GRU carried, masked points, an empty frame)."""
    ckpt, onnx_path = g1_export
    max_a, max_h, scale, pol = _parity(ckpt, onnx_path)
    assert pol.observation_shapes == {"proprio": (10, 129), "lidar": (N_RAYS, 3),
                                      "lidar_mask": (N_RAYS,)}
    assert pol.state_size == 16 and pol.action_size == 29
    assert scale > 0.05  # the comparison is not between two near-zero outputs
    assert max_a < 1e-5 and max_h < 1e-5, (max_a, max_h)


def test_onnx_policy_reads_a_float_mask_as_the_jax_policy_does(g1_export):
    """Any nonzero mask value marks a valid point in the JAX policy; OnnxPolicy read a
    float mask as > 0.5, so a mask of 0.3 dropped points the JAX policy kept."""
    ckpt, onnx_path = g1_export
    policy_fn, params, carry = ckpt_lib.load_policy(ckpt)
    pol = OnnxPolicy(onnx_path)
    rng = np.random.default_rng(3)
    obs = onnx_export.random_obs(pol.observation_shapes, rng, 1)
    valid = np.asarray(obs["lidar_mask"], bool)
    obs["lidar_mask"] = np.where(valid, 0.3, 0.0).astype(np.float32)
    full = dict(obs, lidar_mask=valid, privileged=np.zeros(84, np.float32))
    a_j, _ = jax.jit(policy_fn)(params, carry, full)
    np.testing.assert_allclose(pol(obs), np.asarray(a_j), atol=1e-5)


@pytest.mark.parametrize("activation", ["relu", "tanh", "silu", "gelu"])
def test_export_parity_toy_activations(tmp_path, activation):
    from shc.envs import toy

    env = toy.ToyEnv(toy.default_config())
    net = dict(point_hidden=(16,), lidar_embed=8, gru_size=8, actor_hidden=(16,),
               critic_hidden=(16,), activation=activation)
    ckpt = _write_export(tmp_path / "export", env.observation_spec, env.action_size, net,
                         {"kind": "toy"}, env.cost_names, out_gain=100.0)
    onnx_path, jpath = onnx_export.export_onnx(ckpt, str(tmp_path / "toy.onnx"))
    max_a, max_h, scale, _ = _parity(ckpt, onnx_path)
    assert scale > 0.05
    assert max_a < 1e-5 and max_h < 1e-5, (max_a, max_h)
    meta = json.load(open(jpath))
    assert meta["env_kind"] == "toy" and "control" not in meta


def test_export_json_describes_inputs(g1_export):
    _, onnx_path = g1_export
    meta = json.load(open(meta_path(onnx_path)))
    assert meta["input_order"] == ["proprio", "lidar", "lidar_mask", "gru_state"]
    layout = {f["name"]: (f["start"], f["stop"]) for f in meta["inputs"][0]["frame_layout"]}
    assert layout["joint_pos"] == (0, 29) and layout["command"] == (126, 129)
    assert meta["inputs"][0]["history_at_episode_start"] == "the first frame repeated in all rows"
    assert meta["control"]["rate_hz"] == pytest.approx(50.0)
    assert meta["control"]["action_scale"] == 0.5
    assert meta["lidar"]["n_rays"] == N_RAYS and meta["lidar"]["pattern"] == "mid360"
    assert len(meta["lidar"]["mount_pos"]) == 3
    robot = meta["robot"]
    assert len(robot["default_joint_pos"]) == 29 and len(robot["joint_names"]) == 29
    # The same description is embedded in the model.
    import onnx
    props = {p.key: p.value for p in onnx.load(onnx_path).metadata_props}
    assert json.loads(props["shc"])["input_order"] == meta["input_order"]


def test_export_cli(g1_export, tmp_path, capsys):
    from shc import export

    ckpt, _ = g1_export
    out = tmp_path / "cli.onnx"
    assert export.main(["--checkpoint", ckpt, "--out", str(out)]) == 0
    assert "ok" in capsys.readouterr().out
    assert out.exists() and os.path.exists(meta_path(str(out)))


def test_export_cli_bfloat16_encoder(tmp_path, capsys):
    """A policy trained with a bfloat16 point encoder (every G1 run since 2026-12-12): the
    float32 graph is checked against the same parameters in float32 and passes; the
    bfloat16 network's rounding is reported apart, not as an export error."""
    from shc import export

    net = dict(G1_NET, encoder_dtype="bfloat16")
    ckpt = _write_export(tmp_path / "export", _g1_spec(), 29, net, G1_ENV,
                         ("cbf", "distance", "joint_limit", "self_collision"), out_gain=100.0)
    out = tmp_path / "bf16.onnx"
    assert export.main(["--checkpoint", ckpt, "--out", str(out)]) == 0
    text = capsys.readouterr().out
    assert "(ok, tolerance" in text and "bfloat16 point encoder" in text
    assert onnx_export.verify(ckpt, str(out)) < 1e-5
    # the as-trained network rounds its encoder: it differs, visibly but boundedly
    err_t = onnx_export.verify(ckpt, str(out), as_trained=True)
    assert 1e-5 < err_t < 0.5, err_t


def test_export_bad_checkpoint(tmp_path, capsys):
    from shc import export

    assert export.main(["--checkpoint", str(tmp_path / "nope"), "--out",
                        str(tmp_path / "p.onnx")]) == 2
    assert "does not exist" in capsys.readouterr().err
    with pytest.raises(onnx_export.ExportError, match="neither a policy export"):
        onnx_export.export_onnx(str(tmp_path), str(tmp_path / "p.onnx"))


def test_export_step_and_robot_description_errors(g1_export, tmp_path, capsys, monkeypatch):
    from shc import export
    from shc.envs import robot

    ckpt, onnx_path = g1_export
    assert json.load(open(os.path.join(ckpt, ckpt_lib.POLICY_META)))["step"] == 7
    assert json.load(open(meta_path(onnx_path)))["step"] == 7
    assert export.main(["--checkpoint", ckpt, "--out", str(tmp_path / "7.onnx"),
                        "--step", "7", "--no-verify"]) == 0
    # A policy export holds one step: another --step is an error, not ignored.
    assert export.main(["--checkpoint", ckpt, "--out", str(tmp_path / "s.onnx"),
                        "--step", "999", "--no-verify"]) == 2
    assert "policy export of step" in capsys.readouterr().err
    assert not (tmp_path / "s.onnx").exists()
    # No robot model: an error naming the way out, not a JSON without the default pose.
    def broken(**kw):
        raise FileNotFoundError("no Menagerie here")
    monkeypatch.setattr(robot, "compile_scene", broken)
    assert export.main(["--checkpoint", ckpt, "--out", str(tmp_path / "r.onnx"),
                        "--no-verify"]) == 2
    assert "robot model is unavailable" in capsys.readouterr().err
    assert export.main(["--checkpoint", ckpt, "--out", str(tmp_path / "r.onnx"),
                        "--no-verify", "--no-robot"]) == 0
    assert "robot" not in json.load(open(meta_path(str(tmp_path / "r.onnx"))))


def test_a_description_that_disagrees_with_the_model_is_refused(g1_export, tmp_path):
    """A stale .json beside a re-exported model (a kill between the two renames)."""
    import shutil

    _, onnx_path = g1_export
    model = str(tmp_path / "p.onnx")
    shutil.copy(onnx_path, model)
    meta = json.load(open(meta_path(onnx_path)))
    stale = json.loads(json.dumps(meta))
    stale["control"]["action_scale"] = 0.25
    with open(meta_path(model), "w") as f:
        json.dump(stale, f)
    with pytest.raises(PolicyInputError, match="does not match the metadata embedded"):
        OnnxPolicy(model)
    with open(meta_path(model), "w") as f:
        f.write("{not json")
    with pytest.raises(PolicyInputError, match="not valid JSON"):
        OnnxPolicy(model)
    os.remove(meta_path(model))  # the model's own description is used
    assert OnnxPolicy(model).meta["control"]["action_scale"] == 0.5
    shutil.copy(meta_path(onnx_path), meta_path(model))
    assert OnnxPolicy(model).meta == meta
    # The export leaves no temporary files behind.
    assert sorted(os.listdir(os.path.dirname(onnx_path))) == sorted(
        n for n in os.listdir(os.path.dirname(onnx_path)) if ".tmp" not in n)


def test_wrong_observation_size_is_rejected(g1_export):
    _, onnx_path = g1_export
    pol = OnnxPolicy(onnx_path)
    obs = onnx_export.random_obs(pol.observation_shapes, np.random.default_rng(0))
    bad = dict(obs, proprio=np.zeros((10, 128), np.float32))
    with pytest.raises(PolicyInputError, match=r"'proprio' has shape \(10, 128\).*expects \(10, 129\)"):
        pol(bad)
    with pytest.raises(PolicyInputError, match="'lidar' has shape"):
        pol(dict(obs, lidar=np.zeros((N_RAYS - 1, 3), np.float32)))
    with pytest.raises(PolicyInputError, match="lacks"):
        pol({"proprio": obs["proprio"]})
    # The raw model refuses it too (fixed non-batch dims in the graph).
    feed = {k: v[None] for k, v in bad.items()}
    feed["gru_state"] = np.zeros((1, 16), np.float32)
    with pytest.raises(Exception, match="(?i)dimension|shape"):
        pol.session.run(None, feed)
    with pytest.raises(FileNotFoundError, match="does not exist"):
        OnnxPolicy(onnx_path + ".missing")


# ----------------------------------------------------------------------------- runner
@pytest.fixture(scope="module")
def runner(g1_untrained):
    from shc.deploy import mujoco_runner as mr
    return mr.MujocoRunner(g1_untrained, "suspended", seed=0, lidar_noise=False)


def test_runner_steps_a_scenario(runner):
    res = runner.run(seconds=2.0, keep_going=True)
    assert res["steps"] == 100
    tr = runner.trajectory()
    assert tr.xy.shape == (100, 2) and np.all(np.isfinite(tr.xy))
    m = res["metrics"]
    assert set(m) >= {"success", "collision", "fall", "timeout", "min_d_obs", "path_length"}
    assert not m["diverged"]
    assert runner.obs["lidar"].shape == (N_RAYS, 3) and runner.obs["lidar_mask"].any()
    assert runner.lidar_index == (101 * N_RAYS) % runner.pattern.length


def test_runner_with_lidar_noise(g1_untrained):
    from shc.deploy import mujoco_runner as mr
    r = mr.MujocoRunner(g1_untrained, "dynamic", seed=1, lidar_noise=True)
    res = r.run(seconds=0.2, keep_going=True)
    assert res["steps"] == 10 and res["lidar_noise"]


def test_runner_lidar_matches_shc_lidar(runner):
    """mj_multiRay + NumPy sensor model == shc.lidar.scan on the same scene and pose (noise off)."""
    from shc.envs import lidar_obs
    from shc.envs import obstacles as obs_lib
    from shc.lidar import pattern as pattern_lib
    from shc.lidar import sensor

    r = runner
    lay = r.layout
    o_np = lay["obstacles"]
    i = int(np.argmax(o_np["active"]))
    # Stand 1.2 m in front of the platform, facing it: many returns on the obstacle.
    r.layout = dict(lay, start=np.array([o_np["pos"][i, 0] - 1.2, o_np["pos"][i, 1], 0.0]))
    try:
        r.reset()
    finally:
        r.layout = lay
    d = r.data
    o = obs_lib.Obstacles(**{k: jnp.asarray(v) for k, v in o_np.items()})
    geoms = lidar_obs.obstacle_geoms(o, np.asarray(r.slot_kinds))
    pos = d.site_xpos[r.scene.lidar_site].copy()
    mat = d.site_xmat[r.scene.lidar_site].reshape(3, 3).copy()
    pat = pattern_lib.mid360_pattern(pad=N_RAYS)
    params = sensor.params_from_config(sensor.default_config()).noise_free()
    on_obstacle = 0
    for start in (0, 123_456, pat.length - 100):   # includes a window that wraps around
        dirs = np.asarray(pattern_lib.directions(pat, start, N_RAYS))
        np.testing.assert_allclose(r.pattern.directions(start), dirs, atol=1e-6)
        pj, mj = sensor.scan(params, jax.random.PRNGKey(0), geoms, pos, mat, dirs)
        pn, mn = r.lidar.scan(d, dirs, r.sensor)
        pj, mj = np.asarray(pj), np.asarray(mj)
        assert np.mean(mj != mn) < 0.002, (mj.sum(), mn.sum())
        both = mj & mn
        np.testing.assert_allclose(pn[both], pj[both], atol=2e-4)
        world = pn[both] @ mat.T + pos
        on_obstacle += int(np.sum(world[:, 2] > 0.05))
    assert on_obstacle > 50


def test_runner_detects_obstacle_contact(runner):
    r = runner
    lay = r.layout
    o = lay["obstacles"]
    i = int(np.argmax(o["active"]))
    r.layout = dict(lay, start=np.array([o["pos"][i, 0], o["pos"][i, 1], 0.0]))
    try:
        r.reset()
        for _ in range(5):
            out = r.step()
            if out["done"]:
                break
    finally:
        r.layout = lay
    assert any(r.record["collision"]), "robot inside the platform but no contact"
    assert r.metrics()["collision"]


@pytest.fixture(scope="module")
def committed_onnx(tmp_path_factory):
    """The committed P3O-CBF export as ONNX (its LiDAR keeps 1000 of 4000 rays)."""
    ckpt = os.path.join(os.path.dirname(__file__), "..", "training", "p3o_cbf", "policy")
    if not os.path.exists(os.path.join(ckpt, ckpt_lib.POLICY_FILE)):
        pytest.skip("no committed training/p3o_cbf/policy")
    out = str(tmp_path_factory.mktemp("committed") / "p3o_cbf.onnx")
    onnx_export.export_onnx(ckpt, out)
    return ckpt, out


def test_committed_export_parity(committed_onnx):
    ckpt, onnx_path = committed_onnx
    assert onnx_export.verify(ckpt, onnx_path, steps=5) < 1e-5


def test_runner_observation_matches_the_training_env(committed_onnx):
    """After 25 C-MuJoCo steps, NavEnv._observe of the same state, history and pattern
    index gives the runner's observation (proprio frames in order and frame, LiDAR)."""
    from mujoco import mjx

    from shc import evaluate
    from shc.deploy import mujoco_runner as mr
    from shc.envs import nav
    from shc.envs import obstacles as obs_lib
    from shc.envs import scenarios as scen

    ckpt, onnx_path = committed_onnx
    r = mr.MujocoRunner(onnx_path, "suspended", seed=0, lidar_noise=False)
    r.reset()
    for _ in range(25):
        r.step()
    hist, prev_qvel, lidar_index = r.history.copy(), r.prev_qvel.copy(), r.lidar_index
    action = r.step()["action"].astype(np.float32)
    d = r.data
    env = nav.NavEnv(evaluate.load_env_config(ckpt))
    params = evaluate.eval_params(env)
    layout = scen.make_layout("suspended", scen.trial_keys("suspended", 0, 1)[0],
                              env.slot_kinds)
    st = env.reset_to_layout(params, jax.random.PRNGKey(0), layout)
    o = obs_lib.Obstacles(**{k: jnp.asarray(v) for k, v in r.obst.items()})
    md = mjx.make_data(env.mj_model).replace(
        qpos=jnp.asarray(d.qpos, jnp.float32), qvel=jnp.asarray(d.qvel, jnp.float32),
        ctrl=jnp.asarray(d.ctrl, jnp.float32), mocap_pos=obs_lib.parked_pos(o),
        mocap_quat=obs_lib.yaw_quat(o.yaw))
    md = mjx.forward(env._model(st.info.sys), md)  # noqa: SLF001
    info = st.info.replace(history=jnp.asarray(hist), prev_qvel=jnp.asarray(prev_qvel),
                           lidar_index=jnp.asarray(lidar_index, jnp.int32), obstacles=o,
                           step=jnp.asarray(26))
    observe = jax.jit(lambda p, dd, i, a, c: env._observe(  # noqa: SLF001
        p, dd, i, a, key=None, next_command=c))
    obs, _, _ = observe(params, md, info, jnp.asarray(action),
                        jnp.asarray(r.command, jnp.float32))
    pj, pn = np.asarray(obs["proprio"]), r.obs["proprio"]
    # joint accelerations reach ~1e2 rad/s^2: float32 rounding of the difference
    np.testing.assert_allclose(pn, pj, atol=1e-4, rtol=1e-5)
    mj, mn = np.asarray(obs["lidar_mask"]), r.obs["lidar_mask"]
    assert mn.shape == (1000,) and mn.sum() > 100
    assert np.mean(mj != mn) < 0.002
    both = mj & mn
    np.testing.assert_allclose(r.obs["lidar"][both], np.asarray(obs["lidar"])[both], atol=2e-4)


def test_runner_detects_a_physics_blow_up(runner, tmp_path, monkeypatch):
    """C MuJoCo resets a NaN state to the zero pose (finite again): still a divergence."""
    monkeypatch.chdir(tmp_path)  # MuJoCo's warning writes MUJOCO_LOG.TXT in the cwd
    r = runner
    r.reset()
    r.data.qvel[0] = np.nan
    out = r.step()
    assert out["diverged"] and out["done"]
    assert r.metrics()["diverged"]
    r.reset()
    assert not r.step()["diverged"]


def test_runner_checks_contacts_of_the_state_a_step_ends_in(runner):
    """mj_step's contacts are those before its integration: the final state is checked too."""
    import mujoco
    r = runner
    lay = r.layout
    o = lay["obstacles"]
    i = int(np.argmax(o["active"]))
    og = r.scene.obstacle_geoms[i]

    def gap(d):
        return min(mujoco.mj_geomDistance(r.model, d, int(g), int(og), 1.0, None)
                   for g in r.scene.robot_geoms)

    def start(x, v):
        r.layout = dict(lay, start=np.array([x, o["pos"][i, 1], 0.0]))
        r.reset()
        r.data.qvel[0] = v
        mujoco.mj_forward(r.model, r.data)

    try:
        x = o["pos"][i, 0] - o["size"][i, 0] - 0.25  # in front of the platform, facing it
        for _ in range(12):  # to a 4 mm gap
            start(x, 0.0)
            g = gap(r.data)
            if abs(g - 0.004) < 5e-4:
                break
            x += g - 0.004
        ended_inside = 0
        for v in np.linspace(0.05, 0.6, 12):  # walk the gap shut within one step
            start(x, v)
            out = r.step()
            if gap(r.data) < 0.0:
                ended_inside += 1
                assert out["collision"], v
        assert ended_inside > 0
    finally:
        r.layout = lay


def test_numpy_task_twins_match_jax():
    from shc.deploy import mujoco_runner as mr
    from shc.envs import commands, geometry, scenarios
    from shc.envs import obstacles as obs_lib

    lay = scenarios.make_layout("cluttered", jax.random.PRNGKey(3))
    o_np = {f: np.asarray(getattr(lay.obstacles, f)) for f in
            ("kind", "pos", "yaw", "size", "vel", "active", "human")}
    rng = np.random.default_rng(0)
    for _ in range(20):
        p = rng.uniform([-1, -3], [12, 3])
        dj = np.asarray(geometry.segment_distance(jnp.asarray(p, jnp.float32), jnp.asarray(0.0),
                                                  jnp.asarray(1.3), lay.obstacles)[0])
        np.testing.assert_allclose(mr.axis_distance(p, 0.0, 1.3, o_np), dj, atol=1e-4)
        yaw, g = rng.uniform(-3, 3), rng.uniform(-5, 5, 2)
        cj = np.asarray(commands.goal_command(jnp.asarray(p), jnp.asarray(yaw), jnp.asarray(g),
                                              0.8))
        np.testing.assert_allclose(mr.goal_command(p, yaw, g, 0.8, commands.GOAL_LIN_X,
                                                   commands.GOAL_LIN_Y), cj, atol=1e-5)
    assert obs_lib.BOX == mr.BOX and obs_lib.SPHERE == mr.SPHERE


def test_runner_bad_inputs(g1_untrained, tmp_path, capsys, monkeypatch):
    from shc.deploy import mujoco_runner as mr

    with pytest.raises(ValueError, match="unknown scenario 'nowhere'; known scenarios: suspended"):
        mr.MujocoRunner(g1_untrained, "nowhere")
    from shc.deploy.policy import OnnxPolicy
    old_export = OnnxPolicy(g1_untrained)
    del old_export.meta["task"]["command_bounds"]
    with pytest.raises(ValueError, match="no task.command_bounds"):
        mr.MujocoRunner(old_export, "suspended")
    assert mr.main(["--policy", g1_untrained, "--scenario", "nowhere"]) == 2
    assert "unknown scenario" in capsys.readouterr().err
    assert mr.main(["--policy", str(tmp_path / "none.onnx"), "--scenario", "suspended"]) == 2
    assert "does not exist" in capsys.readouterr().err
    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    monkeypatch.setattr(mr.sys, "platform", "linux")
    assert mr.main(["--policy", g1_untrained, "--scenario", "suspended", "--viewer"]) == 2
    assert "needs a display" in capsys.readouterr().err
    try:
        import mediapy  # noqa: F401
    except ModuleNotFoundError:
        assert mr.main(["--policy", g1_untrained, "--scenario", "suspended",
                        "--video", str(tmp_path / "v.mp4")]) == 2
        assert "mediapy" in capsys.readouterr().err
    # A --json into a missing folder fails before the episode runs.
    assert mr.main(["--policy", g1_untrained, "--scenario", "suspended", "--seconds", "0.04",
                    "--json", str(tmp_path / "no" / "r.json")]) == 2
    err = capsys.readouterr()
    assert "does not exist" in err.err and '"steps"' not in err.out
    assert mr.main(["--policy", g1_untrained, "--scenario", "suspended", "--seconds", "0.04",
                    "--json", str(tmp_path / "r.json")]) == 0
    assert json.load(open(tmp_path / "r.json"))["steps"] == 2
    assert not [n for n in os.listdir(tmp_path) if ".tmp" in n]


def test_runner_flat_gait_check(g1_untrained):
    """``--scenario flat --command``: the gait check's layout (origin, trial i's heading as
    in ``bench.command_grid``), the fixed command in every observation, no obstacle, and
    the gait metrics rebuilt by hand from the recorded velocities."""
    from shc.deploy import mujoco_runner as mr
    from shc.envs import scenarios as scen

    cmd = (0.4, -0.2, 0.3)
    r = mr.MujocoRunner(g1_untrained, mr.FLAT, seed=3, lidar_noise=False, command=cmd, trial=2)
    key = scen.joystick_keys(3, 5)[2]
    assert r.layout["start"][2] == pytest.approx(float(scen.joystick_layout(key).start[2]))
    assert not r.layout["obstacles"]["active"].any() and r.layout["joystick"]
    res = r.run(seconds=1.5, keep_going=True)
    assert res["command"] == list(cmd) and res["trial"] == 2 and res["steps"] == 75
    assert np.all(r.obs["proprio"][:, -3:] == np.float32(cmd))  # every frame's command
    rec = r.record
    np.testing.assert_allclose(np.asarray(rec["cmd"]), np.tile(cmd, (75, 1)))
    g = res["metrics"]["gait"]
    alive = np.asarray(rec["alive"], bool)
    n_alive = int(alive.sum())
    assert g["episode_time"] == pytest.approx(0.02 * n_alive)
    assert g["fall"] == bool(np.any(alive & np.asarray(rec["fall"])))
    counted = alive & (np.arange(75) >= 50)  # the first second left out
    assert g["tracked_steps"] == int(counted.sum())
    if counted.any():  # an untrained policy may fall before 1 s: then no step counts
        lv = np.asarray(rec["lin_vel"])[counted]
        assert g["mean_vx"] == pytest.approx(lv[:, 0].mean(), abs=1e-5)
        assert g["lin_vel_error"] == pytest.approx(
            np.linalg.norm(np.asarray(cmd[:2]) - lv, axis=-1).mean(), abs=1e-5)
    # body-frame velocity: the world velocity turned by the base's yaw, checked on the last
    # recorded step against MuJoCo's own frame
    if alive[-1]:
        v_world = np.asarray(rec["vel"])[-1]
        R = mr._quat_to_mat(r.data.qpos[3:7])
        np.testing.assert_allclose(rec["lin_vel"][-1], (R.T @ v_world)[:2], atol=1e-9)
    assert res["metrics"]["min_d_obs"] == pytest.approx(10.0)


def test_runner_command_schedule_and_timing(g1_untrained):
    """A [T, 3] schedule: the observation of control step t carries row t (the last row
    after the end), and the recorded command of step t is the one its action came from.
    In a goal-directed scenario the new observation carries the goal command of the new
    pose, as ``shc.envs.nav`` does (``next_command``), not the previous pose's."""
    from shc.deploy import mujoco_runner as mr

    sched = np.stack([np.linspace(0.0, 0.5, 6), np.zeros(6), np.linspace(0.3, -0.3, 6)], -1)
    r = mr.MujocoRunner(g1_untrained, mr.FLAT, lidar_noise=False, command=sched)
    r.reset()
    np.testing.assert_allclose(r.obs["proprio"][-1, -3:], sched[0], atol=1e-6)
    for t in range(8):
        r.step()
        np.testing.assert_allclose(r.record["cmd"][t], sched[min(t, 5)])
        np.testing.assert_allclose(r.obs["proprio"][-1, -3:], sched[min(t + 1, 5)], atol=1e-6)
    g = mr.MujocoRunner(g1_untrained, "suspended", lidar_noise=False)
    g.reset()
    for _ in range(3):
        g.step()
        q = g.data.qpos
        want = mr.goal_command(q[:2], mr._yaw(q[3:7]), g.layout["goal"], g.goal_speed,
                               *g.cmd_bounds)
        np.testing.assert_allclose(g.obs["proprio"][-1, -3:], want, atol=1e-5)


def test_runner_command_inputs(g1_untrained, capsys):
    from shc.deploy import mujoco_runner as mr

    with pytest.raises(ValueError, match="needs a fixed command"):
        mr.MujocoRunner(g1_untrained, mr.FLAT)
    with pytest.raises(ValueError, match="flat' scenario only"):
        mr.MujocoRunner(g1_untrained, "suspended", command=(0.5, 0.0, 0.0))
    with pytest.raises(ValueError, match="3 finite numbers"):
        mr.MujocoRunner(g1_untrained, mr.FLAT, command=(0.5, 0.0))
    with pytest.raises(ValueError, match=r"\[T, 3\] schedule"):
        mr.MujocoRunner(g1_untrained, mr.FLAT, command=np.zeros((4, 2)))
    with pytest.raises(ValueError, match="finite"):
        mr.MujocoRunner(g1_untrained, mr.FLAT, command=(0.5, np.nan, 0.0))
    assert mr.main(["--policy", g1_untrained, "--scenario", "flat", "--command", "fast"]) == 2
    assert "--command must be VX,VY,WZ" in capsys.readouterr().err
    with pytest.raises(ValueError, match="trial must be >= 0"):
        mr.MujocoRunner(g1_untrained, "suspended", trial=-1)


def test_sim2sim_grid_mujoco_side(g1_untrained):
    """``bench.sim2sim_grid``'s C-MuJoCo half: trial i under command row i, the runner's
    gait metrics per row, and the side-by-side table (here against itself)."""
    from bench import sim2sim_grid
    from shc.deploy import mujoco_runner as mr

    cmds = np.array([[0.5, 0.0, 0.0], [0.0, 0.3, -0.2]], np.float32)
    m = sim2sim_grid.run_mujoco(g1_untrained, cmds, 0.4, seed=1, log=lambda s: None)
    assert set(m) >= {"fall", "episode_time", "lin_vel_error", "mean_vx", "tracked_steps"}
    assert m["fall"].shape == (2,)
    r = mr.MujocoRunner(g1_untrained, mr.FLAT, seed=1, lidar_noise=False, command=cmds[1],
                        trial=1)
    r.run(0.4)
    assert r.gait_metrics()["episode_time"] == pytest.approx(m["episode_time"][1])
    md = sim2sim_grid.markdown(cmds, m, m, 0.4).splitlines()
    assert len(md) == 4 and md[2].startswith("| +0.50, +0.00, +0.00 |")


def test_sim2sim_joystick_replay(g1_untrained):
    """``bench.sim2sim_grid --joystick``'s C-MuJoCo half: trial i replays schedule i, and
    the table counts the falls of each simulator."""
    from bench import sim2sim_grid
    from shc.deploy import mujoco_runner as mr

    rng = np.random.default_rng(0)
    sched = np.repeat(rng.uniform(-0.5, 0.5, (2, 2, 3)), 10, axis=1)  # 2 trials x 20 steps
    m = sim2sim_grid.run_mujoco(g1_untrained, sched, 0.4, seed=0, log=lambda s: None)
    r = mr.MujocoRunner(g1_untrained, mr.FLAT, lidar_noise=False, command=sched[1], trial=1)
    r.run(0.4)
    np.testing.assert_allclose(np.asarray(r.record["cmd"]), sched[1][:len(r.record["cmd"])])
    assert r.gait_metrics()["episode_time"] == pytest.approx(m["episode_time"][1])
    fake = dict(m, fall=np.array([True, False]), episode_time=np.array([0.2, 0.4]))
    md = sim2sim_grid.markdown_joystick(fake, m, 0.4)
    assert "| 0 | fell at 0.2 s |" in md
    assert f"Falls: MJX 1 of 2, C MuJoCo {int(np.sum(m['fall']))} of 2" in md
    from shc.evaluate import ArgumentError  # grid values with --joystick: not ignored
    with pytest.raises(ArgumentError, match="--vx, --yaw: the grid's values"):
        sim2sim_grid.main(["--checkpoint", "unused", "--joystick", "3", "--vx", "0.5",
                           "--yaw", "0"])

    # NAME=DIR as shc.evaluate parses it: a folder whose name holds "=" is exported whole
    # (the export took "3e-4/policy" of "runs/lr=3e-4/policy")
    import shutil
    import tempfile
    seen = []

    def stop(path, tmp):
        seen.append(path)
        raise RuntimeError("stop here")

    with tempfile.TemporaryDirectory() as tmp:
        folder = os.path.join(tmp, "lr=3e-4", "policy")
        shutil.copytree("training/locomotion/policy", folder)
        with pytest.MonkeyPatch.context() as mp:
            mp.setattr(sim2sim_grid, "export_checked", stop)
            with pytest.raises(RuntimeError, match="stop here"):
                sim2sim_grid.main(["--checkpoint", folder])
    assert seen == [folder]


def test_sim2sim_scenarios(g1_untrained):
    """``bench.sim2sim_scenarios``: C-MuJoCo trial i of a scenario is the runner's trial i,
    MJX trials are read from an evaluation's results and bad inputs name the problem."""
    from bench import sim2sim_scenarios as s2s
    from shc.deploy import mujoco_runner as mr

    muj = s2s.run(g1_untrained, ["suspended"], 2, seed=0, goal_speed=0.8, log=lambda s: None)
    r = mr.MujocoRunner(g1_untrained, "suspended", 0, lidar_noise=False, trial=1)
    np.testing.assert_equal(r.run()["metrics"], muj["suspended"][1])  # NaN == NaN here
    fake = {"results": {"P": {"suspended": {"trials": muj["suspended"]}}}}
    assert s2s.mjx_trials(fake, None, "suspended", 2) == muj["suspended"]
    with pytest.raises(ValueError, match="fewer than --trials 3"):
        s2s.mjx_trials(fake, None, "suspended", 3)
    with pytest.raises(ValueError, match="no 'narrow' trials"):
        s2s.mjx_trials(fake, "P", "narrow", 1)
    with pytest.raises(ValueError, match="no policy 'Q'"):
        s2s.mjx_trials(fake, "Q", "suspended", 1)
    md = s2s.markdown({"suspended": muj["suspended"]}, muj)
    assert "Outcomes agree in 2 of 2 trials" in md
    with pytest.raises(ValueError, match="exactly one outcome"):
        s2s.outcome({"success": True, "fall": True})
    # the MJX evaluation's --max-steps limit is the C-MuJoCo episode's too (a 5-step MJX
    # time-out was compared with a full-length episode)
    settings = {"max_steps": {"suspended": 5}, "ctrl_dt": 0.02}
    assert s2s.episode_seconds({"settings": settings}, "suspended") == pytest.approx(0.1)
    assert s2s.episode_seconds({"settings": {"ctrl_dt": 0.02}}, "suspended") is None
    short = s2s.run(g1_untrained, ["suspended"], 1, seed=0, goal_speed=0.8,
                    log=lambda s: None, seconds={"suspended": 0.1})
    assert short["suspended"][0]["episode_time"] <= 0.1 + 1e-9
    # MJX trials of another checkpoint are refused
    fake["policies"] = {"P": {"source": "training/p3o_cbf/policy"}}
    s2s.check_source(fake, "P", "training/p3o_cbf/policy/")
    with pytest.raises(ValueError, match="not --checkpoint 'training/locomotion/policy'"):
        s2s.check_source(fake, "P", "training/locomotion/policy")


def test_runner_rejects_toy_policy(tmp_path):
    from shc.deploy import mujoco_runner as mr
    from shc.envs import toy

    env = toy.ToyEnv(toy.default_config())
    net = dict(point_hidden=(8,), lidar_embed=8, gru_size=8, actor_hidden=(8,),
               critic_hidden=(8,))
    ckpt = _write_export(tmp_path / "e", env.observation_spec, env.action_size, net,
                         {"kind": "toy"}, env.cost_names)
    onnx_path, _ = onnx_export.export_onnx(ckpt, str(tmp_path / "toy.onnx"))
    with pytest.raises(ValueError, match="G1 policies only"):
        mr.MujocoRunner(onnx_path, "suspended")
