"""Per-term rewards and costs of a policy in flat-ground joystick episodes, or in the
training curriculum's obstacle layouts at a given level.

    python -m bench.reward_breakdown --checkpoint training/locomotion/policy [--envs 4] [--steps 200]
    python -m bench.reward_breakdown --checkpoint training/locomotion/policy --level 0.5
    python -m bench.reward_breakdown --checkpoint training/p3o_cbf/policy --sample --std-floor 0.3
    python -m bench.reward_breakdown --checkpoint training/p3o_cbf/policy --level 1 --env base_acc_ema=0.25

Runs ``--envs`` joystick episodes (``scenarios.joystick_layout``, the env samples the
commands) of ``--steps`` control steps with the deterministic policy, or with ``--level L``
goal-directed episodes on ``scenarios.training_layout`` at difficulty L (the checkpoint's
layout config, joystick episodes left out), and prints, per
term of the env's reward table, the mean over the steps the robots were up of the
unscaled term and of ``scale * term`` (the per-step reward is ``ctrl_dt`` times their
sum, clipped at 0 except the termination term), and the mean of each per-step cost, with
how each episode ended (fall, collision, goal reached). It shows which terms a policy
earns and pays, e.g. whether it is penalized for short steps (``feet_air_time`` < 0), and,
with ``--level``, what the costs and comfort terms of an obstacle stage start at for a
given policy. The env's default (training) params: randomized dynamics, pushes and
sensor noise. ``--sample`` draws the actions from the policy's Gaussian as training does
(``--std-floor S`` raising its stds to at least S first, as ``train.init_std_floor`` does),
to see what a training run's exploration noise costs, e.g. in falls. ``--env KEY=VALUE``
(repeatable) overrides a key of the checkpoint's env config, e.g. to see what the same
policy would be paid under another reward setting. A CPU diagnostic:
4 envs x 200 steps compile and run in ~40 s on 2 cores.
"""

from __future__ import annotations

import argparse
import time

import jax
import ml_collections
import numpy as np


def check_level(level: float) -> None:
    """A curriculum difficulty must lie in [0, 1] (``--level``)."""
    if not 0.0 <= level <= 1.0:
        raise ValueError(f"--level must be a curriculum difficulty in [0, 1], got {level}")


def parse_env_overrides(items) -> dict:
    """``["a.b=1", ...]`` (``--env``) -> ``{"a.b": 1, ...}``, each value a Python literal
    (else the string)."""
    from configs import parse_value

    out = {}
    for item in items or ():
        key, sep, value = item.partition("=")
        if not sep or not key:
            raise ValueError(f"--env wants KEY=VALUE, got {item!r}")
        out[key] = parse_value(value)
    return out


def override_env_config(env_cfg: ml_collections.ConfigDict, overrides: dict):
    """``env_cfg`` with its dotted keys set to ``overrides``' values; a key the config does
    not have is an error naming it."""
    from configs import set_dotted

    return set_dotted(env_cfg, overrides, label="--env")


def policy_and_env(checkpoint: str, env_overrides: dict | None = None):
    """``(env, params, policy_fn, policy_params, init_carry, layout_cfg, networks,
    obs_clip)`` for a CPU probe of ``checkpoint``: the env its own saved config builds
    (``env_overrides``, dotted keys, changed) with
    the default (training) params, its deterministic policy (as ``load_policy`` builds it),
    its training layout config with the joystick episodes left out (goal-directed layouts
    only), and the policy's :class:`~shc.agents.networks.Networks` and observation clip
    (for probes that apply parts of it)."""
    from shc import evaluate
    from shc.agents import load_networks
    from shc.agents.learner import make_policy_fn
    from shc.envs import nav

    env_cfg = override_env_config(evaluate.load_env_config(checkpoint), env_overrides or {})
    env = nav.NavEnv(env_cfg)
    networks, pp, obs_clip = load_networks(checkpoint)
    layout_cfg = ml_collections.ConfigDict(env_cfg.layout.to_dict())
    layout_cfg.joystick_prob = 0.0
    return (env, env.default_params(), make_policy_fn(networks, obs_clip), pp,
            networks.init_carry(()), layout_cfg, networks, obs_clip)


def sampling_policy_fn(networks, obs_clip: float):
    """The policy as training runs it: ``policy(params, carry, obs) -> (action, carry)``,
    ``make_policy_fn``'s mean plus the actor's std times Gaussian noise, the random key in
    ``carry["key"]`` (``make_policy_fn``'s params and carry, plus that key). Floor the
    stds in ``params`` beforehand (``networks.raise_action_std``) to see
    ``train.init_std_floor``'s noise."""
    import jax.numpy as jnp

    from shc.agents.learner import make_policy_fn
    from shc.agents.networks import LOG_STD_MAX, LOG_STD_MIN

    mean_fn = make_policy_fn(networks, obs_clip)

    def policy(params, carry, obs):
        net_carry = {k: v for k, v in carry.items() if k != "key"}
        mean, net_carry = mean_fn(params, net_carry, obs)
        log_std = jnp.clip(params["params"]["log_std"], LOG_STD_MIN, LOG_STD_MAX)
        key, k = jax.random.split(carry["key"])
        noise = jax.random.normal(k, mean.shape, mean.dtype)
        return mean + jnp.exp(log_std) * noise, dict(net_carry, key=key)

    return policy


def clip_shares(body, comfort, on, near, only_positive: bool) -> dict:
    """How often the env's clip of the reward at 0 acts.

    Args (all [envs, T]): ``body`` the scaled sum of the clipped terms, ``comfort`` its
      comfort terms' part, ``on`` the alive steps, ``near`` those within comfort_range
      of an obstacle; ``only_positive`` whether the env clips at all (else every share
      is 0: nothing is clipped).
    Returns: {"all": share of alive steps clipped, "near": share of near steps clipped,
      "near_share": share of alive steps that are near, "near_without_comfort": share of
      near steps the clip would still zero if the comfort terms were added after it (as
      termination is)}; NaN where a share has no steps.
    """
    body, on, near = np.asarray(body), np.asarray(on, bool), np.asarray(near, bool)
    neg = (body < 0) & only_positive
    neg_rest = ((body - np.asarray(comfort)) < 0) & only_positive
    return {"all": float(neg[on].mean()) if on.any() else float("nan"),
            "near": float(neg[near].mean()) if near.any() else float("nan"),
            "near_share": float(near.sum() / max(on.sum(), 1)),
            "near_without_comfort": (float(neg_rest[near].mean()) if near.any()
                                     else float("nan"))}


def breakdown(checkpoint: str, envs: int = 4, steps: int = 200, seed: int = 1,
              level: float | None = None, sample: bool = False,
              std_floor: float = 0.0, env_overrides: dict | None = None) -> dict:
    """{"alive_steps": [envs], "falls": [envs], "collisions": [envs], "reached": [envs],
    "terms": {name: (term, scale * term)}, "costs": {name: mean}, "base_acc": {"norm_xy",
    "positive_part_fixed_dirs"} (m/s^2), "clipped": {"all", "near", "near_share",
    "near_without_comfort"}, "reward": float} over the alive steps of ``envs`` joystick
    episodes (``level`` None) or training layouts at difficulty ``level``, with the
    deterministic policy, or with ``sample`` the actions drawn as in training
    (:func:`sampling_policy_fn`; ``std_floor`` raises the policy's stds first), in the
    checkpoint's env with ``env_overrides`` (dotted keys). "clipped": the share of alive
    steps whose reward the env's clip at 0 zeroes, overall and within ``comfort_range`` of
    an obstacle, the share of alive steps that are, and the near share the clip would zero
    with the comfort terms added after it. "reward": the env's own per-step reward
    (clipped, times ``ctrl_dt``: what training sees), its mean over the alive steps."""
    from shc import evaluate
    from shc.envs import scenarios

    if level is not None:
        check_level(level)
    if std_floor and not sample:
        raise ValueError("an action std floor only matters with sampled actions (--sample)")
    if std_floor < 0:
        raise ValueError(f"the action std floor must be >= 0, got {std_floor}")
    env, params, policy_fn, pp, carry0, layout_cfg, networks, obs_clip = policy_and_env(
        checkpoint, env_overrides)
    if sample:
        policy_fn = sampling_policy_fn(networks, obs_clip)
    if std_floor:  # once, on the parameters the rollout reads
        from shc.agents.networks import raise_action_std

        pp = dict(pp, params=raise_action_std(pp["params"], std_floor)[0])

    def one(key):
        def record(prev, st, alive):
            m = st.metrics
            return dict(alive=alive, fall=alive & (m["fall"] > 0), d_obs=m["d_obs"],
                        reward=st.reward,
                        collision=alive & (m["collision"] > 0),
                        reached=alive & (m["success"] > 0), vel_xy=st.data.qvel[:2],
                        **{k: v for k, v in m.items() if k.startswith(("reward/", "cost/"))})

        k_layout, k_act, key = jax.random.split(key, 3)
        carry = dict(carry0, key=k_act) if sample else carry0
        if level is None:
            layout = scenarios.joystick_layout(k_layout, env.slot_kinds)
        else:
            layout = scenarios.training_layout(k_layout, env.slot_kinds, layout_cfg, level)
        state = env.reset_to_layout(params, key, layout)
        return evaluate.frozen_rollout(env, params, policy_fn, pp, carry, state, steps,
                                        steps, record)

    rec = jax.device_get(jax.jit(jax.vmap(one))(jax.random.split(jax.random.PRNGKey(seed),
                                                                 envs)))
    alive = rec["alive"].astype(np.float64)
    n = max(alive.sum(), 1.0)
    mean = {k: float((np.asarray(v) * alive).sum() / n) for k, v in rec.items()
            if k.startswith(("reward/", "cost/"))}
    scales = env.reward_scales
    # The base's horizontal acceleration, by finite differences of the free joint's world
    # velocity over one control step (as the env's approach_acceleration term takes it),
    # on steps alive with the step before: its mean norm, and the mean of its positive
    # part along 8 fixed horizontal directions (for an acceleration with no preferred
    # direction, what max(0, -a.eta) averages to with eta unrelated to the motion).
    vel = np.asarray(rec["vel_xy"], np.float64)                       # [envs, T, 2]
    acc = np.diff(vel, axis=1) / float(env.cfg.ctrl_dt)               # [envs, T-1, 2]
    both = alive[:, 1:] * alive[:, :-1]
    ang = np.arange(8) * np.pi / 4
    dirs = np.stack([np.cos(ang), np.sin(ang)], -1)                   # [8, 2]
    pos = np.maximum(0.0, acc @ dirs.T).mean(-1)                      # [envs, T-1]
    m = max(both.sum(), 1.0)
    base_acc = {"norm_xy": float((np.linalg.norm(acc, axis=-1) * both).sum() / m),
                "positive_part_fixed_dirs": float((pos * both).sum() / m)}
    # The per-step reward's clip (env.only_positive): on how many alive steps the clipped
    # sum of scale * term is negative, so the reward is 0 (termination aside) whatever the
    # terms in it say, over all alive steps and over those within comfort_range of an
    # obstacle (where the comfort terms act).
    from shc.envs import rewards as rewards_lib

    def scaled_sum(keep):  # [envs, T] sum of scale * term over the terms keep(name) keeps
        return sum(scales.get(k[7:], 0.0) * np.asarray(v, np.float64) for k, v in rec.items()
                   if k.startswith("reward/") and keep(k[7:]))

    body = scaled_sum(lambda n: n not in rewards_lib.UNCLIPPED)
    after = scaled_sum(lambda n: n in rewards_lib.UNCLIPPED)
    on = alive > 0
    settings = env.reward_settings
    rebuilt = settings.ctrl_dt * ((np.maximum(body, 0.0) if settings.only_positive else body)
                                  + after)
    err = float(np.max(np.abs(rebuilt - np.asarray(rec["reward"]))[on], initial=0.0))
    if err > 1e-4:  # the terms logged are not what the env summed
        raise RuntimeError(f"the logged terms rebuild the env's reward only to {err:.3g}")
    near = on & (np.asarray(rec["d_obs"]) < settings.comfort_range)
    comfort = scaled_sum(lambda n: n in rewards_lib.COMFORT)
    clipped = clip_shares(body, comfort, on, near, bool(settings.only_positive))
    return {"alive_steps": alive.sum(1).astype(int).tolist(),
            "falls": np.asarray(rec["fall"]).sum(1).astype(int).tolist(),
            "collisions": np.asarray(rec["collision"]).sum(1).astype(int).tolist(),
            "reached": np.asarray(rec["reached"]).sum(1).astype(int).tolist(),
            "terms": {k[7:]: (v, scales.get(k[7:], 0.0) * v) for k, v in mean.items()
                      if k.startswith("reward/")},
            "costs": {k[5:]: v for k, v in mean.items() if k.startswith("cost/")},
            "base_acc": base_acc, "clipped": clipped,
            "reward": float((np.asarray(rec["reward"], np.float64) * alive).sum() / n)}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--checkpoint", required=True)
    ap.add_argument("--envs", type=int, default=4)
    ap.add_argument("--steps", type=int, default=200)
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--level", type=float, default=None,
                    help="curriculum difficulty in [0, 1]: goal episodes on training layouts "
                         "(default: flat-ground joystick episodes)")
    ap.add_argument("--sample", action="store_true",
                    help="draw the actions from the policy's Gaussian, as training does "
                         "(default: its mean)")
    ap.add_argument("--std-floor", type=float, default=0.0,
                    help="with --sample: raise each action std below this to it "
                         "(train.init_std_floor)")
    ap.add_argument("--env", action="append", default=[], metavar="KEY=VALUE",
                    help="override a key of the checkpoint's env config (dotted, repeatable), "
                         "e.g. base_acc_ema=0.25")
    args = ap.parse_args(argv)
    overrides = parse_env_overrides(args.env)
    t0 = time.time()
    out = breakdown(args.checkpoint, args.envs, args.steps, args.seed, args.level,
                    args.sample, args.std_floor, overrides)
    kind = "joystick episodes" if args.level is None else f"level-{args.level:g} layouts"
    how = (", sampled actions" + (f" (std floor {args.std_floor:g})" if args.std_floor else "")
           if args.sample else "") + "".join(f", env {k}={v!r}" for k, v in overrides.items())
    print(f"{args.envs} {kind} x {args.steps} steps{how} ({time.time() - t0:.0f} s): "
          f"steps alive {out['alive_steps']}, falls {out['falls']}, "
          f"collisions {out['collisions']}, goals {out['reached']}")
    print(f"{'term':28s} {'term':>12s} {'scale*term':>11s}")
    for k, (v, sv) in sorted(out["terms"].items(), key=lambda kv: kv[1][1]):
        print(f"{k:28s} {v:12.5g} {sv:+11.4f}")
    print(f"{'sum':28s} {'':12s} {sum(sv for _, sv in out['terms'].values()):+11.4f}")
    for k, v in out["costs"].items():
        print(f"cost/{k:23s} {v:12.5g}")
    a = out["base_acc"]
    print(f"base acceleration (xy, m/s^2): mean norm {a['norm_xy']:.3f}, mean positive part "
          f"along a fixed direction {a['positive_part_fixed_dirs']:.3f}")
    c = out["clipped"]
    print(f"reward clipped to 0 (sum of terms < 0) on {c['all']:.1%} of the alive steps, on "
          f"{c['near']:.1%} of those within comfort_range of an obstacle "
          f"({c['near_share']:.1%} of the alive steps); {c['near_without_comfort']:.1%} of "
          "those near steps with the comfort terms added after the clip")
    print(f"the env's reward per alive step (clipped, x ctrl_dt, as training sees it): "
          f"{out['reward']:+.5f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
