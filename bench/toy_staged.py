"""Does a blind first stage teach the actor to ignore its LiDAR? A staged-training check on
the toy CMDP.

    python -m bench.toy_staged [--seeds 0 1 2] [--stage1 100] [--stage2 200] [--arms ...]

The G1 pipeline trains in stages: ``locomotion`` on obstacle-free ground, then
``p3o_cbf`` warm-started from it among obstacles (``train.init_from``). On the G1 the
obstacles reach the GRU state but move the actions little (``bench.lidar_sensitivity``).
This asks whether the first stage itself causes that, on the point-mass task of
:mod:`shc.envs.toy` where an answer takes minutes of CPU:

* stage 1 ("blind"): the hazard disc sits far off the course (``hazard_offset`` =
  ``--far``, beyond the sensing range and the arena), so every LiDAR point is masked and
  the policy learns to walk straight to the goal with an empty scan, as the G1 learns
  to walk on obstacle-free ground;
* stage 2: the hazard blocks the course and moves every episode (``hazard_jitter`` =
  (0.1, 0.5)), so only the LiDAR points tell where it is.

Arms, each trained for ``--stage2`` steps of stage 2 with the same seed:
``scratch`` (fresh networks), ``warm`` (every parameter and the observation normalizer
from stage 1, as ``train.init_from`` does), ``warm_fresh_norm`` (the parameters only) and
``warm_reinit`` (as ``warm``, but the rows of the actor's first layer that read the GRU
state are reset to their fresh initialization, the bias shifted so that at stage 1's mean
GRU state the layer's output is unchanged: :func:`reinit_gru_rows`) and ``warm_std_floor``
(as ``warm``, with every action std raised to at least a fresh network's, as
``train.init_std_floor`` does: does the stage-1 policy's narrower exploration noise hold
the warm start back?).
A learner without LiDAR gives the cost of one fixed detour (``blind``).

Printed per arm (means over seeds; each seed's last-20 cost after them): the hazard cost
per step over stage 2's first 20 steps and its last 20, the success rate at the end, and
the toy analogue of the G1 probe: on 256 deterministic episodes a second copy of the policy
(its own GRU carry) reads the same observations with every LiDAR point masked; over the
alive steps with the hazard in sight, the RMS action difference in units of the action std,
the GRU-state difference over the GRU state's spread, the action std itself (the unit
of the first) and, as ``bench.lidar_sensitivity`` reports for the G1, the GRU block's share
of the actor's first layer: spread(``W_h h``) / spread(``W_h h + W_p x + b``). Measured
(RESULTS.md): the warm start learns to act on the LiDAR too, later than from scratch, and the
later the longer its blind stage.
"""

from __future__ import annotations

import argparse
import time

import jax
import jax.numpy as jnp
import numpy as np

from bench.lidar_sensitivity import actor_from, first_layer, spread
from configs import g1 as g1_configs
from shc.agents import learner as learner_lib
from shc.agents import networks as nets_lib
from shc.agents import normalizer as norm_lib
from shc.envs.toy import ToyEnv

ARMS = ("scratch", "warm", "warm_fresh_norm", "warm_reinit", "warm_std_floor", "blind")


def toy_config(stage: int, lidar: bool = True, far: float = 5.0):
    """The toy config of ``stage`` (1: hazard off the course, 2: hazard jittered on it)."""
    cfg = g1_configs.get_config("toy")
    if stage == 1:
        cfg.env.hazard_offset = far
    else:
        cfg.env.hazard_jitter = (0.1, 0.5)
    cfg.env.lidar = lidar
    return cfg


def _nanmean(x) -> float:
    """Mean of the non-NaN entries (NaN, without numpy's warning, if there are none)."""
    x = np.asarray(x, np.float64)
    x = x[~np.isnan(x)]
    return float(x.mean()) if x.size else float("nan")


def train(learner, state, steps: int):
    """``steps`` train steps; returns the state and the per-step hazard cost and success."""
    hazard, success = [], []
    for _ in range(steps):
        state, m = learner.train_step(state)
        hazard.append(float(m["rollout/cost/hazard"]))
        success.append(float(m["episode_end/success"]))
    return state, np.asarray(hazard), np.asarray(success)


def _rollout(learner, state, key, envs: int):
    """Deterministic episodes, each driven by the real policy, beside a second copy that
    reads every observation with its LiDAR points masked: per step and env [T, envs] the
    action difference ("diff", RMS / std), the GRU-state difference ("gdiff", L2), the real
    GRU state ("h", [T, envs, G]), "alive", "seen" (a valid point in the scan), the
    action std ("std"), the actor's first-layer GRU block and pre-activation ("u_h",
    "u", [T, envs, hidden]) and the largest |action rebuilt from u - action| ("split_err",
    [T], must be ~0)."""
    env, nets = learner.env, learner.networks
    ps = learner.env_params
    clip = float(learner.cfg.agent.get("obs_clip", 5.0))
    params, normalizer = state.params, state.normalizer

    def act(obs, carry):
        obs_n = norm_lib.normalize(normalizer, obs, clip)
        out, carry = nets.apply_step(params, obs_n, carry, jnp.zeros((envs,), jnp.float32),
                                     critics=False)
        return out, carry, obs_n

    act_name = str(learner.cfg.agent.network.activation)

    def body(c, _):
        s, h, h_free, alive = c
        out, h, obs_n = act(s.obs, h)
        blind = dict(s.obs, lidar_mask=jnp.zeros_like(s.obs["lidar_mask"]))
        out_free, h_free, _ = act(blind, h_free)
        u_h, u = first_layer(params["actor"], h["gru"], obs_n["proprio"])
        sd = jnp.exp(out["log_std"])
        diff = jnp.sqrt(jnp.mean(((out["mean"] - out_free["mean"]) / sd) ** 2, axis=-1))
        gdiff = jnp.linalg.norm(h["gru"] - h_free["gru"], axis=-1)
        seen = jnp.any(s.obs["lidar_mask"], axis=-1)
        nxt = jax.vmap(env.step, in_axes=(None, 0, 0))(ps, s, out["mean"])
        rec = {"diff": diff, "gdiff": gdiff, "h": h["gru"], "alive": alive,
               "seen": seen.astype(jnp.float32),
               "std": jnp.mean(jnp.broadcast_to(sd, out["mean"].shape), axis=-1),
               "u_h": u_h, "u": u, "split_err": jnp.max(jnp.abs(
                   actor_from(params["actor"], u, act_name) - out["mean"]))}
        return (nxt, h, h_free, alive * (1.0 - nxt.done)), rec

    s0 = jax.vmap(env.reset, in_axes=(None, 0))(ps, jax.random.split(key, envs))
    h0 = nets.init_carry((envs,))
    _, rec = jax.lax.scan(body, (s0, h0, h0, jnp.ones((envs,))), None,
                          length=env.episode_length)
    return jax.tree.map(np.asarray, rec)


def probe(learner, state, key, envs: int = 256):
    """The masked-LiDAR probe (:func:`_rollout`): (action diff RMS / std, GRU diff / GRU
    spread, the action std, spread(W_h h) / spread(u)), over the alive steps in sight of
    the hazard (a valid point); NaNs if the hazard is never in sight."""
    rec = _rollout(learner, state, key, envs)
    m = (rec["alive"] * rec["seen"]) > 0
    if not m.any():
        return (float("nan"),) * 4  # the hazard never in sight
    return (float(rec["diff"][m].mean()), float(rec["gdiff"][m].mean()) / spread(rec["h"], m),
            float(rec["std"][m].mean()), spread(rec["u_h"], m) / spread(rec["u"], m))


def reinit_gru_rows(params, fresh, h_ref):
    """``params`` with the rows of the actor's first layer that read the GRU state (the
    first ``G`` inputs, ``G = h_ref.shape[-1]``) taken from ``fresh`` and the layer's bias
    shifted by ``h_ref @ (W_old - W_fresh)`` on those rows, so the layer's pre-activation at
    GRU state ``h_ref`` is what it was for every proprio input: the stage-1 behaviour is
    kept where the scan is empty, the sensitivity to the GRU state is a fresh network's."""
    layer = params["actor"]["hidden_0"]
    g = int(np.shape(h_ref)[-1])
    k_old = jnp.asarray(layer["kernel"])
    k_fresh = jnp.asarray(fresh["actor"]["hidden_0"]["kernel"], k_old.dtype)
    kernel = k_old.at[:g].set(k_fresh[:g])
    bias = layer["bias"] + jnp.asarray(h_ref, k_old.dtype) @ (k_old[:g] - k_fresh[:g])
    actor = dict(params["actor"], hidden_0=dict(layer, kernel=kernel, bias=bias))
    return dict(params, actor=actor)


def _copy(tree):
    """A copy with its own buffers (``train_step`` donates the state it is given)."""
    return jax.tree.map(jnp.copy, tree)


def run_seed(seed: int, stage1: int, stage2: int, far: float, arms=ARMS, log=print) -> dict:
    """Stage 1 once, then each arm's stage 2 from the same seed; ``{arm: {"first",
    "last", "success", "act", "gru", "std", "share"}}`` (see the module doc)."""
    key = jax.random.PRNGKey(seed)
    cfg1 = toy_config(1, far=far)
    l1 = learner_lib.make_learner(ToyEnv(cfg1.env), cfg1)
    cfg2 = toy_config(2)
    l2 = learner_lib.make_learner(ToyEnv(cfg2.env), cfg2)
    t0 = time.time()
    s1, h1, s1_success = train(l1, l1.init(jax.random.fold_in(key, 1)), stage1)
    log(f"seed {seed}: stage 1 ({stage1} steps, {time.time() - t0:.0f} s): hazard cost "
        f"{h1[-20:].mean():.3f}, success {_nanmean(s1_success[-20:]):.3f}")
    rec1 = _rollout(l1, s1, key, 256)  # stage 1's GRU states (empty scans) for warm_reinit
    h_ref = rec1["h"][rec1["alive"] > 0].mean(0)
    out = {}
    for arm in arms:
        if arm == "blind":
            cfgb = toy_config(2, lidar=False)
            lb = learner_lib.make_learner(ToyEnv(cfgb.env), cfgb)
            _, hz, su = train(lb, lb.init(jax.random.fold_in(key, 2)), stage2)
            out[arm] = {"first": hz[:20].mean(), "last": hz[-20:].mean(),
                        "success": _nanmean(su[-20:]), "act": np.nan, "gru": np.nan,
                        "std": np.nan, "share": np.nan}
            continue
        s = l2.init(jax.random.fold_in(key, 2))
        if arm in ("warm", "warm_fresh_norm", "warm_std_floor"):
            s = s.replace(params=_copy(s1.params))
        if arm == "warm_std_floor":
            floor = float(np.exp(cfg2.agent.network.init_log_std))
            s = s.replace(params=nets_lib.raise_action_std(s.params, floor)[0])
        if arm == "warm_reinit":
            s = s.replace(params=reinit_gru_rows(_copy(s1.params), s.params, h_ref))
        if arm in ("warm", "warm_reinit", "warm_std_floor"):
            s = s.replace(normalizer=_copy(s1.normalizer))
        t0 = time.time()
        s, hz, su = train(l2, s, stage2)
        act, gru, std, share = probe(l2, s, jax.random.fold_in(key, 3))
        out[arm] = {"first": hz[:20].mean(), "last": hz[-20:].mean(),
                    "success": _nanmean(su[-20:]), "act": act, "gru": gru,
                    "std": std, "share": share}
        log(f"seed {seed} {arm:16s} ({time.time() - t0:.0f} s): " + ", ".join(
            f"{k} {v:.3f}" for k, v in out[arm].items()))
    return out


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    ap.add_argument("--stage1", type=int, default=100, help="stage-1 train steps")
    ap.add_argument("--stage2", type=int, default=200, help="stage-2 train steps")
    ap.add_argument("--far", type=float, default=5.0, help="stage 1's hazard_offset (m)")
    ap.add_argument("--arms", nargs="+", default=list(ARMS), choices=ARMS)
    args = ap.parse_args(argv)
    res = {s: run_seed(s, args.stage1, args.stage2, args.far, args.arms) for s in args.seeds}
    cols = ("first", "last", "success", "act", "gru", "std", "share")
    print(f"\n{'arm':16s} " + " ".join(f"{c:>9s}" for c in cols)
          + "   (hazard cost/step over stage 2's first / last 20 steps; success over the last"
          " 20; LiDAR-masked copy: action diff / std, GRU diff / spread; the action std;"
          " the GRU block's share of the actor's first layer)")
    for arm in args.arms:
        vals = [np.mean([res[s][arm][c] for s in args.seeds]) for c in cols]
        print(f"{arm:16s} " + " ".join(f"{v:9.3f}" for v in vals)
              + "   per seed last: " + " ".join(f"{res[s][arm]['last']:.3f}" for s in args.seeds))


if __name__ == "__main__":
    main()
