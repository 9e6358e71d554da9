"""Data parallelism over a device mesh (shc.parallel, the learner's shardings, sharded
checkpoints and evaluation), on the CPU.

The test process keeps its single CPU device (the other tests use device 0 only, and
the host device count is fixed once JAX starts; the references here use an explicit
1-device mesh); the 4-device half runs once per session in a subprocess with
``XLA_FLAGS=--xla_force_host_platform_device_count=4`` (``tests/sharding_worker.py``),
and this module compares its results with the same computations done here on 1
device. A last test runs the training CLI as 2 processes x 2 devices (jax.distributed).
"""

import json
import os
import subprocess
import sys

import jax
import numpy as np
import pytest

import sharding_worker as worker
from shc import parallel
from shc.agents import checkpoint as ckpt_lib
from shc.agents import learner as learner_lib
from shc.envs.toy import ToyEnv

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def _allclose(a: dict, b: dict, rtol=1e-5, atol=1e-5, what=""):
    assert sorted(a) == sorted(b), what
    for k in a:
        x, y = np.asarray(a[k]), np.asarray(b[k])
        assert x.shape == y.shape and x.dtype == y.dtype, (what, k, x.shape, y.shape)
        if np.issubdtype(x.dtype, np.floating):
            np.testing.assert_allclose(x, y, rtol=rtol, atol=atol, err_msg=f"{what} {k}")
        else:
            np.testing.assert_array_equal(x, y, err_msg=f"{what} {k}")


def _equal(a: dict, b: dict, what=""):
    assert sorted(a) == sorted(b), what
    for k in a:
        np.testing.assert_array_equal(np.asarray(a[k]), np.asarray(b[k]), err_msg=f"{what} {k}")


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    """1-device reference (here) + the 4-device worker (subprocess)."""
    d = tmp_path_factory.mktemp("sharding")
    cfg = worker.small_cfg()
    env = ToyEnv(cfg.env)
    learner = learner_lib.make_learner(env, cfg, mesh=parallel.make_mesh(1))
    assert learner.num_devices == 1
    state = learner.init(jax.random.PRNGKey(worker.SEED))
    state, metrics = learner.train_step(state)
    ref = {"state1": worker.flat(state),
           "metrics1": {k: float(v) for k, v in jax.device_get(metrics).items()}}
    ckpt_lib.Checkpointer(str(d / "ck1")).save(1, state, cfg, learner.spec)

    out = d / "worker"
    out.mkdir()
    env_vars = dict(os.environ)
    env_vars["XLA_FLAGS"] = (env_vars.get("XLA_FLAGS", "") +
                             " --xla_force_host_platform_device_count=4").strip()
    env_vars["JAX_PLATFORMS"] = "cpu"
    r = subprocess.run([sys.executable, os.path.join(REPO, "tests", "sharding_worker.py"),
                        "--out", str(out), "--ck1", str(d / "ck1")], cwd=REPO, env=env_vars,
                       capture_output=True, text=True, timeout=900)
    assert r.returncode == 0, r.stdout[-3000:] + r.stderr[-6000:]
    with open(out / "info.json") as f:
        info = json.load(f)
    with open(out / "metrics4.json") as f:
        metrics4 = json.load(f)
    load = lambda name: dict(np.load(out / name))  # noqa: E731
    return dict(cfg=cfg, env=env, learner=learner, ref=ref, info=info, out=out,
                state4=load("state4.npz"), metrics4=metrics4,
                restored_ck1=load("restored_ck1.npz"),
                state2_from_ck1=load("state2_from_ck1.npz"), eval4=load("eval4.npz"))


def test_one_step_on_4_devices_equals_1_device(run):
    info = run["info"]
    assert info["device_count"] == 4 and info["num_devices"] == 4
    # envs split 4 ways (16 envs -> 4 per device), parameters replicated
    assert info["rollout_devices"] == 4
    assert info["rollout_shards"] == [[4, 16]] * 4
    assert info["params_replicated"]
    assert info["trace_count"] == 1
    assert info["after_step_rollout_devices"] == 4
    _allclose(run["ref"]["state1"], run["state4"], what="state after one step")
    m1, m4 = run["ref"]["metrics1"], run["metrics4"]
    assert sorted(m1) == sorted(m4)
    for k in m1:
        if np.isnan(m1[k]):
            assert np.isnan(m4[k]), k
        else:
            np.testing.assert_allclose(m4[k], m1[k], rtol=1e-4, atol=1e-6, err_msg=k)
    # the step did change the parameters (the comparison is not vacuous)
    init = worker.flat(run["learner"].init(jax.random.PRNGKey(worker.SEED)))
    moved = [k for k in init if k.startswith(".params")
             and not np.array_equal(init[k], run["state4"][k])]
    assert moved


def test_minibatches_stay_local_and_gradients_are_all_reduced(run):
    ops = run["info"]["collectives"]
    # no data moves between devices: no gathers / all-to-alls / permutes of the batch;
    # the gradient average and the batch statistics are all-reduces
    assert ops.get("all-reduce", 0) >= 1, ops
    for op in ("all-gather", "all-to-all", "collective-permute", "reduce-scatter"):
        assert ops.get(op, 0) == 0, ops


def test_checkpoint_from_4_devices_restores_on_1(run):
    learner, cfg = run["learner"], run["cfg"]
    template = jax.eval_shape(learner.init, jax.random.PRNGKey(0))
    ck = ckpt_lib.Checkpointer(str(run["out"] / "ck4"))
    r = ck.restore(template, cfg, learner.spec, shardings=learner.state_shardings)
    _equal(worker.flat(r), run["state4"], "restored on 1 device")
    assert len(r.rollout.carry["gru"].sharding.device_set) == 1
    # restoring without shardings works too (default device, moved by train_step)
    r0 = ck.restore(template, cfg, learner.spec)
    _equal(worker.flat(r0), run["state4"], "restored without shardings")
    # one more step on 1 device from the 4-device checkpoint equals one more step on 4
    # devices from the 1-device checkpoint of the same state
    traces = learner.train_step.trace_count()
    r, _ = learner.train_step(r)
    assert learner.train_step.trace_count() == traces
    assert int(r.train_steps) == 2
    _allclose(worker.flat(r), run["state2_from_ck1"], rtol=1e-4, atol=2e-5,
              what="second step, 1 vs 4 devices")


def test_checkpoint_from_1_device_restores_on_4(run):
    info = run["info"]
    assert info["restored_rollout_devices"] == 4
    _equal(run["restored_ck1"], run["ref"]["state1"], "restored on 4 devices")
    assert info["trace_count_after_restore"] == 1


def test_indivisible_num_envs_fails_clearly(run):
    errs = run["info"]["errors"]
    assert errs["indivisible"] is not None
    assert "train.num_envs=12" in errs["indivisible"]
    assert "num_devices x agent.num_minibatches = 4 x 2 = 8" in errs["indivisible"]
    assert errs["too_many_devices"] is not None and "num_devices=5" in errs["too_many_devices"]
    assert "4" in errs["too_many_devices"]
    assert run["info"]["num_devices_2"] == 2
    # here, on one device: num_envs must still split over the minibatches
    cfg = worker.small_cfg(num_envs=6)
    cfg.agent.num_minibatches = 4
    cfg.train.num_devices = 1
    with pytest.raises(ValueError, match=r"num_envs=6 .*divisible by .* 1 x 4 = 4"):
        learner_lib.make_learner(ToyEnv(cfg.env), cfg)
    cfg = worker.small_cfg()
    n = jax.device_count()
    cfg.train.num_devices = n + 1
    with pytest.raises(ValueError, match=rf"num_devices={n + 1} but only {n} cpu device.*"
                                         r"xla_force_host_platform_device_count"):
        learner_lib.make_learner(ToyEnv(cfg.env), cfg)
    cfg.train.num_devices = -1
    with pytest.raises(ValueError, match="num_devices=-1"):
        learner_lib.make_learner(ToyEnv(cfg.env), cfg)


def test_eval_sweep_sharded_equals_single_device(run):
    one = worker.eval_sweep(parallel.make_mesh(1))
    four = run["eval4"]
    assert one["m/success"].shape == (worker.EVAL_TRIALS,)  # the padding is dropped
    _allclose(one, four, rtol=1e-5, atol=1e-5, what="eval sweep")


def test_distributed_settings_from_environment():
    ds = parallel.distributed_settings
    assert ds({}) is None
    assert ds({"SHC_DISTRIBUTED": "auto"}) == {}
    assert ds({"SHC_DISTRIBUTED": "off"}) is None
    assert ds({"SHC_COORDINATOR": "10.0.0.1:1234", "SHC_NUM_PROCESSES": "2",
               "SHC_PROCESS_ID": "1", "SHC_LOCAL_DEVICE_IDS": "0,1"}) == {
        "coordinator_address": "10.0.0.1:1234", "num_processes": 2, "process_id": 1,
        "local_device_ids": [0, 1]}
    bad = [({"SHC_COORDINATOR": "h:1"}, "SHC_NUM_PROCESSES, SHC_PROCESS_ID missing"),
           ({"SHC_COORDINATOR": "h:1", "SHC_NUM_PROCESSES": "2", "SHC_PROCESS_ID": "2"},
            r"SHC_PROCESS_ID=2 must be in \[0"),
           ({"SHC_COORDINATOR": "h", "SHC_NUM_PROCESSES": "2", "SHC_PROCESS_ID": "0"},
            "host:port"),
           ({"SHC_COORDINATOR": "h:1", "SHC_NUM_PROCESSES": "two", "SHC_PROCESS_ID": "0"},
            "not an integer"),
           ({"SHC_DISTRIBUTED": "yes"}, "expected 'auto'"),
           ({"SHC_DISTRIBUTED": "auto", "SHC_PROCESS_ID": "0"}, "do not also set"),
           ({"SHC_LOCAL_DEVICE_IDS": "0"}, "only used with")]
    for env, msg in bad:
        with pytest.raises(ValueError, match=msg):
            ds(env)
    assert parallel.initialize_distributed({}) is False  # nothing set: single process


def test_pad_leading_and_batch_check():
    tree = {"a": np.arange(5), "b": np.ones((5, 2))}
    padded, n = parallel.pad_leading(tree, 4)
    assert n == 5 and padded["a"].tolist() == [0, 1, 2, 3, 4, 0, 0, 0]
    assert padded["b"].shape == (8, 2)
    same, n = parallel.pad_leading(tree, 5)
    assert same is tree and n == 5
    with pytest.raises(ValueError, match="disagree"):
        parallel.pad_leading({"a": np.zeros(3), "b": np.zeros(4)}, 2)
    parallel.check_batch(4096, 8, 4)
    with pytest.raises(ValueError, match=r"num_envs=100 .* 8 x 4 = 32"):
        parallel.check_batch(100, 8, 4)


def _free_port() -> int:
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _multi_process_cli(workdir, steps, num_processes=2, devices_per_process=2):
    """``python -m shc.train`` as ``num_processes`` local processes (jax.distributed over
    the SHC_* variables, CPU collectives), each with ``devices_per_process`` devices."""
    port = _free_port()
    cmd = [sys.executable, "-m", "shc.train", "--config",
           os.path.join(REPO, "configs/g1.py:toy"), "--workdir", str(workdir),
           "--config.train.num_envs=16", "--config.train.unroll_length=8",
           "--config.agent.num_epochs=2", "--config.agent.num_minibatches=2",
           f"--config.train.num_train_steps={steps}", "--config.train.log_every=1"]
    procs = []
    for i in range(num_processes):
        env = dict(os.environ, JAX_PLATFORMS="cpu", SHC_COORDINATOR=f"127.0.0.1:{port}",
                   SHC_NUM_PROCESSES=str(num_processes), SHC_PROCESS_ID=str(i))
        env["XLA_FLAGS"] = (env.get("XLA_FLAGS", "") +
                            f" --xla_force_host_platform_device_count={devices_per_process}")
        procs.append(subprocess.Popen(cmd, cwd=REPO, env=env, stdout=subprocess.PIPE,
                                      stderr=subprocess.STDOUT, text=True))
    outs = []
    try:
        for p in procs:
            outs.append(p.communicate(timeout=600)[0])
    finally:
        for p in procs:
            if p.poll() is None:
                p.kill()
    for p, out in zip(procs, outs):
        assert p.returncode == 0, out[-6000:]
    return outs


def test_multi_process_training_resumes_and_matches_one_device(run, tmp_path):
    """2 processes x 2 CPU devices (jax.distributed): 2 steps, then a resumed run to step
    3, equal the same 3 steps on this process's single device; only process 0 logs and
    writes."""
    wd = tmp_path / "mp"
    out0, out1 = _multi_process_cli(wd, 2)
    assert "devices: 4 x cpu (2 process(es)), 16 envs = 4 per device" in out0, out0
    assert "step 2/2" in out0 and "checkpoint at step 2" in out0, out0
    assert "step " not in out1 and "checkpoint" not in out1, out1
    out0, out1 = _multi_process_cli(wd, 3)
    assert "resumed from step 2" in out0 and "checkpoint at step 3" in out0, out0
    assert "step " not in out1, out1
    assert len(os.listdir(wd / "tb")) == 2  # one event file per run: process 0's
    # the arrays were written once, by process 0 (Orbax keeps one folder per writer)
    for step in ("2", "3"):
        writers = sorted(n for n in os.listdir(wd / "checkpoints" / step / "state")
                         if n.startswith("ocdbt.process_"))
        assert not [w for w in writers if w != "ocdbt.process_0"], writers
    assert os.path.exists(wd / "policy" / "policy.msgpack")

    learner, cfg = run["learner"], run["cfg"]
    template = jax.eval_shape(learner.init, jax.random.PRNGKey(0))
    ck = ckpt_lib.Checkpointer(str(wd / "checkpoints"), read_only=True)
    assert ck.all_steps() == [2, 3]
    mp = worker.flat(ck.restore(template, cfg, learner.spec))
    # the same 3 steps on 1 device: the fixture's first step (seed 0) + 2 more
    one = ckpt_lib.Checkpointer(str(run["out"].parent / "ck1")).restore(
        template, cfg, learner.spec, shardings=learner.state_shardings)
    for _ in range(2):
        one, _ = learner.train_step(one)
    _allclose(worker.flat(one), mp, rtol=1e-4, atol=5e-5, what="3 steps, 2x2 vs 1 device")
