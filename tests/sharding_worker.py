"""The multi-device half of tests/test_sharding.py, run in a subprocess.

The test process has one CPU device (the G1 tests need nothing else, and the host
device count is fixed when JAX starts). This script is started with
``XLA_FLAGS=--xla_force_host_platform_device_count=4`` and writes what the test
compares with its own 1-device results into ``--out``:

* ``state4.npz``: the toy TrainState after ``init`` + one ``train_step`` on 4 devices
  (the same small config and key as the 1-device reference), ``metrics4.json``;
* ``ck4/``: that state as a checkpoint (restored by the test on 1 device);
* ``state2_from_ck1.npz``: the test's 1-device checkpoint restored here on 4 devices,
  plus one more step;
* ``eval4.npz``: a scripted sweep with trials not divisible by 4 (padded);
* ``info.json``: placements, collective ops of the compiled step, error messages.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import sys

import jax
import numpy as np

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
if REPO not in sys.path:
    sys.path.insert(0, REPO)

SEED = 0
EVAL_TRIALS = 5        # not a multiple of 4: exercises the padding
EVAL_MAX_STEPS = 60


def small_cfg(num_envs: int = 16):
    """The toy config, shrunk: 16 envs x 8 steps, 2 epochs x 2 minibatches."""
    from configs import g1 as g1_configs

    cfg = g1_configs.get_config("toy")
    cfg.train.num_envs = num_envs
    cfg.train.unroll_length = 8
    cfg.agent.num_epochs = 2
    cfg.agent.num_minibatches = 2
    return cfg


def flat(tree) -> dict:
    """keystr -> numpy array of every leaf (host values)."""
    from shc import parallel

    leaves = jax.tree_util.tree_flatten_with_path(parallel.to_host(tree))[0]
    return {jax.tree_util.keystr(p): np.asarray(x) for p, x in leaves}


def eval_sweep(mesh):
    """A scripted (no physics) sweep over EVAL_TRIALS cluttered layouts."""
    from shc import evaluate as ev
    from shc import scripted

    env_cfg = ev.default_env_config()
    batch = ev.make_batch(["cluttered"], EVAL_TRIALS, 0, SEED, ev.slot_kinds_of(env_cfg),
                          float(env_cfg.ctrl_dt), max_steps=EVAL_MAX_STEPS)
    sweep = ev.make_kinematic_sweep("potential_field", scripted.default_config(),
                                    batch.num_steps, dt=float(env_cfg.ctrl_dt),
                                    axis_z=tuple(env_cfg.axis_z),
                                    goal_radius=float(env_cfg.goal_radius), mesh=mesh)
    traj, m = sweep(batch.layouts, np.asarray(batch.limits), np.float32(0.8))
    out = {f"m/{k}": np.asarray(v) for k, v in jax.device_get(m).items()}
    out["traj/xy"] = np.asarray(jax.device_get(traj.xy))
    return out


def collectives(hlo: str) -> dict:
    ops = re.findall(r"\b(all-gather|all-reduce|all-to-all|collective-permute|reduce-scatter)"
                     r"(?:-start)?\(", hlo)
    return {k: ops.count(k) for k in sorted(set(ops))}


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--out", required=True)
    ap.add_argument("--ck1", required=True, help="1-device checkpoint dir from the test")
    args = ap.parse_args()

    from shc import parallel
    from shc.agents import checkpoint as ckpt_lib
    from shc.agents import learner as learner_lib
    from shc.envs.toy import ToyEnv

    assert jax.device_count() == 4, jax.devices()
    info: dict = {"device_count": jax.device_count()}
    cfg = small_cfg()
    env = ToyEnv(cfg.env)
    learner = learner_lib.make_learner(env, cfg)          # num_devices = 0: all 4
    info["num_devices"] = learner.num_devices
    template = jax.eval_shape(learner.init, jax.random.PRNGKey(SEED))

    # -- one step on 4 devices ---------------------------------------------------------
    state = learner.init(jax.random.PRNGKey(SEED))
    gru = state.rollout.carry["gru"]
    info["rollout_shards"] = [list(s.data.shape) for s in gru.addressable_shards]
    info["rollout_devices"] = len(gru.sharding.device_set)
    info["params_replicated"] = all(x.sharding.is_fully_replicated
                                    for x in jax.tree.leaves(state.params))
    state, metrics = learner.train_step(state)
    info["trace_count"] = learner.train_step.trace_count()
    env_params = parallel.put(learner.env_params, parallel.replicated(learner.mesh))
    hlo = learner.train_step.jitted.lower(state, env_params).compile().as_text()
    info["collectives"] = collectives(hlo)
    info["after_step_rollout_devices"] = len(state.rollout.carry["gru"].sharding.device_set)
    np.savez(os.path.join(args.out, "state4.npz"), **flat(state))
    with open(os.path.join(args.out, "metrics4.json"), "w") as f:
        json.dump({k: float(v) for k, v in parallel.to_host(metrics).items()}, f)
    ckpt_lib.Checkpointer(os.path.join(args.out, "ck4")).save(1, state, cfg, learner.spec)

    # -- the 1-device checkpoint, restored on 4 devices, one more step ------------------
    r = ckpt_lib.Checkpointer(args.ck1).restore(template, cfg, learner.spec,
                                                shardings=learner.state_shardings)
    info["restored_rollout_devices"] = len(r.rollout.carry["gru"].sharding.device_set)
    np.savez(os.path.join(args.out, "restored_ck1.npz"), **flat(r))
    r, _ = learner.train_step(r)
    info["trace_count_after_restore"] = learner.train_step.trace_count()
    np.savez(os.path.join(args.out, "state2_from_ck1.npz"), **flat(r))

    # -- device counts and bad input ----------------------------------------------------
    cfg2 = small_cfg()
    cfg2.train.num_devices = 2
    info["num_devices_2"] = learner_lib.make_learner(env, cfg2).num_devices
    errors = {}
    for name, n_envs, n_dev in (("indivisible", 12, 0), ("too_many_devices", 16, 5)):
        c = small_cfg(n_envs)
        c.train.num_devices = n_dev
        try:
            learner_lib.make_learner(ToyEnv(c.env), c)
            errors[name] = None
        except ValueError as e:
            errors[name] = str(e)
    info["errors"] = errors

    # -- evaluation sweep over 4 devices ------------------------------------------------
    mesh = parallel.make_mesh(0)
    np.savez(os.path.join(args.out, "eval4.npz"), **eval_sweep(mesh))

    with open(os.path.join(args.out, "info.json"), "w") as f:
        json.dump(info, f, indent=1)
    print("worker done")


if __name__ == "__main__":
    main()
