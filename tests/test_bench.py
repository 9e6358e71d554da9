"""The benchmark suite runs end to end on the CPU (``--tiny``), as the README says.

Speed itself is measured on the GPU and recorded in BENCHMARKS.md; this only checks
that every row is produced with a positive, finite throughput and the JSON is written.
"""

import json
import math
import re

import numpy as np
import pytest

from bench import run as bench_run


def test_bench_tiny_rows(tmp_path):
    # The floor variant repeats the default sim_dt: the same program (the persistent
    # compilation cache serves it), so the row's plumbing is checked without a second
    # 30-s G1 compile; that an override reaches the env is checked below, uncompiled.
    bench_run.main(["--tiny", "--only", "floor,policy", "--floor-variants", "dt4:sim_dt=0.004",
                    "--out", str(tmp_path), "--profile", str(tmp_path / "prof"),
                    "--profile-rows", "floor|LiDAR 64"])
    data = json.loads((tmp_path / "bench.json").read_text())
    names = [r["name"] for r in data["rows"]]
    assert names == ["physics floor (mjx.step x substeps)",
                     "physics floor (mjx.step x substeps) [dt4]",
                     "policy forward, LiDAR 0 rays", "policy forward, LiDAR 64 rays"]
    assert [r["substeps"] for r in data["rows"][:2]] == [5, 5]  # 20 ms of 4 ms
    assert data["rows"][1]["overrides"] == {"sim_dt": 0.004}
    dt5 = bench_run.make_env(None, {"sim_dt": 0.005})
    assert dt5.n_substeps == 4 and dt5.mj_model.opt.timestep == 0.005  # 20 ms of 5 ms
    for r in data["rows"]:
        assert "error" not in r, r
        assert r["num_envs"] == 4 and math.isfinite(r["env_steps_per_s"])
        assert r["env_steps_per_s"] > 0 and r["compile_s"] >= 0
    assert data["meta"]["backend"] == "cpu"
    # --profile: one trace per matching row (after its timing), a Perfetto trace in each
    traced = sorted(p.name for p in (tmp_path / "prof").iterdir())
    assert traced == sorted(["physics_floor_mjx_step_x_substeps_4",
                             "physics_floor_mjx_step_x_substeps_dt4_4",
                             "policy_forward_LiDAR_64_rays_4"])
    for d in (tmp_path / "prof").iterdir():
        assert list(d.rglob("*.trace.json.gz")), d


def _hlo_dots(text):
    """(dot/convolution ops in the module, those reachable from a while loop's body)."""
    comps, cur = {}, None
    for line in text.splitlines():
        m = re.match(r"^(?:ENTRY )?%?([\w.\-]+) .*\{$", line)
        if m and not line.startswith(" "):
            cur = m.group(1)
            comps[cur] = []
        elif cur is not None:
            comps[cur].append(line)
    is_dot = re.compile(r"\b(dot|convolution)\(")

    def reach(name, seen):
        if name in seen or name not in comps:
            return 0
        seen.add(name)
        n = 0
        for ln in comps[name]:
            n += bool(is_dot.search(ln))
            for callee in re.findall(r"(?:calls|to_apply|body|condition|branch_computations)"
                                     r"=\{?%?([\w.\-]+)", ln):
                n += reach(callee, seen)
        return n

    total = sum(bool(is_dot.search(ln)) for v in comps.values() for ln in v)
    seen = set()
    inside = sum(reach(b, seen) for b in re.findall(r"while\(.*?body=%?([\w.\-]+)", text))
    return total, inside


def test_policy_forward_row_times_every_step():
    """The policy row's scanned passes cannot be hoisted out of the loop: every matrix
    product of the compiled program (actor and critics) runs inside the while body
    (with a fixed observation, all of the MLP policy's ran once, before the loop)."""
    run, args = bench_run.policy_loop(4, 0, 3, variant="toy")
    total, inside = _hlo_dots(run.lower(*args).compile().as_text())
    assert total > 0 and inside == total, (total, inside)


def test_bench_rejects_unknown_item(tmp_path):
    import pytest

    with pytest.raises(SystemExit, match="unknown --only"):
        bench_run.main(["--tiny", "--only", "floor,warp", "--out", str(tmp_path)])
    with pytest.raises(SystemExit, match="unknown --variant 'p3o-cbf'"):
        bench_run.main(["--tiny", "--only", "split", "--variant", "p3o-cbf",
                        "--out", str(tmp_path)])
    with pytest.raises(ValueError, match="'toy' .the toy env. has no ray-cast LiDAR"):
        bench_run._train_config("toy", 4, 64)
    with pytest.raises(SystemExit):  # argparse's error: --repeats 0 has no median
        bench_run.main(["--tiny", "--only", "floor", "--repeats", "0", "--out", str(tmp_path)])
    assert not (tmp_path / "bench.json").exists()


def test_bench_policy_rows_follow_train_rays(tmp_path):
    """The policy rows are the training config's policy: --train-rays picks them (the
    toy variant with --train-rays 0 ran a LiDAR row from --lidar-rays, an error row)."""
    rc = bench_run.main(["--only", "policy", "--variant", "toy", "--train-rays", "0",
                         "--envs", "4", "--steps", "2", "--repeats", "1", "--out", str(tmp_path)])
    assert rc == 0
    rows = json.loads((tmp_path / "bench.json").read_text())["rows"]
    assert [r["name"] for r in rows] == ["policy forward, LiDAR 0 rays"]
    assert "error" not in rows[0] and rows[0]["env_steps_per_s"] > 0
    assert not list(tmp_path.glob("bench.json.tmp*"))
    # a row that fails is recorded with its error, and the exit status says so
    rc = bench_run.main(["--only", "policy", "--variant", "toy", "--train-rays", "0",
                         "--envs", "2", "--steps", "2", "--repeats", "1", "--out", str(tmp_path)])
    rows = json.loads((tmp_path / "bench.json").read_text())["rows"]
    assert rc == 1 and "divisible" in rows[0]["error"]
    # --tiny sets only the options not given, also one given at its usual default
    bench_run.main(["--tiny", "--only", "policy", "--variant", "toy", "--train-rays", "0",
                    "--steps", "10", "--out", str(tmp_path)])
    data = json.loads((tmp_path / "bench.json").read_text())
    assert data["meta"]["steps_per_call"] == 10 and data["meta"]["repeats"] == 1
    assert [r["num_envs"] for r in data["rows"]] == [4]


def test_train_variant_overrides_parse_and_apply():
    import pytest
    from configs import g1

    got = bench_run.parse_overrides(
        "epochs1:agent.num_epochs=1; wide:agent.network.point_hidden=(64, 128),"
        "agent.timeout_bootstrap=drop")
    assert got == [("epochs1", {"agent.num_epochs": 1}),
                   ("wide", {"agent.network.point_hidden": (64, 128),
                             "agent.timeout_bootstrap": "drop"})]
    assert bench_run.parse_overrides("") == []
    cfg = bench_run._apply_overrides(g1.get_config("toy"), got[1][1])
    assert tuple(cfg.agent.network.point_hidden) == (64, 128)
    assert cfg.agent.timeout_bootstrap == "drop"
    with pytest.raises(KeyError, match="no config field 'num_epoch'"):
        bench_run._apply_overrides(g1.get_config("toy"), {"agent.num_epoch": 1})
    with pytest.raises(SystemExit, match="key=value"):
        bench_run.parse_overrides("x:agent.num_epochs")


def test_bench_split_rows_reuse_the_default_batch(tmp_path):
    # The step's two phases: the default's collect + update, then an update-only variant
    # that reuses the default's batch (no second collect row), and one of a rollout key
    # that collects its own. On the toy env (--variant toy): the rows' bookkeeping is the
    # bench's; the G1's collect and update are the training step's, which
    # tests/test_train_g1.py compiles (on the G1 this test took ~180 s of compiles).
    bench_run.main(["--tiny", "--only", "split", "--variant", "toy", "--train-rays", "0",
                    "--split-variants",
                    "epochs2:agent.num_epochs=2;unroll8:train.unroll_length=8",
                    "--out", str(tmp_path)])
    rows = json.loads((tmp_path / "bench.json").read_text())["rows"]
    assert [r.get("phase") for r in rows] == ["collect", "update", "update",
                                              "collect", "update"], rows
    assert [r["reused_default_batch"] for r in rows if r["phase"] == "update"] == [
        False, True, False]
    assert rows[2]["overrides"] == {"agent.num_epochs": 2}
    assert rows[3]["overrides"] == {"train.unroll_length": 8}
    assert {r["variant"] for r in rows} == {"toy"} and {r["num_envs"] for r in rows} == {4}
    # env steps/s of a phase = its batch's env steps / its seconds: 4 envs x 32 or 8 steps
    for r in rows:
        assert "error" not in r, r
        assert math.isfinite(r["env_steps_per_s"]) and r["env_steps_per_s"] > 0
        steps = 8 if "train.unroll_length" in r["overrides"] else 32
        assert math.isclose(r["env_steps_per_s"], 4 * steps / r["call_s"]), r


def test_reward_breakdown_of_the_committed_policy():
    # Flat ground, no obstacle or person: the comfort terms that need one are 0, the
    # tangential-avoidance term is its obstacle-free value 1, and every weighted term
    # is scale * term of the env's own reward table.
    import os

    from bench import reward_breakdown

    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    out = reward_breakdown.breakdown(os.path.join(root, "training", "locomotion", "policy"),
                                     envs=2, steps=5)
    assert len(out["alive_steps"]) == 2 and all(1 <= n <= 5 for n in out["alive_steps"])
    assert out["collisions"] == [0, 0] and out["reached"] == [0, 0]  # no obstacle, no goal
    acc = out["base_acc"]  # mean over 8 directions of max(0, a.e) is at most |a|
    assert math.isfinite(acc["norm_xy"])
    assert 0.0 <= acc["positive_part_fixed_dirs"] <= acc["norm_xy"]
    terms = out["terms"]
    assert {"tracking_lin_vel", "tangential_avoidance", "proxemic_comfort", "feet_air_time",
            "termination"} <= set(terms)
    assert terms["tangential_avoidance"][0] == 1.0
    for k in ("proxemic_comfort", "approach_velocity", "approach_acceleration"):
        assert terms[k][0] == 0.0, k
    assert out["costs"]["distance"] == 0.0 and out["costs"]["cbf"] == 0.0
    assert 0.0 < terms["tracking_lin_vel"][0] <= 1.0   # exp(-error^2 / sigma): in (0, 1]
    assert math.isclose(terms["tracking_lin_vel"][1], 2.0 * terms["tracking_lin_vel"][0])
    # the clip's share (breakdown checks that the logged terms rebuild the env's reward):
    # with no obstacle no step is within comfort_range of one
    c = out["clipped"]
    assert 0.0 <= c["all"] <= 1.0 and c["near_share"] == 0.0 and math.isnan(c["near"])
    assert math.isnan(c["near_without_comfort"])
    # the env's reward (clipped, x ctrl_dt) is at least ctrl_dt x the unclipped sum of
    # the mean terms, equal to it when no step was clipped
    unclipped = 0.02 * sum(sv for _, sv in terms.values())
    assert out["reward"] >= unclipped - 1e-6
    if c["all"] == 0.0:
        assert math.isclose(out["reward"], unclipped, rel_tol=1e-4, abs_tol=1e-6)


def test_reward_breakdown_clip_shares_by_hand():
    """The clip statistics, counted by hand; with reward.only_positive=False the env
    clips nothing, so every share is 0 (they counted negative sums regardless)."""
    from bench import reward_breakdown

    body = np.array([[-1.0, 2.0, -0.5, 3.0]])
    comfort = np.array([[-2.0, 0.0, -0.1, 0.0]])  # step 0 is negative only by comfort
    on = np.array([[1, 1, 1, 0]], bool)  # the last step is after the episode's end
    near = np.array([[1, 0, 1, 0]], bool)
    c = reward_breakdown.clip_shares(body, comfort, on, near, True)
    assert c == {"all": 2 / 3, "near": 1.0, "near_share": 2 / 3, "near_without_comfort": 0.5}
    c = reward_breakdown.clip_shares(body, comfort, on, near, False)
    assert c == {"all": 0.0, "near": 0.0, "near_share": 2 / 3, "near_without_comfort": 0.0}


def test_reward_breakdown_rejects_a_level_outside_the_curriculum():
    from bench import reward_breakdown

    with pytest.raises(ValueError, match="level"):
        reward_breakdown.breakdown("unused", level=1.5)
    with pytest.raises(ValueError, match="only matters with sampled actions"):
        reward_breakdown.breakdown("unused", std_floor=0.3)


def test_reward_breakdown_env_overrides():
    # --env KEY=VALUE: literals parsed, dotted keys set on the checkpoint's env config,
    # a key the config lacks named in the error (never silently added)
    from bench import reward_breakdown
    from shc.envs import nav

    ov = reward_breakdown.parse_env_overrides(["base_acc_ema=0.25", "reward.d_safe=1",
                                               "contacts=feet"])
    assert ov == {"base_acc_ema": 0.25, "reward.d_safe": 1, "contacts": "feet"}
    cfg = reward_breakdown.override_env_config(nav.default_config(), ov)
    assert cfg.base_acc_ema == 0.25 and cfg.reward.d_safe == 1.0 and cfg.contacts == "feet"
    assert cfg.reward.comfort_range == nav.default_config().reward.comfort_range
    with pytest.raises(KeyError, match="base_acc_emma"):
        reward_breakdown.override_env_config(nav.default_config(), {"base_acc_emma": 0.5})
    with pytest.raises(KeyError, match="no config section 'rewrd'"):
        reward_breakdown.override_env_config(nav.default_config(), {"rewrd.d_safe": 1.0})
    with pytest.raises(ValueError, match="KEY=VALUE"):
        reward_breakdown.parse_env_overrides(["base_acc_ema"])


def test_sampling_policy_draws_around_the_mean_with_the_floored_std():
    # bench.reward_breakdown --sample: the actions are the deterministic policy's mean plus
    # Gaussian noise of the actor's std, floored where --std-floor says; over 4,096 copies
    # of one observation the noise's mean is ~0 and its std per action what it should be.
    import jax
    import jax.numpy as jnp

    from bench import reward_breakdown
    from configs import g1 as g1_configs
    from shc.agents import learner as learner_lib
    from shc.agents import networks as nets_lib
    from shc.envs.toy import ToyEnv

    cfg = g1_configs.get_config("toy")
    env = ToyEnv(cfg.env)
    learner = learner_lib.make_learner(env, cfg)
    state = learner.init(jax.random.PRNGKey(0))
    log_std = np.log(np.float32([0.2, 0.9]))
    params = {"params": dict(state.params, log_std=jnp.asarray(log_std)),
              "normalizer": state.normalizer}
    n = 4096
    obs = jax.vmap(env.reset, in_axes=(None, 0))(env.default_params(),
                                                 jax.random.split(jax.random.PRNGKey(1), 1)).obs
    obs = jax.tree.map(lambda x: jnp.repeat(x, n, axis=0), obs)
    carry = learner.networks.init_carry((n,))
    mean, _ = learner_lib.make_policy_fn(learner.networks)(params, carry, obs)
    policy = reward_breakdown.sampling_policy_fn(learner.networks, 5.0)
    for floor, want in ((0.0, [0.2, 0.9]), (0.5, [0.5, 0.9])):
        p = params if not floor else dict(
            params, params=nets_lib.raise_action_std(params["params"], floor)[0])
        keys = jax.random.split(jax.random.PRNGKey(2), n)
        action, c2 = jax.jit(jax.vmap(policy, in_axes=(None, 0, 0)))(
            p, dict(carry, key=keys), obs)
        noise = np.asarray(action - mean)
        np.testing.assert_allclose(noise.std(0), want, rtol=0.05)
        assert np.all(np.abs(noise.mean(0)) < 0.05)
        assert not np.array_equal(np.asarray(c2["key"]), np.asarray(keys))  # key advanced


def test_lidar_sensitivity_counterfactual_is_exact():
    # One program, two levels. Level 0: no obstacle anywhere, so the obstacle-free recast
    # is the real scan and the two policy copies act identically at every step. Level 1:
    # the recast with the obstacles kept reproduces the env's own observation exactly
    # (same rays, pose and noise key), and at step 0 both copies read the same scan.
    import os


    from bench import lidar_sensitivity

    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    free, full = lidar_sensitivity.sensitivity(
        os.path.join(root, "training", "locomotion", "policy"), [0.0, 1.0], envs=1, steps=3,
        jitter=0.01)
    assert free["check_max_err"] == 0.0 and full["check_max_err"] == 0.0
    assert np.all(free["changed"] == 0) and np.all(free["diff"] == 0.0)
    assert np.all(free["emb_diff"] == 0.0) and np.all(free["gru_diff"] == 0.0)
    assert full["diff"][0, 0] == 0.0 and full["changed"][0, 0] == 0  # same first scan
    assert full["emb_diff"][0, 0] == 0.0 and full["gru_diff"][0, 0] == 0.0
    # a scan the obstacles change moves the embedding (its mean pooling sees every point)
    assert np.all(full["emb_diff"][full["changed"] > 0] > 0.0)
    assert full["emb"].shape == (1, 3, 64) and full["gru"].shape[:2] == (1, 3)
    assert np.all(np.isfinite(full["diff"])) and np.all(full["changed"] >= 0)
    # the jitter control perturbs the scans from step 0 on, with obstacles or without (not
    # every embedding moves: at step 2 of level 0 it did not, the embedding was near 0)
    assert full["gru_jit"][0, 0] > 0.0 and free["gru_jit"][0, 0] > 0.0
    assert np.all(full["emb_jit"] > 0.0) and np.any(free["emb_jit"] > 0.0)
    assert np.all(np.isfinite(full["diff_jit"]))
    # the first actor layer split by input block rebuilds the policy's action through the
    # rest of the actor; its GRU block moves only where the GRU state does
    assert free["split_max_err"] < 1e-4 and full["split_max_err"] < 1e-4
    assert np.all(free["u_h_diff"] == 0.0) and full["u_h_diff"][0, 0] == 0.0
    assert np.all((full["u_h_diff"] > 0.0) == (full["gru_diff"] > 0.0))
    assert full["u_h"].shape == full["u"].shape == (1, 3, 512)
    assert 0.0 < lidar_sensitivity.gru_share(full) < np.inf
    rows = lidar_sensitivity.table(full)
    assert [r[0] for r in rows] == [b[2] for b in lidar_sensitivity.BANDS]
    assert sum(r[1] for r in rows) == int(full["alive"][:, 1:].sum())
    assert {len(r) for r in rows} == {2 + 6 + 3}
    no_control = {k: v for k, v in full.items() if not k.endswith("_jit")}
    assert {len(r) for r in lidar_sensitivity.table(no_control)} == {2 + 6}
    assert math.isclose(lidar_sensitivity.spread(np.array([[[0.0, 0.0], [2.0, 0.0]]]),
                                                 np.array([[True, True]])), 1.0)


def test_lidar_sensitivity_rejects_a_level_outside_the_curriculum():
    from bench import lidar_sensitivity

    with pytest.raises(ValueError, match="level"):
        lidar_sensitivity.sensitivity("unused", [0.5, 1.5])
    with pytest.raises(ValueError, match="jitter"):
        lidar_sensitivity.sensitivity("unused", [0.5], jitter=-0.1)


def test_toy_staged_probe_and_arms():
    # The probe of bench.toy_staged: with the hazard off the course (stage 1) no point is
    # ever in sight, so it has nothing to measure; on stage 2 a fresh policy's actions and
    # GRU state move when its LiDAR points are masked, and the action std it reports is
    # the network's initial one, exp(init_log_std).
    import jax

    from bench import toy_staged
    from shc.agents import learner as learner_lib
    from shc.envs.toy import ToyEnv

    key = jax.random.PRNGKey(0)
    cfg1 = toy_staged.toy_config(1)
    l1 = learner_lib.make_learner(ToyEnv(cfg1.env), cfg1)
    assert all(np.isnan(toy_staged.probe(l1, l1.init(key), key, envs=8)))
    cfg2 = toy_staged.toy_config(2)
    l2 = learner_lib.make_learner(ToyEnv(cfg2.env), cfg2)
    act, gru, std, share = toy_staged.probe(l2, l2.init(key), key, envs=8)
    assert act > 0.0 and gru > 0.0 and 0.0 < share < np.inf
    # the share's split of the first layer rebuilds the actor's action
    assert toy_staged._rollout(l2, l2.init(key), key, 8)["split_err"].max() < 1e-5
    assert math.isclose(std, math.exp(cfg2.agent.network.init_log_std), rel_tol=1e-5)
    res = toy_staged.run_seed(0, stage1=1, stage2=1, far=5.0,
                              arms=("warm", "warm_reinit", "warm_std_floor", "blind"),
                              log=lambda s: None)
    assert set(res) == {"warm", "warm_reinit", "warm_std_floor", "blind"}
    assert np.isnan(res["blind"]["act"])
    for arm in ("warm", "warm_reinit", "warm_std_floor"):
        assert all(np.isfinite(res[arm][k])
                   for k in ("first", "last", "act", "gru", "std", "share"))


def test_toy_staged_reinit_keeps_the_layer_at_the_reference_state():
    # reinit_gru_rows: the GRU-state rows of the actor's first layer become the fresh
    # ones, the proprio rows stay, and at GRU state h_ref the layer's pre-activation is
    # the old one for any proprio input (checked against a hand-written affine map).

    from bench import toy_staged

    rng = np.random.default_rng(0)
    g, p, n = 3, 4, 5
    def normal(*shape):
        return rng.normal(size=shape).astype(np.float32)  # the networks' dtype

    old = {"actor": {"hidden_0": {"kernel": normal(g + p, n), "bias": normal(n)},
                     "out": {"bias": np.ones(2, np.float32)}},
           "log_std": np.zeros(2, np.float32)}
    fresh = {"actor": {"hidden_0": {"kernel": normal(g + p, n), "bias": np.zeros(n, np.float32)}}}
    h_ref = normal(g)
    new = toy_staged.reinit_gru_rows(old, fresh, h_ref)
    k = np.asarray(new["actor"]["hidden_0"]["kernel"])
    b = np.asarray(new["actor"]["hidden_0"]["bias"])
    np.testing.assert_array_equal(k[:g], fresh["actor"]["hidden_0"]["kernel"][:g])
    np.testing.assert_array_equal(k[g:], old["actor"]["hidden_0"]["kernel"][g:])
    for _ in range(3):
        x = np.concatenate([h_ref, normal(p)])
        want = x @ old["actor"]["hidden_0"]["kernel"] + old["actor"]["hidden_0"]["bias"]
        np.testing.assert_allclose(x @ k + b, want, rtol=1e-5, atol=1e-5)  # float32
    x = np.concatenate([h_ref + 1.0, np.zeros(p)])  # away from h_ref the fresh rows act
    assert not np.allclose(x @ k + b, x @ old["actor"]["hidden_0"]["kernel"]
                           + old["actor"]["hidden_0"]["bias"])
    assert new["log_std"] is old["log_std"] and new["actor"]["out"] is old["actor"]["out"]


def test_lidar_bench_writes_each_case_and_refuses_unknown_casters(tmp_path, monkeypatch):
    """bench.lidar_bench (README: --tiny runs on a CPU): a misspelt caster is an error, not
    an 'n/a' row; the JSON holds every case timed so far, so a run killed at its time cap
    keeps them."""
    from bench import lidar_bench

    out = str(tmp_path / "lb.json")
    with pytest.raises(SystemExit):
        lidar_bench.main(["--tiny", "--casters", "ours_statc,ours_static", "--out", out])
    with pytest.raises(SystemExit):
        lidar_bench.main(["--tiny", "--rays", "900000", "--casters", "ours", "--out", out])
    real, calls = lidar_bench._time_case, []

    def killed_on_the_second(*a, **k):
        calls.append(1)
        if len(calls) == 2:
            raise KeyboardInterrupt  # what the timeout's SIGTERM/SIGKILL stands for here
        return real(*a, **k)

    monkeypatch.setattr(lidar_bench, "_time_case", killed_on_the_second)
    with pytest.raises(KeyboardInterrupt):
        lidar_bench.main(["--tiny", "--envs", "1", "--rays", "50,100", "--casters", "ours_static",
                          "--repeats", "1", "--out", out])
    res = json.loads(open(out).read())["results"]
    assert [(r["caster"], r["rays"], r["status"]) for r in res] == [("ours_static", 50, "ok")]
    assert res[0]["rays_per_s"] > 0


def test_toy_cost_floor_reaches_the_learner_and_summarizes():
    # bench.toy_cost_floor: the floor it sets is the σ_C the learner logs once the raw
    # std is below it (a floor of 1e3 on the toy's hazard advantages), and not otherwise;
    # the summary takes NaN-aware means over the last steps.
    from bench import toy_cost_floor

    raw = toy_cost_floor.run(0.0, seed=0, steps=2)
    floored = toy_cost_floor.run(1e3, seed=0, steps=2)
    assert all(len(v) == 2 for v in raw.values())
    key = "constraint/cost_adv_std/hazard"
    sig_raw, sig_fl = raw[key], floored[key]
    assert np.all(sig_raw < 1e3) and np.all(sig_raw > 0)
    np.testing.assert_allclose(sig_fl, 1e3)
    # the first step's rollout is the same for both (same seed, same initial policy)
    assert raw["rollout/reward"][0] == floored["rollout/reward"][0]
    series = {k: np.zeros(30) for k in toy_cost_floor.KEYS}
    series["rollout/reward"] = np.arange(30.0)  # last 20: 10..29, mean 19.5
    series["episode_end/success"] = np.where(np.arange(30) % 2, 1.0, np.nan)  # NaN-aware: 1
    series["constraint/cost_adv_std/hazard"] = np.r_[np.full(10, 2.0), np.full(20, 0.5)]
    s = toy_cost_floor.summary(series)
    assert s["reward"] == 19.5 and s["success"] == 1.0
    assert s["sigma_first"] == 2.0 and s["sigma_last"] == 0.5
    with pytest.raises(ValueError, match="floors"):
        toy_cost_floor._floats("0,-1")
    with pytest.raises(ValueError, match="floors"):
        toy_cost_floor._floats("a")


def test_mirror_probe_reflects_layouts_and_classifies():
    # bench.mirror_probe: the mirrored layout is the world's reflection y -> -y, so every
    # obstacle's D_obs from a robot axis at (x, y) equals the original's at (x, -y) (boxes
    # with their yaw negated included), twice mirrored is the layout itself, and the
    # excursion / verdict rules by hand.
    import jax

    from bench import mirror_probe
    from shc.envs import scenarios as scen

    for name in ("ablation", "narrow", "cluttered"):
        lay = scen.make_layouts(name, scen.trial_keys(name, 0, 2))
        mir = mirror_probe.mirror_layout(lay)
        back = mirror_probe.mirror_layout(mir)
        for a, b in zip(jax.tree.leaves(lay), jax.tree.leaves(back)):
            np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
        np.testing.assert_allclose(np.asarray(mir.goal[:, 1]), -np.asarray(lay.goal[:, 1]))
        pts = np.random.default_rng(0).uniform([-1.0, -3.0], [7.0, 3.0], (40, 2))
        for t in range(2):
            o = jax.tree.map(lambda x: x[t], lay.obstacles)
            om = jax.tree.map(lambda x: x[t], mir.obstacles)
            d = np.stack([np.asarray(scen.axis_distance(p, o)) for p in pts])
            dm = np.stack([np.asarray(scen.axis_distance(p * [1, -1], om)) for p in pts])
            active = np.asarray(o.active)
            np.testing.assert_allclose(dm[:, active], d[:, active], atol=1e-5)
        empty = mirror_probe.without_obstacles(lay)
        assert not np.asarray(empty.obstacles.active).any()
        np.testing.assert_array_equal(np.asarray(empty.goal), np.asarray(lay.goal))
    xy = np.array([[0.0, 0.0], [1.0, 0.4], [2.0, -0.9], [3.0, 2.0]])
    alive = np.array([True, True, True, False])  # the dead step's y = 2 does not count
    assert mirror_probe.lateral_excursion(xy, alive, 4) == -0.9
    assert mirror_probe.lateral_excursion(xy, alive, 2) == 0.4
    assert mirror_probe.classify(0.8, 0.5, 0.3) == "mirrors"
    assert mirror_probe.classify(0.8, -0.5, 0.3) == "same world side"
    assert mirror_probe.classify(0.8, -0.2, 0.3) == "straight"


def test_reward_design_scores_a_straight_walk_by_hand_and_freezes_the_stop():
    """bench.reward_design: walking at the goal rule's velocity on an empty layout earns
    dt * (2 tracking_lin_vel + 0.5 tracking_ang_vel + 1 tangential_avoidance) per step
    (the comfort terms are 1 / 0 with nothing near, the progress term is off); stop_at
    freezes a trajectory from its first step inside the stand-off distance."""
    import jax
    import jax.numpy as jnp

    from bench import reward_design as rd
    from shc import metrics as metrics_lib
    from shc.envs import rewards
    from shc.envs import scenarios as scen

    layout = scen.make_layout("suspended", jax.random.PRNGKey(0))
    layout = layout.replace(
        obstacles=layout.obstacles.replace(active=jnp.zeros_like(layout.obstacles.active)),
        start=jnp.array([0.0, 0.0, 0.0]), goal=jnp.array([10.0, 0.0]))
    n, dt, g = 50, 0.02, 0.99
    t = jnp.arange(n, dtype=jnp.float32)
    xy = jnp.stack([0.8 * dt * (t + 1), jnp.zeros(n)], -1)
    no = jnp.zeros(n, bool)
    traj = metrics_lib.Trajectory(
        d_obs=jnp.full(n, 10.0), xy=xy, vel=jnp.tile(jnp.array([0.8, 0.0, 0.0]), (n, 1)),
        alive=jnp.ones(n, bool), reached=no, collision=no, fall=no, diverged=no,
        start_xy=jnp.zeros(2))
    scales = {k: rewards.default_scales()[k] for k in rd.TERMS
              if rewards.default_scales()[k] != 0.0}
    ret, cost = rd.score(traj, layout, rewards.RewardSettings(), scales, dt=dt, speed=0.8,
                         gamma=g, tail_steps=0, axis_z=(0.0, 1.3))
    per_step = dt * (2.0 + 0.5 + 1.0)
    assert float(ret) == pytest.approx(per_step * (1 - g ** n) / (1 - g), rel=1e-5)
    np.testing.assert_array_equal(np.asarray(cost), [0.0, 0.0])
    # stop_at: D_obs falls through 1.0 at step 20 -> standing at step 19's position after
    d = jnp.linspace(3.0, 0.1, n)
    k = int(np.argmax(np.asarray(d) < 1.0))
    stop = rd.stop_at(traj.replace(d_obs=d, alive=jnp.arange(n) < 40,
                                   collision=jnp.arange(n) == 39), 1.0)
    np.testing.assert_allclose(np.asarray(stop.xy[k:]), np.tile(np.asarray(xy[k - 1]),
                                                                (n - k, 1)))
    np.testing.assert_array_equal(np.asarray(stop.vel[k:]), 0.0)
    assert bool(jnp.all(stop.alive)) and not bool(jnp.any(stop.collision))
