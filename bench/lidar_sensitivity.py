"""How much a policy's actions depend on the obstacles it sees: a counterfactual LiDAR probe.

    python -m bench.lidar_sensitivity --checkpoint training/p3o_cbf/policy [--level 1.0 ...]

Runs ``--envs`` goal-directed episodes on the training curriculum's layouts at difficulty
``--level`` (the checkpoint's layout config, joystick episodes left out) with the
deterministic policy. At every control step a second copy of the policy (its own GRU
carry) reads the same observation except that its LiDAR scan is cast with every obstacle
removed: same pose, same rays of the scan window, same sensor noise key, so the scans differ
exactly where obstacles return points. The robot is driven by the real policy only.

It prints, per band of the nearest-obstacle distance ``d_obs`` (unsafe < 0.6 m,
uncomfortable 0.6-1.2 m, 1.2-2.5 m, farther), the RMS over joints of the action difference
``a(real scan) - a(obstacle-free scan)`` in units of the policy's action std, and how many
scan points the obstacles changed. A policy that avoids obstacles from its LiDAR must act
differently when they are near (a large difference in the near bands); one that ignores the
obstacles shows the same small difference in every band. At every step a check also recasts
the real scan through the same path (obstacles kept) and requires it to equal the env's
observation.

Three more columns say where along the actor the obstacles' effect is lost: the change of
the point encoder's embedding (``|e - e_free|``, the same encoder on the step's two scans), of
the GRU state (``|h - h_free|``, the two copies' carries after the step) and of the action
(scaled by the policy's std), each an L2 norm divided by that layer's spread (the mean
distance of the real copy's vectors from their mean over the alive steps). A layer that moves
with the obstacles while the next one does not points at the next one, not at the encoder.
``--jitter SIGMA`` adds a control: a third copy reads the real scan with every point jittered
by N(0, SIGMA^2), a change that carries no obstacle, so that a large GRU difference can be
told from a GRU that amplifies any change of its input.

The actor MLP's first layer reads ``concat(h, proprio history)``: its pre-activation is
``u = W_h h + W_p x + b``. Two more columns split it: the spread of the GRU block ``W_h h``
over the spread of ``u`` (how much of what the first layer sees varies with the GRU state at
all) and the obstacles' change of it, ``|W_h (h - h_free)|``, over the spread of ``u``. With
the GRU state moving in full while this one stays small, the obstacles are drowned in the
first layer by the proprio block; with this one large, the damping is in the deeper layers.
A check rebuilds the action from ``u`` through the rest of the actor (it must equal the
policy's: same normalization, input order and GRU output).

A CPU diagnostic: 4 envs x 250 steps take ~3 min on 2 cores.
"""

from __future__ import annotations

import argparse
import time

import jax
import jax.numpy as jnp
import numpy as np

BANDS = ((0.0, 0.6, "unsafe <0.6"), (0.6, 1.2, "uncomf 0.6-1.2"), (1.2, 2.5, "1.2-2.5"),
         (2.5, np.inf, ">2.5"))


def sensitivity(checkpoint: str, levels, envs: int = 4, steps: int = 250,
                seed: int = 1, jitter: float = 0.0) -> list[dict]:
    """For each difficulty in ``levels`` (one compiled program serves them all):
    {"level", "d_obs", "diff", "changed", "alive", "act", "emb", "emb_diff", "gru",
    "gru_diff", "u_h", "u", "u_h_diff", "check_max_err", "split_max_err"}, per env and step the
    nearest obstacle distance (m), the RMS action difference in units of the action std,
    the number of points of the step's scan that the obstacles change (valid in one
    scan only, or valid in both at other places), whether the step is alive, and the largest
    |recast - observed| of the recast check (must be 0); the real copy's action (in units of
    the action std), embedding and GRU state, and the L2 norms of the embedding's and the
    GRU state's differences from the obstacle-free copy's; the actor's first layer's GRU
    block ``W_h h`` and pre-activation ``u`` (the module doc), the L2 norm of the GRU
    block's difference from the obstacle-free copy's, and the largest |action rebuilt from
    u - policy action| (must be ~0, float32 rounding). With ``jitter`` > 0 (m) a third
    copy (its own carry) reads the real scan with every point moved by N(0, jitter^2) per
    coordinate, a perturbation that carries no obstacle: "emb_jit", "gru_jit" (L2 norms as
    above) and "diff_jit" (RMS / std as "diff") against the real copy, the control that
    tells information from the GRU's own sensitivity to any change of its input."""
    from bench.reward_breakdown import check_level, policy_and_env
    from shc.agents import normalizer as norm_lib
    from shc.agents.networks import ChunkedPointEncoder
    from shc.envs import scenarios

    levels = [float(x) for x in levels]
    if not jitter >= 0.0:
        raise ValueError(f"jitter must be >= 0 (m), got {jitter}")
    for level in levels:
        check_level(level)
    env, params, policy_fn, pp, carry0, layout_cfg, networks, obs_clip = policy_and_env(
        checkpoint)
    if "lidar" not in env.observation_spec:
        raise ValueError(f"{checkpoint} was trained without LiDAR: nothing to probe")
    std = np.exp(np.asarray(pp["params"]["log_std"], np.float64))
    net = networks.module
    enc = ChunkedPointEncoder(tuple(net.point_hidden), net.lidar_embed, net.activation,
                              chunk=int(net.encoder_chunk), dtype=str(net.encoder_dtype))
    actor = pp["params"]["actor"]

    def embed(obs):  # the actor's embedding of one scan (the points are not normalized)
        return enc.apply({"params": pp["params"]["point_encoder"]}, obs["lidar"][None],
                         obs["lidar_mask"][None])[0]

    def one(key, level):
        k_layout, key = jax.random.split(key)
        layout = scenarios.training_layout(k_layout, env.slot_kinds, layout_cfg, level)
        st0 = env.reset_to_layout(params, key, layout)  # both copies read its real scan
        k_jit = jax.random.fold_in(key, 1)  # the control copy's point noise

        def body(c, t):
            st, carry, carry_cf, obs_cf, done, carry_jit = c
            a, n_carry = policy_fn(pp, carry, st.obs)
            a_cf, n_carry_cf = policy_fn(pp, carry_cf, obs_cf)
            ns = env.step(params, st, a)
            o = ns.info.obstacles
            same = env.recast_lidar(params, st, ns, o)
            free = env.recast_lidar(params, st, ns, o.replace(active=jnp.zeros_like(o.active)))
            err = jnp.max(jnp.abs(jnp.where(ns.obs["lidar_mask"][:, None], same["lidar"]
                                            - ns.obs["lidar"], 0.0)))
            err = jnp.where(jnp.all(same["lidar_mask"] == ns.obs["lidar_mask"]), err, jnp.inf)
            nobs_cf = dict(ns.obs, **free)
            m, m_cf = st.obs["lidar_mask"], obs_cf["lidar_mask"]  # this step's two scans
            moved = jnp.linalg.norm(obs_cf["lidar"] - st.obs["lidar"], axis=-1) > 1e-6
            changed = jnp.sum((m != m_cf) | (m & m_cf & moved))
            alive = ~done
            diff = jnp.sqrt(jnp.mean(((a - a_cf) / std) ** 2))
            e = embed(st.obs)
            x = norm_lib.normalize(pp["normalizer"], st.obs, obs_clip)["proprio"]
            u_h, u = first_layer(actor, n_carry["gru"], x)
            u_h_cf, _ = first_layer(actor, n_carry_cf["gru"], x)  # same proprio in both
            split_err = jnp.max(jnp.abs(actor_from(actor, u, net.activation) - a))
            rec = dict(d_obs=st.metrics["d_obs"], diff=diff, alive=alive,
                       changed=changed, err=jnp.where(alive, err, 0.0), act=a / std, emb=e,
                       emb_diff=jnp.linalg.norm(e - embed(obs_cf)), gru=n_carry["gru"],
                       gru_diff=jnp.linalg.norm(n_carry["gru"] - n_carry_cf["gru"]),
                       u_h=u_h, u=u, u_h_diff=jnp.linalg.norm(u_h - u_h_cf),
                       split_err=jnp.where(alive, split_err, 0.0))
            if jitter > 0.0:
                noise = jitter * jax.random.normal(jax.random.fold_in(k_jit, t),
                                                   st.obs["lidar"].shape)
                obs_jit = dict(st.obs, lidar=st.obs["lidar"] + noise)
                a_jit, carry_jit = policy_fn(pp, carry_jit, obs_jit)
                rec.update(emb_jit=jnp.linalg.norm(e - embed(obs_jit)),
                           gru_jit=jnp.linalg.norm(n_carry["gru"] - carry_jit["gru"]),
                           diff_jit=jnp.sqrt(jnp.mean(((a - a_jit) / std) ** 2)))
            c = (ns, n_carry, n_carry_cf, nobs_cf, done | (ns.done > 0), carry_jit)
            return c, rec

        c0 = (st0, carry0, carry0, st0.obs, jnp.zeros((), bool), carry0)
        _, rec = jax.lax.scan(body, c0, jnp.arange(steps))
        return rec

    run = jax.jit(jax.vmap(one, in_axes=(0, None)))
    keys = jax.random.split(jax.random.PRNGKey(seed), envs)
    out = []
    for level in levels:
        rec = jax.device_get(run(keys, jnp.float32(level)))
        r = {k: np.asarray(v) for k, v in rec.items() if k not in ("err", "split_err")}
        out.append(dict(r, level=level, check_max_err=float(np.max(rec["err"])),
                        split_max_err=float(np.max(rec["split_err"]))))
    return out


def first_layer(actor, h, proprio):
    """The actor's first layer split by input block: ``(W_h h, u)``, its GRU block and its
    pre-activation ``u = W_h h + W_p x + b`` for GRU state ``h`` [..., G] and normalized
    proprio history ``proprio`` [..., H, F] (flattened as the actor flattens it)."""
    w = actor["hidden_0"]["kernel"]
    g = h.shape[-1]
    x = jnp.reshape(proprio, jnp.shape(proprio)[:-2] + (-1,)).astype(w.dtype)
    u_h = h @ w[:g]
    return u_h, u_h + x @ w[g:] + actor["hidden_0"]["bias"]


def actor_from(actor, u, activation: str):
    """The actor MLP's output (the action mean) from its first layer's pre-activation ``u``
    [..., hidden_0]: the rest of :class:`shc.agents.networks.MLP` with ``actor``'s params."""
    from shc.agents.networks import ACTIVATIONS

    act = ACTIVATIONS[activation]
    x = act(u)
    i = 1
    while f"hidden_{i}" in actor:
        x = act(x @ actor[f"hidden_{i}"]["kernel"] + actor[f"hidden_{i}"]["bias"])
        i += 1
    return x @ actor["out"]["kernel"] + actor["out"]["bias"]


def spread(x: np.ndarray, alive: np.ndarray) -> float:
    """Mean L2 distance of the vectors ``x[alive]`` ([S, D]) from their mean."""
    v = x[alive]
    return float(np.linalg.norm(v - v.mean(0), axis=-1).mean()) if len(v) else float("nan")


def gru_share(r: dict) -> float:
    """spread(W_h h) / spread(u) over the alive steps: the part of the actor's first-layer
    pre-activation that varies with the GRU state (the module doc)."""
    alive = r["alive"][:, 1:]
    return spread(r["u_h"][:, 1:], alive) / spread(r["u"][:, 1:], alive)


def table(r: dict) -> list[tuple]:
    """(band, alive steps, mean action difference / std, mean changed scan points,
    mean |e - e_free| / spread(e), mean |h - h_free| / spread(h), mean |W_h (h - h_free)| /
    spread(u), mean |a - a_free| / spread(a), the actions in units of their std), and with
    the jitter control three more: its embedding, GRU state and action changes over the
    same spreads."""
    rows = []
    # step 0 is skipped: both copies read the same first (real) scan
    alive = r["alive"][:, 1:]
    d, diff, ch = r["d_obs"][:, 1:], r["diff"][:, 1:], r["changed"][:, 1:]
    s_e, s_h = spread(r["emb"][:, 1:], alive), spread(r["gru"][:, 1:], alive)
    de, dh = r["emb_diff"][:, 1:] / s_e, r["gru_diff"][:, 1:] / s_h
    act = r["act"][:, 1:]  # diff is an RMS over the joints: sqrt(A) diff is the L2 norm
    a_scale = np.sqrt(act.shape[-1]) / spread(act, alive)
    du = r["u_h_diff"][:, 1:] / spread(r["u"][:, 1:], alive)
    cols = [diff, ch, de, dh, du, diff * a_scale]
    if "gru_jit" in r:  # the control copy's changes, in the same units
        cols += [r["emb_jit"][:, 1:] / s_e, r["gru_jit"][:, 1:] / s_h,
                 r["diff_jit"][:, 1:] * a_scale]
    for lo, hi, name in BANDS:
        m = alive & (d >= lo) & (d < hi)
        n = int(m.sum())
        rows.append((name, n) + tuple(float(x[m].mean()) if n else float("nan")
                                      for x in cols))
    return rows


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--checkpoint", required=True, action="append",
                    help="policy export or run folder (repeat to compare)")
    ap.add_argument("--level", type=float, action="append",
                    help="curriculum difficulty in [0, 1] (repeat; default 1.0)")
    ap.add_argument("--envs", type=int, default=4)
    ap.add_argument("--steps", type=int, default=250)
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--jitter", type=float, default=0.0,
                    help="m; > 0 adds the control copy that reads the real scan with its "
                         "points jittered by this std (three more columns)")
    args = ap.parse_args(argv)
    for ck in args.checkpoint:
        t0 = time.time()
        for r in sensitivity(ck, args.level or [1.0], args.envs, args.steps, args.seed,
                             args.jitter):
            if r["check_max_err"] > 1e-5:
                raise SystemExit(f"recast check failed for {ck}: max |recast - observed| = "
                                 f"{r['check_max_err']:.3g}")
            if r["split_max_err"] > 1e-3:
                raise SystemExit(f"first-layer split check failed for {ck}: max |rebuilt - "
                                 f"policy action| = {r['split_max_err']:.3g}")
            print(f"\n{ck}  level {r['level']}  {args.envs} envs x {args.steps} steps "
                  f"({time.time() - t0:.0f} s so far; recast check max err "
                  f"{r['check_max_err']:.1e}, split check {r['split_max_err']:.1e}); "
                  f"actor's first layer: spread(W_h h) / spread(u) = {gru_share(r):.3f}")
            heads = ["|e-e_free|/spread", "|h-h_free|/spread", "|Wh(h-hf)|/spr(u)",
                     "|a-a_free|/spread"]
            if args.jitter > 0:
                heads += ["|e-e_jit|/spread", "|h-h_jit|/spread", "|a-a_jit|/spread"]
            print(f"{'d_obs band':<16}{'steps':>7}{'|a-a_free|/std':>16}{'pts changed':>13}"
                  + "".join(f"{h:>19}" for h in heads))
            for name, n, dif, ch, *rest in table(r):
                print(f"{name:<16}{n:>7}{dif:>16.3f}{ch:>13.1f}"
                      + "".join(f"{x:>19.3f}" for x in rest))


if __name__ == "__main__":
    main()
