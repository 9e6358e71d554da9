"""Learner / checkpoint / CLI tests on the toy CMDP (CPU).

The training step of the toy config is compiled once per session (module fixture)
and shared by the compile, resume, checkpoint, policy and learning tests.
"""

import copy
import glob
import json
import os
import re
import signal
import subprocess
import sys
import time
import zlib

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from configs import g1 as g1_configs
from shc.agents import CheckpointError, load_policy
from shc.agents import checkpoint as ckpt_lib
from shc.agents import learner as learner_lib
from shc.agents import networks as nets_lib
from shc.agents import normalizer as norm_lib
from shc.envs.toy import ToyEnv

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


@pytest.fixture(scope="module")
def setup():
    cfg = g1_configs.get_config("toy")
    env = ToyEnv(cfg.env)
    learner = learner_lib.make_learner(env, cfg)
    return cfg, env, learner


def _leaves_equal(a, b):
    la, lb = jax.tree.leaves(a), jax.tree.leaves(b)
    assert len(la) == len(lb)
    for x, y in zip(la, lb):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))


def test_train_step_compiles_once_and_runs_twice(setup):
    cfg, env, learner = setup
    state = learner.init(jax.random.PRNGKey(0))
    state, m1 = learner.train_step(state)
    state, m2 = learner.train_step(state)
    assert learner.train_step.trace_count() == 1
    if hasattr(learner.train_step.jitted, "_cache_size"):  # private jax API, if present
        assert learner.train_step.jitted._cache_size() == 1
    assert int(state.train_steps) == 2
    assert int(state.env_steps) == 2 * cfg.train.num_envs * cfg.train.unroll_length
    m2 = jax.device_get(m2)
    for k in ("rollout/reward", "rollout/cost/hazard", "rollout/cost/wall", "loss/policy",
              "loss/value", "loss/cost_value", "train/kl", "train/entropy", "train/clip_frac",
              "p3o/penalty/hazard", "p3o/active_frac/wall", "constraint/violation/hazard",
              "env/success", "episode_end/success", "env/reward/progress"):
        assert k in m2, k
    for k, v in m2.items():
        if not k.startswith(("episode", "episode_end")):
            assert np.isfinite(v), k


def test_collect_then_update_equals_train_step(setup):
    # The benchmark's two phases compose to the training step.
    cfg, env, learner = setup
    state = learner.init(jax.random.PRNGKey(3))
    ts = learner.train_step
    traj, new_ro, keys = ts.collect(state, ts.env_params)
    assert traj["reward"].shape == (cfg.train.unroll_length, cfg.train.num_envs)
    split_state, split_m = ts.update(state, traj, new_ro, keys)
    full_state, full_m = ts(state)
    for x, y in zip(jax.tree.leaves(split_state), jax.tree.leaves(full_state)):
        np.testing.assert_allclose(np.asarray(x), np.asarray(y), rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(float(split_m["loss/total"]), float(full_m["loss/total"]),
                               rtol=1e-5)


def test_warm_start_copies_matching_parameters_only(setup, tmp_path):
    # Stage 1 (the module's toy learner) -> stage 2 with other critic widths: actor,
    # encoder, GRU and normalizer come from stage 1; the critics, the optimizer, the
    # counters and the envs are the new run's own.
    cfg, env, learner = setup
    a = learner.init(jax.random.PRNGKey(11))
    for _ in range(2):
        a, _ = learner.train_step(a)
    ckpt_lib.Checkpointer(str(tmp_path / "stage1" / "checkpoints")).save(2, a, cfg, learner.spec)
    cfg2 = copy.deepcopy(cfg)
    with cfg2.unlocked():
        cfg2.agent.network.critic_hidden = (32,)
    learner2 = learner_lib.make_learner(env, cfg2)
    fresh = learner2.init(jax.random.PRNGKey(12))
    b, report = ckpt_lib.warm_start(fresh, str(tmp_path / "stage1"), learner2.spec)
    assert report["step"] == 2 and report["copied"] > 0
    assert report["fresh"] and all("critic" in p for p in report["fresh"]), report["fresh"]
    _leaves_equal(b.params["actor"], a.params["actor"])
    _leaves_equal(b.params["gru"], a.params["gru"])
    _leaves_equal(b.normalizer, a.normalizer)
    _leaves_equal(b.params["reward_critic"], fresh.params["reward_critic"])
    _leaves_equal(b.opt_state, fresh.opt_state)
    assert int(b.train_steps) == 0
    b, _ = learner2.train_step(b)  # the warm-started state trains
    with pytest.raises(CheckpointError, match="no such folder"):
        ckpt_lib.warm_start(fresh, str(tmp_path / "nowhere"), learner2.spec)
    spec = dict(learner2.spec, observation_spec={"proprio": [[3], "float32"]})
    with pytest.raises(CheckpointError, match="observation spec"):
        ckpt_lib.warm_start(fresh, str(tmp_path / "stage1"), spec)
    # through the trainer: a new run with train.init_from says so and logs it per chunk
    from shc import train as train_lib
    with cfg2.unlocked():
        cfg2.train.init_from = str(tmp_path / "stage1")
        cfg2.train.num_train_steps = 1
        cfg2.train.export_policy = False
    with cfg2.unlocked():  # a mistyped source is refused before anything is written
        cfg2.train.init_from = str(tmp_path / "stage1_typo")
    with pytest.raises(CheckpointError, match="stage1_typo.*no such folder"):
        train_lib.train(cfg2, str(tmp_path / "stage2"), log=lambda s: None)
    assert not (tmp_path / "stage2").exists()
    with cfg2.unlocked():
        cfg2.train.init_from = str(tmp_path / "stage1")
    lines = []
    train_lib.train(cfg2, str(tmp_path / "stage2"), log=lines.append)
    assert any(x.startswith("parameters and normalizer from") for x in lines), lines
    with open(tmp_path / "stage2" / "chunks.jsonl") as f:
        assert json.loads(f.readline())["init_from"].endswith("checkpoints@2")
    # launched again, the workdir resumes its own checkpoint and says init_from is ignored
    with cfg2.unlocked():
        cfg2.train.num_train_steps = 2
    lines = []
    train_lib.train(cfg2, str(tmp_path / "stage2"), log=lines.append)
    assert any(x.startswith("resumed from step 1") for x in lines), lines
    assert any("train.init_from=" in x and "ignored" in x for x in lines), lines


def _one_step_export(setup, path, seed: int, with_run_state: bool = False):
    """A state after one train step from ``seed`` and its export with critics (step 1)
    at ``path`` (with its run state if asked) -> (state, export path)."""
    cfg, _, learner = setup
    a, _ = learner.train_step(learner.init(jax.random.PRNGKey(seed)))
    host = jax.device_get(a)
    run_state = ckpt_lib.run_leaves(host) if with_run_state else None
    return a, ckpt_lib.export_policy(str(path), host.params, host.normalizer, cfg,
                                     learner.spec, critics=True, step=1, run_state=run_state)


def test_warm_start_from_other_costs_keeps_the_cost_head_fresh(setup, tmp_path):
    # A source trained with other costs (here the same two, in the other order, so every
    # shape matches): its cost critic's output layer would predict the wrong costs, so it
    # stays fresh; the layers below it are copied. Its run (per-cost Lagrange
    # multipliers) cannot be continued.
    cfg, env, learner = setup
    a, full = _one_step_export(setup, tmp_path / "full", 31, with_run_state=True)
    spec = dict(learner.spec, cost_names=list(reversed(learner.spec["cost_names"])))
    fresh = learner.init(jax.random.PRNGKey(32))
    b, report = ckpt_lib.warm_start(fresh, full, spec)
    assert sorted(report["fresh"]) == [f"{ckpt_lib.COST_HEAD}['bias']",
                                       f"{ckpt_lib.COST_HEAD}['kernel']"], report["fresh"]
    _leaves_equal(b.params["cost_critic"]["out"], fresh.params["cost_critic"]["out"])
    kept = {k: v for k, v in a.params["cost_critic"].items() if k != "out"}
    assert kept
    _leaves_equal({k: b.params["cost_critic"][k] for k in kept}, kept)
    _leaves_equal(b.params["actor"], a.params["actor"])
    with pytest.raises(CheckpointError, match="trained with the costs"):
        ckpt_lib.warm_start(fresh, full, spec, continue_run=True)
    # the same costs: everything copied, as before
    _, report = ckpt_lib.warm_start(fresh, full, learner.spec)
    assert report["fresh"] == []


def test_warm_start_from_a_policy_export(setup, tmp_path):
    # The committed copy of a training run is a policy export with its critics: a run
    # warm-started from it gets every parameter and the normalizer; from an actor-only
    # export, the critics stay fresh.
    cfg, env, learner = setup
    a, full = _one_step_export(setup, tmp_path / "full", 21)
    host = jax.device_get(a)
    actor = ckpt_lib.export_policy(str(tmp_path / "actor"), host.params, host.normalizer, cfg,
                                   learner.spec)
    fresh = learner.init(jax.random.PRNGKey(22))
    b, report = ckpt_lib.warm_start(fresh, full, learner.spec)
    assert report == {"source": full, "step": 1, "copied": len(jax.tree.leaves(
        (a.params, a.normalizer))), "fresh": [], "continued": []}
    _leaves_equal(b.params, a.params)
    _leaves_equal(b.normalizer, a.normalizer)
    _leaves_equal(b.opt_state, fresh.opt_state)
    c, report = ckpt_lib.warm_start(fresh, actor, learner.spec)
    assert report["step"] == -1 and report["fresh"]
    assert all("critic" in p for p in report["fresh"]), report["fresh"]
    _leaves_equal(c.params["actor"], a.params["actor"])
    _leaves_equal(c.params["reward_critic"], fresh.params["reward_critic"])
    # the export is what load_policy reads as before
    policy, params, carry = load_policy(full)
    assert set(params["params"]) == set(ckpt_lib.load_policy(actor)[1]["params"])
    (tmp_path / "full" / ckpt_lib.POLICY_FILE).write_bytes(b"damaged")
    with pytest.raises(CheckpointError, match="corrupted"):
        ckpt_lib.warm_start(fresh, full, learner.spec)


def test_continue_a_run_from_its_export(tmp_path):
    # The committed copy of a run (an export with critics, written by shc.train) also
    # holds its schedule: a run started from it with train.init_continue carries on at
    # its train step, learning rate, Lagrange multipliers and per-env curriculum levels
    # (the toy's curriculum on: one level for all envs); Adam's moments and the envs
    # are fresh.
    from shc import train as train_lib
    cfg = g1_configs.get_config("toy")
    with cfg.unlocked():
        cfg.env.curriculum = True
        cfg.agent.algo = "ppo_lag"  # multipliers that move
        cfg.agent.lagrange_init = 0.3
        cfg.train.num_envs, cfg.train.num_train_steps = 8, 2
        cfg.train.export_critics = True
    a = train_lib.train(copy.deepcopy(cfg), str(tmp_path / "one"), log=lambda m: None)
    export = str(tmp_path / "one" / "policy")
    with open(os.path.join(export, ckpt_lib.POLICY_META)) as f:
        meta = json.load(f)
    assert meta["run_state"] == sorted(ckpt_lib.run_leaves(a))
    assert ckpt_lib.LEARNING_RATE_LEAF in meta["run_state"] and ".train_steps" in meta["run_state"]
    assert any(k.startswith(".curriculum") for k in meta["run_state"])
    level = np.asarray(a.curriculum["level"])
    cfg2 = copy.deepcopy(cfg)
    with cfg2.unlocked():
        cfg2.train.init_from, cfg2.train.init_continue = export, True
        cfg2.train.num_train_steps = 2  # a continued run is at step 2 already: no step
        cfg2.train.export_policy = False
    # a critic warm-up counts from train step 0: one of 2 steps would never hold the actor
    bad = copy.deepcopy(cfg2)
    with bad.unlocked():
        bad.agent.critic_warmup_steps = 2
    with pytest.raises(ValueError, match=r"critic_warmup_steps=2 counts from train step 0.*"
                                         r"at step 2: the actor would never be held"):
        train_lib.train(bad, str(tmp_path / "warm"), log=lambda m: None)
    lines = []
    b = train_lib.train(cfg2, str(tmp_path / "two"), log=lines.append)
    assert int(b.train_steps) == 2 and int(b.env_steps) == int(a.env_steps)
    np.testing.assert_array_equal(np.asarray(b.curriculum["level"]), level)
    np.testing.assert_array_equal(np.asarray(b.lagrange), np.asarray(a.lagrange))
    lr = lambda s: float(s.opt_state.hyperparams["learning_rate"])  # noqa: E731
    assert lr(b) == lr(a)
    _leaves_equal(b.params, a.params)
    assert any(x.startswith("continuing that run at train step 2") for x in lines), lines
    assert not any(x.startswith("warning: the env config differs") for x in lines), lines
    assert not os.path.exists(tmp_path / "two" / "chunks.jsonl")  # no step trained
    # one more step trains from there; the chunk line says it continued
    with cfg2.unlocked():
        cfg2.train.num_train_steps = 3
        cfg2.env.action_cost = 0.02  # the continued run's reward changes: said, not refused
    lines = []
    c = train_lib.train(copy.deepcopy(cfg2), str(tmp_path / "three"), log=lines.append)
    assert ("warning: the env config differs from the run being continued in 1 key(s): "
            "action_cost: 0.01 -> 0.02") in lines, lines
    assert int(c.train_steps) == 3
    with open(tmp_path / "three" / "chunks.jsonl") as f:
        rec = json.loads(f.readline())
    assert rec["start_step"] == 2 and rec["end_step"] == 3 and rec["init_continue"] is True
    # shipping drops the schedule with the critics; inference still loads the export
    from shc.agents.checkpoint import ship_policy
    shipped = ship_policy(export, str(tmp_path / "shipped"))
    with open(os.path.join(shipped, ckpt_lib.POLICY_META)) as f:
        assert "run_state" not in json.load(f)
    load_policy(export)
    # warm_start itself: each run leaf comes from the export (values set apart from
    # any a fresh run or the source could hold by chance)
    learner = learner_lib.make_learner(ToyEnv(cfg.env), cfg)
    fresh = learner.init(jax.random.PRNGKey(1))
    host = jax.device_get(a)
    rs = dict(ckpt_lib.run_leaves(a), **{
        ".curriculum['level']": np.float32(0.37), ".train_steps": np.int32(41),
        ".lagrange": np.float32([0.5, 1.5]), ckpt_lib.LEARNING_RATE_LEAF: np.float32(2e-4)})
    marked = ckpt_lib.export_policy(str(tmp_path / "marked"), host.params, host.normalizer,
                                    cfg, learner.spec, critics=True, step=41, run_state=rs)
    d, report = ckpt_lib.warm_start(fresh, marked, learner.spec, continue_run=True)
    assert sorted(report["continued"]) == sorted(rs)
    assert float(d.curriculum["level"]) == np.float32(0.37) and int(d.train_steps) == 41
    np.testing.assert_array_equal(np.asarray(d.lagrange), np.float32([0.5, 1.5]))
    assert lr(d) == np.float32(2e-4)
    _leaves_equal(d.opt_state.inner_state, fresh.opt_state.inner_state)  # Adam: fresh
    d, report = ckpt_lib.warm_start(fresh, marked, learner.spec)  # a new stage: no
    assert report["continued"] == [] and int(d.train_steps) == 0
    # the G1's curriculum state: its per-env statistics continue (its settings are not
    # state: the new run's config gives them)
    from shc.envs import curriculum as cur_lib
    c_src, c_new = cur_lib.default_config(), cur_lib.default_config()
    c_src.init_spread = 1.0
    src = a.replace(curriculum=cur_lib.init(8, c_src))
    src = src.replace(curriculum=src.curriculum.replace(
        episodes=jnp.arange(8, dtype=jnp.int32), success_rate=jnp.full(8, 0.25)))
    g1_like = ckpt_lib.export_policy(str(tmp_path / "g1_like"), host.params, host.normalizer,
                                     cfg, learner.spec, critics=True,
                                     run_state=ckpt_lib.run_leaves(src))
    target = fresh.replace(curriculum=cur_lib.init(8, c_new))
    d, report = ckpt_lib.warm_start(target, g1_like, learner.spec, continue_run=True)
    assert {k for k in report["continued"] if k.startswith(".curriculum")} == {
        ".curriculum.level", ".curriculum.episodes", ".curriculum.success_rate"}
    np.testing.assert_array_equal(np.asarray(d.curriculum.level), np.asarray(src.curriculum.level))
    assert np.ptp(np.asarray(d.curriculum.level)) == 1.0  # spread over [0, 1], not the fresh 0
    np.testing.assert_array_equal(np.asarray(d.curriculum.episodes), np.arange(8))
    np.testing.assert_allclose(np.asarray(d.curriculum.success_rate), 0.25)
    # what cannot be continued says why
    actor_only = ckpt_lib.export_policy(str(tmp_path / "actor"), host.params, host.normalizer,
                                        cfg, learner.spec)
    with pytest.raises(CheckpointError, match="no run state to continue"):
        ckpt_lib.warm_start(fresh, actor_only, learner.spec, continue_run=True)
    with pytest.raises(CheckpointError, match=r"cannot continue its run: \.lagrange is \[2\]"):
        ckpt_lib.warm_start(fresh.replace(lagrange=jnp.zeros(3)), export, learner.spec,
                            continue_run=True)
    with pytest.raises(ValueError, match="not run leaves"):
        ckpt_lib.export_policy(str(tmp_path / "bad"), host.params, host.normalizer, cfg,
                               learner.spec, run_state={".rng": np.zeros(2, np.uint32)})
    # through the trainer, a constant rate is the config's, as on an exact resume; a
    # KL-adaptive one continues from the export (here the marked 2e-4)
    with cfg2.unlocked():
        cfg2.train.init_from, cfg2.train.num_train_steps = marked, 41
    lines = []
    e = train_lib.train(copy.deepcopy(cfg2), str(tmp_path / "five"), log=lines.append)
    assert int(e.train_steps) == 41 and lr(e) == np.float32(cfg.agent.learning_rate)
    assert any(x.startswith("learning rate from the config") for x in lines), lines
    with cfg2.unlocked():
        cfg2.agent.lr_schedule = "adaptive"
    e = train_lib.train(copy.deepcopy(cfg2), str(tmp_path / "six"), log=lines.append)
    assert lr(e) == np.float32(2e-4)
    with cfg2.unlocked():
        cfg2.train.init_from = ""
    with pytest.raises(ValueError, match="init_continue=True needs train.init_from"):
        train_lib.train(cfg2, str(tmp_path / "four"), log=lambda m: None)
    # train.init_std_floor raises the warm start's action stds below it to it (here the
    # median, so some are raised and some are not); the other parameters are the source's
    a_log = np.asarray(a.params["log_std"])
    floor = float(np.median(np.exp(a_log)))
    lo = np.log(floor).astype(a_log.dtype)
    raised = int(np.sum(a_log < lo))
    assert 0 < raised < a_log.size
    with cfg2.unlocked():
        cfg2.train.init_from, cfg2.train.init_std_floor = marked, floor
    lines = []
    f = train_lib.train(copy.deepcopy(cfg2), str(tmp_path / "seven"), log=lines.append)
    np.testing.assert_array_equal(np.asarray(f.params["log_std"]), np.maximum(a_log, lo))
    _leaves_equal({k: v for k, v in f.params.items() if k != "log_std"},
                  {k: v for k, v in a.params.items() if k != "log_std"})
    assert any(x.startswith(f"action std floor {floor:g}: {raised} of {a_log.size} stds raised")
               for x in lines), lines
    with cfg2.unlocked():
        cfg2.train.init_std_floor = -0.1
    with pytest.raises(ValueError, match="init_std_floor must be >= 0"):
        train_lib.train(copy.deepcopy(cfg2), str(tmp_path / "eight"), log=lambda m: None)
    with cfg2.unlocked():
        cfg2.train.init_std_floor = 10.0  # above e^2, the policy's std clip
    with pytest.raises(ValueError, match="outside the policy's std range"):
        train_lib.train(copy.deepcopy(cfg2), str(tmp_path / "eight"), log=lambda m: None)
    assert not (tmp_path / "eight").exists()  # refused before anything was written
    with cfg2.unlocked():
        cfg2.train.init_from, cfg2.train.init_continue, cfg2.train.init_std_floor = "", False, 0.5
    with pytest.raises(ValueError, match="init_std_floor needs train.init_from"):
        train_lib.train(cfg2, str(tmp_path / "nine"), log=lambda m: None)


def test_resume_takes_the_curriculum_settings_from_the_config():
    # The curriculum state (what a checkpoint holds) is its per-env statistics only; the
    # settings (step sizes, bounds) come from the config at every update, so a run
    # resumed with an override such as env.curriculum.step_down follows it.
    import dataclasses

    from shc.envs import curriculum as cur_lib
    saved_cfg, cfg = cur_lib.default_config(), cur_lib.default_config()
    saved_cfg.init_spread, cfg.step_down, cfg.max_level = 1.0, 0.05, 0.8
    saved = cur_lib.init(6, saved_cfg)  # levels 0, 0.2, ..., 1
    saved = saved.replace(episodes=jnp.arange(6, dtype=jnp.int32))
    assert [f.name for f in dataclasses.fields(saved)] == ["level", "episodes", "success_rate"]
    done = jnp.ones(6)
    success = jnp.array([1.0, 0, 0, 1, 0, 1])
    failure = 1.0 - success
    new = cur_lib.update(saved, done, success, failure, cfg)
    was = np.asarray(saved.level)
    want = np.clip(np.where(np.asarray(success) > 0, was + cfg.step_up, was - 0.05), 0.0, 0.8)
    np.testing.assert_allclose(np.asarray(new.level), want, atol=1e-6)  # 0.05 down, 0.8 cap
    np.testing.assert_array_equal(np.asarray(new.episodes), np.arange(6) + 1)


def test_resume_takes_a_constant_learning_rate_from_the_config(tmp_path):
    # optax holds the learning rate in the checkpointed optimizer state: on resume with
    # the constant schedule an agent.learning_rate override applies (and says so); the
    # KL-adaptive rate is state and continues (the log says that too).
    from shc import train as train_lib
    cfg = g1_configs.get_config("toy")
    with cfg.unlocked():
        cfg.train.num_envs, cfg.train.num_train_steps = 8, 1
        cfg.train.export_policy = False
    train_lib.train(copy.deepcopy(cfg), str(tmp_path / "run"), log=lambda m: None)
    lr = lambda s: float(s.opt_state.hyperparams["learning_rate"])  # noqa: E731
    with cfg.unlocked():
        cfg.train.num_train_steps = 2
        cfg.agent.learning_rate = 1e-3  # the toy's: 3e-3
    lines = []
    s = train_lib.train(copy.deepcopy(cfg), str(tmp_path / "run"), log=lines.append)
    assert int(s.train_steps) == 2 and lr(s) == np.float32(1e-3)
    assert "learning rate from the config: 0.001 (the checkpoint's: 0.003)" in lines, lines
    assert not any(x.startswith("warning: the env config differs") for x in lines), lines
    with cfg.unlocked():
        cfg.train.num_train_steps = 3
        cfg.agent.lr_schedule = "adaptive"
        cfg.env.goal_bonus = 3.0  # and an env key changed on resume is said
    lines = []
    s = train_lib.train(copy.deepcopy(cfg), str(tmp_path / "run"), log=lines.append)
    assert any(x.startswith("learning rate continues at") for x in lines), lines
    assert ("warning: the env config differs from this run's last launch in 1 key(s): "
            "goal_bonus: 2.0 -> 3.0") in lines, lines


def test_ship_policy_drops_the_critics_of_an_export(setup, tmp_path, capsys):
    # policies/<name> is the actor-only copy of a run's export with critics: the same
    # bytes an actor-only export of the same parameters would hold, config and step kept.
    cfg, env, learner = setup
    a = jax.device_get(learner.train_step(learner.init(jax.random.PRNGKey(23)))[0])
    full = ckpt_lib.export_policy(str(tmp_path / "full"), a.params, a.normalizer, cfg,
                                  learner.spec, critics=True, step=1)
    actor = ckpt_lib.export_policy(str(tmp_path / "actor"), a.params, a.normalizer, cfg,
                                   learner.spec, step=1)
    assert ckpt_lib.main(["ship", full, str(tmp_path / "shipped")]) == 0
    assert "actor + normalizer" in capsys.readouterr().out
    shipped = tmp_path / "shipped"
    read = lambda d, f: open(os.path.join(d, f), "rb").read()  # noqa: E731
    assert read(shipped, ckpt_lib.POLICY_FILE) == read(actor, ckpt_lib.POLICY_FILE)
    assert len(read(shipped, ckpt_lib.POLICY_FILE)) < len(read(full, ckpt_lib.POLICY_FILE))
    meta = json.loads(read(shipped, ckpt_lib.POLICY_META))
    want = json.loads(read(actor, ckpt_lib.POLICY_META))
    assert meta.pop("shipped_from") == full
    assert meta == want  # includes_critics False, crc32 of the new blob, step 1
    obs = jax.tree.map(lambda x: x[0], a.rollout.env_state.obs)
    acts = [np.asarray(jax.jit(p)(q, c, obs)[0])
            for p, q, c in (load_policy(full), load_policy(str(shipped)))]
    np.testing.assert_array_equal(acts[0], acts[1])
    with pytest.raises(CheckpointError, match="not a policy export"):
        ckpt_lib.ship_policy(str(tmp_path), str(tmp_path / "x"))
    with pytest.raises(CheckpointError, match="both"):
        ckpt_lib.ship_policy(full, full)


def test_critic_warmup_leaves_the_actor_as_it_is(setup):
    cfg, env, _ = setup
    cfg = copy.deepcopy(cfg)
    with cfg.unlocked():
        cfg.agent.critic_warmup_steps = 2
        cfg.agent.lr_schedule = "adaptive"
    learner = learner_lib.make_learner(env, cfg)
    state = learner.init(jax.random.PRNGKey(5))
    hosts, ms = [jax.device_get(state)], []   # host copies: train_step donates its input
    for _ in range(3):
        state, m = learner.train_step(state)
        hosts.append(jax.device_get(state))
        ms.append(float(m["train/actor_on"]))
    assert ms == [0.0, 0.0, 1.0]
    lr0 = float(hosts[0].opt_state.hyperparams["learning_rate"])

    def same(a, b, k):
        return all(np.array_equal(x, y) for x, y in zip(jax.tree.leaves(a.params[k]),
                                                        jax.tree.leaves(b.params[k])))

    actor = ("point_encoder", "gru", "actor", "log_std")
    for s in hosts[1:3]:
        for k in hosts[0].params:  # the actor is frozen, the critics learn
            assert same(s, hosts[0], k) == (k in actor), k
        assert float(s.opt_state.hyperparams["learning_rate"]) == lr0
    assert not same(hosts[3], hosts[2], "actor")  # after the warm-up the actor learns

    # The actor's Adam state (step count, moments) stays at its init through the warm-up,
    # so its first step afterwards is a first Adam step (not one bias-corrected for the
    # critics' steps: 1.6-3x too large); the critics' state moves on.
    def opt_leaves(s, actor_part):
        flat = jax.tree_util.tree_flatten_with_path(s.opt_state)[0]
        return [np.asarray(x) for p, x in flat
                if (learner_lib.ACTOR_OPT_STATE in jax.tree_util.keystr(p)) == actor_part]

    for s in hosts[1:3]:
        for x, y in zip(opt_leaves(s, True), opt_leaves(hosts[0], True)):
            np.testing.assert_array_equal(x, y)
        assert any(not np.array_equal(x, y) for x, y in zip(opt_leaves(s, False),
                                                             opt_leaves(hosts[0], False)))
    counts = [int(x) for x in opt_leaves(hosts[3], True) if x.dtype == np.int32]
    assert counts and set(counts) == {cfg.agent.num_epochs * cfg.agent.num_minibatches}


def test_update_replays_the_rollout_and_timeouts_bootstrap_their_final_state(setup):
    """The update's forward pass over an unroll (from the carry stored at its start, GRU
    reset where ``first``) gives the rollout's log-probs and values; ``next_value`` is
    the next step's value within an episode and, at a time-out, the value of the final
    observation (not of the reset state that follows it)."""
    cfg, _, _ = setup
    cfg = copy.deepcopy(cfg)
    with cfg.unlocked():
        cfg.train.num_envs, cfg.train.unroll_length = 8, 16
        cfg.env.episode_length = 7  # time-outs inside the unroll
    env = ToyEnv(cfg.env)
    learner = learner_lib.make_learner(env, cfg)
    state = learner.init(jax.random.PRNGKey(0))
    for _ in range(2):
        state, _ = learner.train_step(state)
    host = jax.device_get(state)
    traj, _, _ = learner.train_step.collect(state, learner.train_step.env_params)
    traj = jax.device_get(traj)
    obs = norm_lib.normalize(host.normalizer, traj["obs"], cfg.agent.obs_clip)
    out, _ = learner.networks.apply(host.params, obs, host.rollout.carry, traj["first"])
    logp = nets_lib.gaussian_log_prob(out["mean"], out["log_std"], traj["action"])
    np.testing.assert_allclose(logp, traj["logp"], atol=1e-4)
    np.testing.assert_allclose(out["value"], traj["value"], atol=1e-4)
    np.testing.assert_allclose(out["cost_value"], traj["cost_value"], atol=1e-4)
    np.testing.assert_array_equal(traj["first"][1:], traj["done"][:-1])
    within = traj["done"][:-1] == 0
    np.testing.assert_allclose(traj["next_value"][:-1][within], traj["value"][1:][within],
                               atol=1e-5)
    timeout = (traj["truncated"][:-1] > 0)
    assert timeout.sum() >= 8  # every env timed out at least once
    gap = np.abs(traj["next_value"][:-1] - traj["value"][1:])[timeout]
    assert np.all(gap > 1e-6), gap  # the final observation's value, not the reset state's


def test_exact_resume_bit_for_bit(setup, tmp_path):
    cfg, env, learner = setup
    key = jax.random.PRNGKey(7)
    a = learner.init(key)
    for _ in range(4):
        a, _ = learner.train_step(a)
    b = learner.init(key)
    for _ in range(2):
        b, _ = learner.train_step(b)
    ckpt_lib.Checkpointer(str(tmp_path / "ck")).save(2, b, cfg, learner.spec)
    del b
    template = jax.eval_shape(learner.init, key)
    c = ckpt_lib.Checkpointer(str(tmp_path / "ck")).restore(template, cfg, learner.spec)
    assert int(c.train_steps) == 2
    for _ in range(2):
        c, _ = learner.train_step(c)
    _leaves_equal(a, c)
    assert learner.train_step.trace_count() == 1  # the restored state did not retrace


def test_resume_without_env_state(setup, tmp_path):
    cfg, env, learner = setup
    s = learner.init(jax.random.PRNGKey(1))
    s, _ = learner.train_step(s)
    ck = ckpt_lib.Checkpointer(str(tmp_path / "ck"), include_env_state=False)
    ck.save(1, s, cfg, learner.spec)
    meta = ck.read_meta(1)
    assert not meta["includes_env_state"]
    assert not any(leaf["path"].startswith(".rollout") for leaf in meta["leaves"])
    r = ck.restore(jax.eval_shape(learner.init, jax.random.PRNGKey(1)), cfg, learner.spec)
    assert r.rollout is None
    _leaves_equal(r.params, s.params)
    r = r.replace(rollout=learner.init_rollout(jax.random.PRNGKey(5), r.curriculum))
    r, m = learner.train_step(r)
    assert np.isfinite(float(m["loss/total"]))
    assert learner.train_step.trace_count() == 1


@pytest.fixture(scope="module")
def saved(setup, tmp_path_factory):
    cfg, env, learner = setup
    d = str(tmp_path_factory.mktemp("saved") / "ck")
    s = learner.init(jax.random.PRNGKey(3))
    s, _ = learner.train_step(s)
    host = jax.device_get(s)
    ckpt_lib.Checkpointer(d).save(1, s, cfg, learner.spec)
    return d, host


def _copy_ck(src, dst):
    import shutil

    shutil.copytree(src, dst)
    return dst


def test_mismatched_checkpoint_names_the_mismatch(setup, saved, tmp_path):
    cfg, env, learner = setup
    d, _ = saved
    # different network size
    cfg2 = copy.deepcopy(cfg)
    cfg2.agent.network.gru_size = 8
    l2 = learner_lib.make_learner(env, cfg2)
    with pytest.raises(CheckpointError, match=r"agent\.network\.gru_size.*16.*8"):
        ckpt_lib.Checkpointer(d).restore(jax.eval_shape(l2.init, jax.random.PRNGKey(0)), cfg2,
                                         l2.spec)
    # different algorithm
    cfg3 = copy.deepcopy(cfg)
    cfg3.agent.algo = "ppo_lag"
    l3 = learner_lib.make_learner(env, cfg3)
    with pytest.raises(CheckpointError, match=r"agent\.algo"):
        ckpt_lib.Checkpointer(d).restore(jax.eval_shape(l3.init, jax.random.PRNGKey(0)), cfg3,
                                         l3.spec)
    # different observation spec (no LiDAR)
    cfg4 = copy.deepcopy(cfg)
    cfg4.env.lidar = False
    env4 = ToyEnv(cfg4.env)
    l4 = learner_lib.make_learner(env4, cfg4)
    with pytest.raises(CheckpointError, match=r"spec\.observation_spec\.lidar"):
        ckpt_lib.Checkpointer(d).restore(jax.eval_shape(l4.init, jax.random.PRNGKey(0)), cfg4,
                                         l4.spec)
    # a different number of envs matters only when env states are restored
    cfg5 = copy.deepcopy(cfg)
    cfg5.train.num_envs = 32
    l5 = learner_lib.make_learner(env, cfg5)
    with pytest.raises(CheckpointError, match=r"train\.num_envs"):
        ckpt_lib.Checkpointer(d).restore(jax.eval_shape(l5.init, jax.random.PRNGKey(0)), cfg5,
                                         l5.spec)
    r = ckpt_lib.Checkpointer(d, include_env_state=False).restore(
        jax.eval_shape(l5.init, jax.random.PRNGKey(0)), cfg5, l5.spec)
    assert r.rollout is None
    # another variant: a run changes variant by a warm start (train.init_from), not a resume
    cfg7 = copy.deepcopy(cfg)
    cfg7.variant = "locomotion"
    with pytest.raises(CheckpointError, match=r'variant: checkpoint has "toy"'):
        ckpt_lib.Checkpointer(d).restore(jax.eval_shape(learner.init, jax.random.PRNGKey(0)),
                                         cfg7, learner.spec)
    # harmless changes (learning rate, training length) are accepted
    cfg6 = copy.deepcopy(cfg)
    cfg6.agent.learning_rate = 1e-4
    cfg6.train.num_train_steps = 10_000
    ckpt_lib.Checkpointer(d).restore(jax.eval_shape(learner.init, jax.random.PRNGKey(0)), cfg6,
                                     learner.spec)


def test_corrupted_checkpoint_gives_clear_error(setup, saved, tmp_path):
    cfg, env, learner = setup
    d, _ = saved
    template = jax.eval_shape(learner.init, jax.random.PRNGKey(0))
    # corrupted array data
    bad = _copy_ck(d, str(tmp_path / "bad_data"))
    files = [f for f in glob.glob(os.path.join(bad, "1", "state", "**", "*"), recursive=True)
             if os.path.isfile(f) and "/d/" in f]
    assert files
    for f in files:
        size = os.path.getsize(f)
        with open(f, "r+b") as fh:
            fh.seek(size // 2)
            fh.write(os.urandom(max(size // 4, 8)))
    with pytest.raises(CheckpointError, match="corrupted"):
        ckpt_lib.Checkpointer(bad).restore(template, cfg, learner.spec)
    # truncated metadata
    bad2 = _copy_ck(d, str(tmp_path / "bad_meta"))
    meta_file = os.path.join(bad2, "1", "meta", "metadata")
    with open(meta_file, "r+b") as fh:
        fh.truncate(os.path.getsize(meta_file) // 2)
    with pytest.raises(CheckpointError, match="corrupted"):
        ckpt_lib.Checkpointer(bad2).restore(template, cfg, learner.spec)
    # missing array files
    bad3 = _copy_ck(d, str(tmp_path / "bad_missing"))
    for f in glob.glob(os.path.join(bad3, "1", "state", "**", "d", "*"), recursive=True):
        os.remove(f)
    with pytest.raises(CheckpointError, match="corrupted"):
        ckpt_lib.Checkpointer(bad3).restore(template, cfg, learner.spec)


def test_load_policy_from_checkpoint_and_export(setup, saved, tmp_path):
    cfg, env, learner = setup
    d, host = saved
    ckpt_lib.export_policy(str(tmp_path / "export"), host.params, host.normalizer, cfg,
                           learner.spec)
    size = sum(os.path.getsize(f) for f in glob.glob(str(tmp_path / "export" / "*")))
    assert size < 1_000_000
    obs = jax.tree.map(lambda x: x[0], host.rollout.env_state.obs)
    outs = []
    for src in (d, str(tmp_path / "export")):
        policy, params, carry = load_policy(src)
        step = jax.jit(policy)
        a1, c1 = step(params, carry, obs)
        a2, _ = step(params, c1, obs)
        assert a1.shape == (env.action_size,)
        assert c1["gru"].shape == carry["gru"].shape
        outs.append((np.asarray(a1), np.asarray(a2)))
    np.testing.assert_array_equal(outs[0][0], outs[1][0])
    np.testing.assert_array_equal(outs[0][1], outs[1][1])
    # the deterministic action is the network's mean on normalized observations
    obs_n = norm_lib.normalize(host.normalizer, obs, cfg.agent.obs_clip)
    out, _ = learner.networks.apply_step(host.params, obs_n, learner.networks.init_carry(()),
                                         jnp.zeros(()))
    np.testing.assert_allclose(outs[0][0], out["mean"], rtol=1e-5, atol=1e-6)
    # batched use: vmap over envs
    policy, params, carry = load_policy(str(tmp_path / "export"))
    batch_obs = host.rollout.env_state.obs
    n = batch_obs["proprio"].shape[0]
    carries = jax.tree.map(lambda c: jnp.broadcast_to(c, (n,) + c.shape), carry)
    acts, _ = jax.jit(jax.vmap(policy, in_axes=(None, 0, 0)))(params, carries, batch_obs)
    np.testing.assert_allclose(acts[0], outs[0][0], rtol=1e-5, atol=1e-6)
    with pytest.raises(CheckpointError):
        load_policy(str(tmp_path))


def test_policy_export_holds_the_actor_only(setup, saved, tmp_path):
    """The export drops the critics; a format-1 export (all params) still loads."""
    import flax.serialization

    from shc.agents.networks import ACTOR_PARAMS

    cfg, env, learner = setup
    _, host = saved
    out = ckpt_lib.export_policy(str(tmp_path / "v2"), host.params, host.normalizer, cfg,
                                 learner.spec)
    blob = open(os.path.join(out, ckpt_lib.POLICY_FILE), "rb").read()
    assert set(flax.serialization.msgpack_restore(blob)["params"]) == set(ACTOR_PARAMS)
    assert {"reward_critic", "cost_critic"} <= set(host.params)
    # a version-1 export, as written before: every parameter
    v1 = tmp_path / "v1"
    v1.mkdir()
    blob1 = flax.serialization.to_bytes(jax.device_get(
        {"params": host.params, "normalizer": host.normalizer}))
    meta = json.load(open(os.path.join(out, ckpt_lib.POLICY_META)))
    meta.update(format_version=1, crc32=zlib.crc32(blob1) & 0xFFFFFFFF)
    (v1 / ckpt_lib.POLICY_FILE).write_bytes(blob1)
    (v1 / ckpt_lib.POLICY_META).write_text(json.dumps(meta))
    obs = jax.tree.map(lambda x: x[0], host.rollout.env_state.obs)
    acts = []
    for src in (out, str(v1)):
        policy, params, carry = load_policy(src)
        assert set(params["params"]) == set(ACTOR_PARAMS)
        acts.append(np.asarray(jax.jit(policy)(params, carry, obs)[0]))
    np.testing.assert_array_equal(acts[0], acts[1])
    # a wrong-shaped array is named, not silently accepted
    bad = jax.tree.map(np.asarray, jax.device_get(host.params))
    bad = dict(bad, log_std=np.zeros(env.action_size + 1, np.float32))
    ckpt_lib.export_policy(str(tmp_path / "bad"), bad, host.normalizer, cfg, learner.spec)
    with pytest.raises(CheckpointError, match="does not match its config"):
        load_policy(str(tmp_path / "bad"))


def test_a_killed_export_leaves_one_readable_policy(setup, saved, tmp_path, monkeypatch):
    """Re-exporting over an export: a process killed before the new pair's first rename
    leaves the old export, one killed between the two renames the new one (its
    ``policy.json`` still staged beside it); never a blob beside another blob's checksum."""
    cfg, env, learner = setup
    _, host = saved
    obs = jax.tree.map(lambda x: x[0], host.rollout.env_state.obs)

    def act(path):
        policy, params, carry = load_policy(path)
        return np.asarray(jax.jit(policy)(params, carry, obs)[0])

    old_params = jax.tree.map(np.asarray, jax.device_get(host.params))
    new_params = dict(old_params, actor=jax.tree.map(lambda x: x * 0.5, old_params["actor"]))
    real_replace = os.replace

    class Killed(Exception):
        pass

    refs = [ckpt_lib.export_policy(str(tmp_path / f"ref_{i}"), p, host.normalizer, cfg,
                                   learner.spec) for i, p in enumerate((old_params, new_params))]
    assert not np.array_equal(act(refs[0]), act(refs[1]))
    for renames_done in (0, 1):  # the old export remains; the new one is complete
        d = str(tmp_path / f"after_{renames_done}")
        ckpt_lib.export_policy(d, old_params, host.normalizer, cfg, learner.spec)
        calls = []

        def dying_replace(a, b, calls=calls, n=renames_done):
            if a.endswith(ckpt_lib.NEXT_SUFFIX) and os.path.dirname(b) == d:
                if len(calls) == n:
                    raise Killed
                calls.append(b)
            return real_replace(a, b)

        monkeypatch.setattr(os, "replace", dying_replace)
        with pytest.raises(Killed):
            ckpt_lib.export_policy(d, new_params, host.normalizer, cfg, learner.spec)
        monkeypatch.setattr(os, "replace", real_replace)
        np.testing.assert_array_equal(act(d), act(refs[renames_done]))
        ckpt_lib.export_policy(d, new_params, host.normalizer, cfg, learner.spec)  # recovers
        assert not any(n.endswith(ckpt_lib.NEXT_SUFFIX) for n in os.listdir(d))
        np.testing.assert_array_equal(act(d), act(refs[1]))


def test_evaluation_refuses_a_policy_of_another_env(setup, saved, tmp_path):
    """The scenarios are G1 scenes: a toy export is refused with its env.kind named, also
    from a folder whose name holds '=' (the whole path, not a NAME= prefix). The export's
    own config is the one read, not a config.json beside it (a later launch's)."""
    from shc import evaluate

    cfg, env, learner = setup
    _, host = saved
    d = str(tmp_path / "lr=3e-3")
    ckpt_lib.export_policy(d, host.params, host.normalizer, cfg, learner.spec)
    (tmp_path / "config.json").write_text(json.dumps({"env": {"kind": "g1"}}))
    assert evaluate.find_config_json(d)["env"]["kind"] == "toy"
    for spec in (d, f"TOY={d}"):
        with pytest.raises(ValueError, match="env.kind is 'toy'"):
            evaluate.checkpoint_policy(spec)
    with pytest.raises(SystemExit, match="error: --checkpoint: .*env.kind is 'toy'"):
        evaluate.main(["--checkpoint", d, "--scenarios", "suspended"])
    with pytest.raises(SystemExit, match="error: --checkpoint: .*holds neither"):
        evaluate.main(["--checkpoint", str(tmp_path / "missing"), "--scenarios", "suspended"])


def test_p3o_learns_toy_cmdp(setup):
    """Reward rises and the hazard constraint ends satisfied (d = 0, margin 0.05 per step;
    plain PPO sits at ~0.38 on this task, see the slow test below)."""
    cfg, env, learner = setup
    state = learner.init(jax.random.PRNGKey(1))
    hist = []
    t0 = time.time()
    for _ in range(70):
        state, m = learner.train_step(state)
        hist.append({k: float(v) for k, v in jax.device_get(m).items()
                     if k.startswith(("rollout/", "episode_end/success"))})
    print(f"learning: {(time.time() - t0) / 70:.3f} s per training step")
    reward = np.array([h["rollout/reward"] for h in hist])
    hazard = np.array([h["rollout/cost/hazard"] for h in hist])
    wall = np.array([h["rollout/cost/wall"] for h in hist])
    success = np.array([h["episode_end/success"] for h in hist])
    limit = (1 - cfg.agent.cost_gamma) * cfg.agent.cost_limit.hazard  # per-step budget
    assert reward[-10:].mean() > reward[:3].mean() + 0.5, reward
    assert hazard[-10:].mean() < limit + 0.05, hazard
    assert wall[-10:].mean() < 0.02, wall
    assert np.nanmean(success[-10:]) > 0.9, success
    assert learner.train_step.trace_count() == 1


@pytest.mark.skipif(not os.environ.get("SHC_SLOW_TESTS"), reason="set SHC_SLOW_TESTS=1")
def test_ppo_violates_the_constraint_on_toy(setup):
    cfg, env, _ = setup
    cfg = copy.deepcopy(cfg)
    cfg.agent.algo = "ppo"
    learner = learner_lib.make_learner(env, cfg)
    state = learner.init(jax.random.PRNGKey(0))
    hazard = []
    for _ in range(50):
        state, m = learner.train_step(state)
        hazard.append(float(m["rollout/cost/hazard"]))
    assert np.mean(hazard[-10:]) > 0.2


def test_lidar_free_ppo_lag_drop_timeouts_with_curriculum():
    """The other code paths in one small compile: no LiDAR (no GRU), PPO-Lagrangian,
    Brax-style time-outs, env-owned curriculum state."""
    cfg = g1_configs.get_config("toy")
    cfg.env.lidar = False
    cfg.env.curriculum = True
    cfg.env.episode_length = 6
    cfg.agent.algo = "ppo_lag"
    cfg.agent.timeout_bootstrap = "drop"
    cfg.agent.lr_schedule = "adaptive"
    cfg.agent.lagrange_lr = 10.0
    cfg.agent.num_epochs = 1
    cfg.agent.num_minibatches = 2
    cfg.train.num_envs = 8
    cfg.train.unroll_length = 8
    env = ToyEnv(cfg.env)
    learner = learner_lib.make_learner(env, cfg)
    state = learner.init(jax.random.PRNGKey(0))
    assert state.rollout.carry == {}
    assert set(state.curriculum) == {"level"}
    for _ in range(2):
        state, m = learner.train_step(state)
    m = jax.device_get(m)
    assert learner.train_step.trace_count() == 1
    assert "lagrange/hazard" in m and m["lagrange/hazard"] >= 0.0
    assert np.isfinite(m["loss/total"])
    assert m["episode/timeout_frac"] > 0  # episodes of 6 steps time out within the unroll
    lam = np.asarray(state.lagrange)
    assert lam.shape == (2,) and np.all(lam >= 0)
    # the curriculum hook rises with success
    done = jnp.ones((4, 8))
    cur = env.update_curriculum(state.curriculum, done, {"success": jnp.ones((4, 8))})
    assert float(cur["level"]) > float(state.curriculum["level"])
    cur = env.update_curriculum(state.curriculum, done, {"success": jnp.zeros((4, 8))})
    assert float(cur["level"]) == float(state.curriculum["level"])


# --------------------------------------------------------------------------------------
# CLI


def _cli(workdir, *extra):
    return [sys.executable, "-m", "shc.train", "--config", os.path.join(REPO, "configs/g1.py:toy"),
            "--workdir", workdir, "--config.train.num_envs=8", "--config.train.unroll_length=8",
            "--config.train.log_every=1", *extra]


def _signal_after(cmd, env, prefix, sig, timeout=300):
    """Run ``cmd``, send ``sig`` once a line of its output starts with ``prefix``, wait for
    it to exit; returns (return code, output)."""
    p = subprocess.Popen(cmd, cwd=REPO, env=env, stdout=subprocess.PIPE,
                         stderr=subprocess.STDOUT, text=True)
    lines, deadline = [], time.time() + timeout
    try:
        while time.time() < deadline:
            line = p.stdout.readline()
            if not line:
                break
            lines.append(line)
            if line.startswith(prefix):
                p.send_signal(sig)
                break
        rest, _ = p.communicate(timeout=120)
    finally:
        if p.poll() is None:
            p.kill()
    return p.returncode, "".join(lines) + rest


def test_cli_bad_inputs_are_one_line_errors(tmp_path):
    """An unknown override key (named in full), a missing config file and a config the
    run cannot take end with an ``error:`` line, not a traceback."""
    wd = str(tmp_path / "run")
    env = dict(os.environ, JAX_PLATFORMS="cpu")
    bad_file = [sys.executable, "-m", "shc.train", "--config",
                os.path.join(REPO, "configs/nope.py"), "--workdir", wd]
    cases = [(_cli(wd, "--config.train.num_envz=2"),
              "error: --config.train.num_envz=2: the config has no key 'train.num_envz' "
              '(Did you mean "num_envs"'),
             (_cli(wd, "--config.trian.num_envs=2"), "no key 'trian.num_envs'"),
             (bad_file, "configs/nope.py"),
             (_cli(wd, "--config.train.init_continue=True"),
              "error: train.init_continue=True needs train.init_from"),
             (_cli(wd, "--config.variant=p3o_cbf"),
              "error: --config.variant=p3o_cbf: the variant is chosen by the config argument")]
    for cmd, want in cases:
        r = subprocess.run(cmd, cwd=REPO, env=env, capture_output=True, text=True, timeout=300)
        assert r.returncode != 0 and "Traceback" not in r.stderr, r.stderr
        assert want in r.stderr, r.stderr


def test_override_error_names_the_full_key():
    from shc import train as train_lib

    argv = ["train", "--workdir=x", "--config.env.lidar.n_rayz=4"]
    err = AttributeError(KeyError("'n_rayz'\nDid you mean \"n_rays\" instead of \"n_rayz\"?"))
    assert train_lib.override_error(argv, err) == (
        "error: --config.env.lidar.n_rayz=4: the config has no key 'env.lidar.n_rayz' "
        '(Did you mean "n_rays" instead of "n_rayz"?)')
    assert train_lib.override_error(argv, KeyError("'other'")) is None


def test_cli_runs_checkpoints_and_resumes(tmp_path):
    wd = str(tmp_path / "run")
    env = dict(os.environ, JAX_PLATFORMS="cpu",
               JAX_COMPILATION_CACHE_DIR=str(tmp_path / "jax_cache"),
               JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS="0")
    r = subprocess.run(_cli(wd, "--config.train.num_train_steps=2"), cwd=REPO, env=env,
                       capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stdout + r.stderr
    assert "step 2/2" in r.stdout and "checkpoint at step 2" in r.stdout, r.stdout
    assert os.path.isdir(os.path.join(wd, "checkpoints", "2"))
    assert glob.glob(os.path.join(wd, "tb", "events.out.tfevents.*"))
    assert os.path.exists(os.path.join(wd, "config.json"))
    assert os.path.exists(os.path.join(wd, "policy", "policy.msgpack"))

    # resume with a longer budget, then stop it with SIGTERM: it must checkpoint and exit
    rc, out = _signal_after(_cli(wd, "--config.train.num_train_steps=100000"), env,
                            "step 4/", signal.SIGTERM)
    assert rc == 0, out
    assert "resumed from step 2" in out, out
    assert "received signal" in out, out
    steps = [int(n) for n in os.listdir(os.path.join(wd, "checkpoints")) if n.isdigit()]
    assert max(steps) >= 4, (steps, out)
    # the chunk log: one appended line per call, contiguous steps
    with open(os.path.join(wd, "chunks.jsonl")) as f:
        chunks = [json.loads(x) for x in f]
    assert [c["start_step"] for c in chunks] == [0, 2], chunks
    assert chunks[0]["end_step"] == 2 and chunks[1]["end_step"] == max(steps)
    assert chunks[1]["stopped_by_signal"] and not chunks[0]["stopped_by_signal"]
    assert chunks[1]["end_env_steps"] == max(steps) * 8 * 8
    assert not os.path.exists(os.path.join(wd, "chunk_partial.json"))
    for c in chunks:
        assert c["variant"] == "toy" and c["wall_s"] > 0 and "rollout/reward" in c
        assert "rollout/cost/hazard" in c and "curriculum/level_mean" in c
        assert all(c[f"critic/{k}"] is not None and -50 < c[f"critic/{k}"] <= 1
                   for k in ("value_ev", "cost_value_ev/hazard", "cost_value_ev/wall"))
        assert c["killed"] is False
    policy, params, carry = load_policy(wd)
    assert callable(policy) and "gru" in carry

    # a chunk killed outright (SIGKILL: no handler, no final checkpoint or line) after a
    # checkpoint of every step: the next launch resumes from its last checkpoint and
    # appends its line as of that checkpoint, marked killed
    s4 = max(steps)
    rc, out = _signal_after(_cli(wd, "--config.train.num_train_steps=100000",
                                 "--config.train.checkpoint_every_minutes=0"), env,
                            f"checkpoint at step {s4 + 2}", signal.SIGKILL)
    assert rc == -signal.SIGKILL, out
    assert os.path.exists(os.path.join(wd, "chunk_partial.json"))
    # (on a busy machine the kill may land a save or two later: k is the step resumed)
    end = s4 + 12
    r = subprocess.run(_cli(wd, f"--config.train.num_train_steps={end}"), cwd=REPO, env=env,
                       capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stdout + r.stderr
    k = int(re.search(r"resumed from step (\d+)", r.stdout).group(1))
    assert s4 + 2 <= k < end and "was killed" in r.stdout, r.stdout
    with open(os.path.join(wd, "chunks.jsonl")) as f:
        chunks = [json.loads(x) for x in f]
    assert [(c["start_step"], c["end_step"]) for c in chunks] == \
        [(0, 2), (2, s4), (s4, k), (k, end)], chunks
    assert [c["killed"] for c in chunks] == [False, False, True, False]
    assert chunks[2]["end_env_steps"] == k * 8 * 8
    assert not os.path.exists(os.path.join(wd, "chunk_partial.json"))


def test_commit_id_flags_a_tree_that_differs_from_its_commit(tmp_path, monkeypatch):
    """A copied tree under a stale .git (the device's case) is reported as ``<sha>+dirty``;
    ``SHC_COMMIT`` overrides."""
    from shc.train import commit_id

    def git(*args):
        return subprocess.run(["git", "-c", "user.name=t", "-c", "user.email=t@t", *args],
                              cwd=tmp_path, check=True, capture_output=True, text=True).stdout

    monkeypatch.delenv("SHC_COMMIT", raising=False)
    git("init", "-q")
    (tmp_path / "a.py").write_text("x = 1\n")
    git("add", "a.py")
    git("commit", "-q", "-m", "one")
    sha = git("rev-parse", "--short", "HEAD").strip()
    assert commit_id(str(tmp_path)) == sha
    (tmp_path / "a.py").write_text("x = 2\n")  # the tree moved on, .git did not
    assert commit_id(str(tmp_path)) == sha + "+dirty"
    (tmp_path / "untracked.py").write_text("")  # untracked files do not count
    (tmp_path / "a.py").write_text("x = 1\n")
    assert commit_id(str(tmp_path)) == sha
    monkeypatch.setenv("SHC_COMMIT", "abc1234")
    assert commit_id(str(tmp_path)) == "abc1234"
    for bad in ("$(git rev-parse HEAD)", "HEAD", "abc12", "6b69748g"):
        monkeypatch.setenv("SHC_COMMIT", bad)
        with pytest.raises(ValueError, match="not a commit id"):
            commit_id(str(tmp_path))


def test_a_refused_or_killed_launch_keeps_the_runs_record(tmp_path, monkeypatch):
    """A launch refused for an incompatible checkpoint leaves the run's config.json as the
    last accepted launch wrote it; a chunk killed while writing a checkpoint still leaves
    its line, so chunks.jsonl stays contiguous."""
    from shc import train as train_lib
    cfg = g1_configs.get_config("toy")
    with cfg.unlocked():
        cfg.train.num_envs, cfg.train.num_train_steps = 8, 2
        cfg.train.export_policy = False
    w = str(tmp_path / "run")
    train_lib.train(copy.deepcopy(cfg), w, log=lambda m: None)
    saved_cfg = open(os.path.join(w, "config.json"), "rb").read()
    bad = copy.deepcopy(cfg)
    bad.agent.network.gru_size = 8
    with pytest.raises(CheckpointError, match=r"gru_size"):
        train_lib.train(bad, w, log=lambda m: None)
    assert open(os.path.join(w, "config.json"), "rb").read() == saved_cfg

    class Killed(Exception):
        pass

    real_save = ckpt_lib.Checkpointer.save

    def dying_save(self, step, *a, **k):
        if step == 4:
            raise Killed  # the process dies while the step-4 checkpoint is written
        return real_save(self, step, *a, **k)

    longer = copy.deepcopy(cfg)
    longer.train.num_train_steps = 4
    monkeypatch.setattr(ckpt_lib.Checkpointer, "save", dying_save)
    with pytest.raises(Killed):
        train_lib.train(copy.deepcopy(longer), w, log=lambda m: None)
    monkeypatch.setattr(ckpt_lib.Checkpointer, "save", real_save)
    assert os.path.exists(os.path.join(w, train_lib.CHUNK_PARTIAL))
    lines = []
    train_lib.train(copy.deepcopy(longer), w, log=lines.append)
    assert "resumed from step 2" in lines
    recs = [json.loads(x) for x in open(os.path.join(w, "chunks.jsonl"))]
    assert [(r["start_step"], r["end_step"], r["killed"]) for r in recs] == [
        (0, 2, False), (2, 2, True), (2, 4, False)]
    assert "killed while writing the checkpoint of step 4" in recs[1]["note"]


def test_close_killed_chunk_corrects_or_drops_a_stale_line(tmp_path):
    """The line a killed chunk left is appended once, its end moved to the checkpoint the
    next launch resumed from when the two differ; without a checkpoint it is dropped."""
    from shc.train import CHUNK_PARTIAL, close_killed_chunk

    rec = {"date": "2026-12-17 01:00:00", "start_step": 3, "end_step": 5, "num_envs": 8,
           "unroll_length": 4, "end_env_steps": 160, "killed": True}
    partial, log = tmp_path / CHUNK_PARTIAL, tmp_path / "chunks.jsonl"
    partial.write_text(json.dumps(rec))
    got = close_killed_chunk(str(tmp_path), 6, log=lambda s: None)
    assert got["end_step"] == 6 and got["end_env_steps"] == 6 * 8 * 4 and "note" in got
    assert not partial.exists()
    assert [json.loads(x)["end_step"] for x in log.read_text().splitlines()] == [6]
    partial.write_text(json.dumps(rec))  # the same chunk's line again: not appended twice
    close_killed_chunk(str(tmp_path), 5, log=lambda s: None)
    assert len(log.read_text().splitlines()) == 1
    partial.write_text(json.dumps(rec))
    msgs = []
    assert close_killed_chunk(str(tmp_path), None, log=msgs.append) is None
    assert not partial.exists() and "dropped" in msgs[0]
    assert close_killed_chunk(str(tmp_path), 5, log=msgs.append) is None  # no file: no-op


@pytest.mark.skipif(not os.environ.get("SHC_SLOW_TESTS"), reason="set SHC_SLOW_TESTS=1")
def test_lidar_pathway_learns_where_the_hazard_is():
    """The hazard moves every episode (toy ``hazard_jitter``): only the LiDAR points tell
    the actor where it is. The PointEncoder + GRU policy must end far less often inside
    it than the same learner without LiDAR, which can only learn one fixed detour
    (measured 2026-12-17, 2-core CPU, 150 steps: 0.045 vs 0.16 hazard cost per step)."""
    costs = {}
    for lidar in (True, False):
        cfg = g1_configs.get_config("toy")
        cfg.env.hazard_jitter = (0.1, 0.5)
        cfg.env.lidar = lidar
        learner = learner_lib.make_learner(ToyEnv(cfg.env), cfg)
        state = learner.init(jax.random.PRNGKey(0))
        hazard = []
        for _ in range(100):
            state, m = learner.train_step(state)
            hazard.append(float(m["rollout/cost/hazard"]))
        costs[lidar] = float(np.mean(hazard[-20:]))
    assert costs[True] < 0.5 * costs[False], costs


def test_env_config_changes_lists_dotted_keys(tmp_path):
    # init_continue's check: nested keys dotted, tuples equal to the JSON lists they were
    # saved as, a key the saved config lacks shown as (absent)
    import ml_collections

    from shc import train as train_lib

    (tmp_path / "config.json").write_text(json.dumps(
        {"env": {"a": 1, "reward": {"x": [1, 2], "d_safe": 0.8}}}))
    now = ml_collections.ConfigDict(
        {"a": 1, "reward": {"x": (1, 2), "d_safe": 0.9}, "base_acc_ema": 0.25})
    assert train_lib.env_config_changes(str(tmp_path), now) == [
        "base_acc_ema: '(absent)' -> 0.25", "reward.d_safe: 0.8 -> 0.9"]
    empty = tmp_path / "empty" / "a" / "b"  # nothing saved in it or two parents up
    empty.mkdir(parents=True)
    assert train_lib.env_config_changes(str(empty), now) == []


def test_variants_hold_what_the_paper_and_readme_say():
    """Each G1 variant's algorithm, costs and reward switches (paper: P3O-CBF; P3O with
    the distance cost and no comfort terms; PPO-RewardShaping with the proximity folded
    into the reward, its costs logged only, so their critics train nothing the actor
    shares); smoke is p3o_cbf with a tiny network (same exploration noise)."""
    from configs import g1 as g1_configs

    want = {"p3o_cbf": ("p3o", True, False, 1.0), "p3o": ("p3o", False, False, 1.0),
            "ppo_shaping": ("ppo", False, True, 0.0), "ppo_lag": ("ppo_lag", True, False, 1.0),
            "locomotion": ("p3o", True, False, 1.0), "smoke": ("p3o", True, False, 1.0)}
    ref = g1_configs.get_config("p3o_cbf")
    for v, (algo, comfort, shaping, cvf) in want.items():
        c = g1_configs.get_config(v)
        got = (c.agent.algo, c.env.comfort_rewards, c.env.reward_shaping,
               c.agent.cost_value_coef)
        assert got == (algo, comfort, shaping, cvf), (v, got)
        assert c.agent.network.init_log_std == ref.agent.network.init_log_std, v
        assert "cbf" in c.env.costs if v != "p3o" else set(c.env.costs) == {
            "distance", "joint_limit", "self_collision", "failure"}, v
        # a fall or collision must cost something in every CMDP (rewards.cost_failure)
        assert "failure" in c.env.costs, v
    # a weight changed for a term the variant switches off is refused at launch
    from shc import train as train_lib

    c = g1_configs.get_config("p3o")
    train_lib.check_switched_off_scales(c)
    with c.unlocked():
        c.env.reward_scales.proxemic_comfort = -2.0
    with pytest.raises(ValueError, match="reward_scales.proxemic_comfort=-2.0 has no effect: "
                                         "env.comfort_rewards=False"):
        train_lib.check_switched_off_scales(c)
    c = g1_configs.get_config("p3o_cbf")
    with c.unlocked():
        c.env.reward_scales.proximity = -5.0
    with pytest.raises(ValueError, match="env.reward_shaping=False zeroes it"):
        train_lib.check_switched_off_scales(c)
    train_lib.check_switched_off_scales(g1_configs.get_config("toy"))
