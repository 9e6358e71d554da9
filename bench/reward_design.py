"""Does a detour pay? The env's velocity-level reward terms on kinematic trajectories.

A CPU check of reward settings before a GPU chunk: on the evaluation layouts of the
static scenarios, three kinematic behaviours (:mod:`shc.scripted`, no physics):

* ``detour``: the ``potential_field`` planner (goal rule plus a repulsive / vortex field,
  then a discrete-CBF filter), here with ``safe_distance`` = ``d_safe`` so that it keeps
  out of the ``distance`` cost;
* ``stop@D``: the goal rule straight at the goal until ``D_obs`` < D, then standing
  still to the time-out (the trained policies' stand-off, RESULTS.md);
* ``blind``: the goal rule straight through (it collides).

Each trajectory is scored with the env's own terms (:func:`shc.envs.rewards.compute`, its
``only_positive`` clip included) restricted to the ones a kinematic base defines:
``tracking_lin_vel``, the comfort terms, ``goal_progress``, ``goal_reached`` and
``termination`` (on a collision). The robot is taken to face the goal (the goal rule's
command is then its forward speed) and to track yaw perfectly (``tracking_ang_vel`` = 1
for all three, which adds the same to each); the gait terms are left out. The step
after the episode's end: a collision ends it (no more reward), a goal or time-out
truncates it, and the bootstrap is approximated by the end state's reward standing still
repeated for ``--tail`` seconds. Reported: the mean discounted return from the start
(``gamma``) per behaviour, the share of layouts where ``detour`` beats every ``stop@D``,
and the detour's mean ``distance`` / ``cbf`` costs per step (P3O weighs those apart).

  python -m bench.reward_design --scenarios suspended,cluttered --trials 30
"""

from __future__ import annotations

import argparse
import dataclasses

import jax
import jax.numpy as jnp

from shc import scripted
from shc.envs import commands as cmd_lib
from shc.envs import geometry, rewards
from shc.envs import obstacles as obs_lib
from shc.envs import scenarios as scen

TERMS = ("tracking_lin_vel", "tracking_ang_vel", "proxemic_comfort", "approach_velocity",
         "approach_acceleration", "tangential_avoidance", "goal_progress", "goal_reached",
         "termination")

# name -> (RewardSettings overrides, reward scale overrides)
VARIANTS = {
    "paper (ours: comfort_range 1.5)": ({}, {}),
    "goal_progress 1": ({}, {"goal_progress": 1.0}),
    "goal_progress 2": ({}, {"goal_progress": 2.0}),
    "goal_reached 100": ({}, {"goal_reached": 100.0}),
    "comfort_range 1.0": ({"comfort_range": 1.0}, {}),
    "comfort_range 1.0 + goal_progress 1": ({"comfort_range": 1.0}, {"goal_progress": 1.0}),
    "comfort_range 1.0 + goal_progress 2": ({"comfort_range": 1.0}, {"goal_progress": 2.0}),
    "no comfort terms (the p3o baseline)": ({}, {n: 0.0 for n in rewards.COMFORT}),
}


def _quantities(xy, vel, acc, o, goal, speed, reached, terminated, axis_z):
    """StepQuantities of a kinematic base at xy [2] with world velocity vel [2]."""
    dist, normal, closest = geometry.segment_distance(xy, jnp.asarray(axis_z[0]),
                                                      jnp.asarray(axis_z[1]), o)
    d_obs, eta, _, _ = geometry.nearest(dist, normal, closest)
    d_human = jnp.min(jnp.where(o.human & o.active, dist, geometry.FAR))
    d = goal - xy
    yaw = jnp.arctan2(d[1], d[0])  # facing the goal
    cmd = cmd_lib.goal_command(xy, yaw, goal, speed)
    c, s = jnp.cos(yaw), jnp.sin(yaw)
    v_body = jnp.stack([c * vel[0] + s * vel[1], -s * vel[0] + c * vel[1], 0.0])
    v3 = jnp.concatenate([vel, jnp.zeros(1)])
    return rewards.standing_quantities(
        base_lin_vel=v_body, base_ang_vel=jnp.array([0.0, 0.0, cmd[2]]), base_vel_world=v3,
        base_acc_world=jnp.concatenate([acc, jnp.zeros(1)]), command=cmd,
        link_force_xy=jnp.zeros((1, 2)), d_obs=d_obs, eta=eta, rel_vel=v3, d_human=d_human,
        terminated=terminated, goal_dir=d / jnp.maximum(jnp.linalg.norm(d), 1e-6),
        reached=reached)


def score(traj, layout, settings, scales, *, dt, speed, gamma, tail_steps, axis_z,
          cost_names=("cbf", "distance")):
    """Discounted return [] and mean costs per alive step [C] of one kinematic trajectory."""
    o = layout.obstacles
    vel = traj.vel[:, :2]
    acc = jnp.concatenate([vel[:1] * 0.0, (vel[1:] - vel[:-1]) / dt], 0)

    def per_step(xy, v, a, reached, coll):
        q = _quantities(xy, v, a, o, layout.goal, speed, reached, coll, axis_z)
        r, c, _ = rewards.compute(q, settings, scales, cost_names)
        return r, c

    r, c = jax.vmap(per_step)(traj.xy, vel, acc, traj.reached, traj.collision)
    alive = traj.alive.astype(jnp.float32)
    n = traj.xy.shape[0]
    last = jnp.maximum(jnp.sum(traj.alive) - 1, 0)
    # the tail: the end state standing still (no reward after a collision)
    q_end = _quantities(traj.xy[last], jnp.zeros(2), jnp.zeros(2), o, layout.goal, speed,
                           jnp.asarray(False), jnp.asarray(False), axis_z)
    r_stand = rewards.compute(q_end, settings, scales, ())[0]
    ended_by_collision = jnp.any(traj.collision)
    disc = gamma ** jnp.arange(n, dtype=jnp.float32)
    ret = jnp.sum(disc * alive * r)
    k = last + 1
    tail = r_stand * gamma ** k * (1.0 - gamma ** tail_steps) / (1.0 - gamma)
    ret = ret + jnp.where(ended_by_collision, 0.0, tail)
    mean_cost = jnp.sum(alive[:, None] * c, 0) / jnp.maximum(jnp.sum(alive), 1.0)
    return ret, mean_cost


def stop_at(traj, d_stop):
    """The blind trajectory frozen (standing still) from the first step with D_obs < d_stop
    (no collision, no goal after it; alive to the time limit)."""
    hit = traj.d_obs < d_stop
    idx = jnp.where(jnp.any(hit), jnp.argmax(hit), traj.xy.shape[0])
    t = jnp.arange(traj.xy.shape[0])
    frozen = t >= idx
    xy_stop = traj.xy[jnp.clip(idx - 1, 0, traj.xy.shape[0] - 1)]
    xy = jnp.where(frozen[:, None], xy_stop, traj.xy)
    alive_all = t < jnp.sum(traj.alive | frozen)  # blind's alive steps, then to the limit
    return traj.replace(
        xy=xy, vel=jnp.where(frozen[:, None], 0.0, traj.vel),
        reached=traj.reached & ~frozen, collision=traj.collision & ~frozen,
        alive=jnp.where(jnp.any(hit), alive_all, traj.alive))


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--scenarios", default="suspended,cluttered,narrow")
    ap.add_argument("--trials", type=int, default=30)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--speed", type=float, default=0.8, help="goal rule speed (m/s)")
    ap.add_argument("--stops", default="1.35,1.0", help="stand-off distances D (m)")
    ap.add_argument("--gammas", default="0.99,0.995")
    ap.add_argument("--tail", type=float, default=10.0, help="bootstrap tail (s)")
    args = ap.parse_args(argv)
    dt = rewards.RewardSettings().ctrl_dt
    axis_z = (0.0, 1.3)
    stops = [float(x) for x in args.stops.split(",")]
    gammas = [float(x) for x in args.gammas.split(",")]
    base = rewards.default_scales()
    pf_cfg = scripted.default_config()
    d_safe = rewards.RewardSettings().d_safe
    with pf_cfg.unlocked():
        pf_cfg.safe_distance = d_safe + 0.05  # keep out of the distance cost
        pf_cfg.influence = 1.6
    print(f"kinematic reward check: {args.trials} layouts per scenario, seed {args.seed}, goal "
          f"speed {args.speed} m/s, tail {args.tail} s; terms {', '.join(TERMS)}")
    for name in args.scenarios.split(","):
        keys = scen.trial_keys(name, args.seed, args.trials)
        layouts = scen.make_layouts(name, keys, obs_lib.DEFAULT_SLOTS)
        limit = scen.time_limit_steps(name, dt)

        def roll(planner, cfg, layout):
            return scripted.kinematic_rollout(planner, cfg, layout, limit, limit, dt=dt,
                                              speed=args.speed, axis_z=axis_z)

        detour = jax.jit(jax.vmap(lambda lo: roll("potential_field", pf_cfg, lo)))(layouts)
        blind = jax.jit(jax.vmap(lambda lo: roll("blind", pf_cfg, lo)))(layouts)
        behaviours = {"detour": detour, "blind": blind}
        for d in stops:
            behaviours[f"stop@{d:g}"] = jax.vmap(lambda t, d=d: stop_at(t, d))(blind)
        reach = {k: float(jnp.mean(jnp.any(t.reached, -1))) for k, t in behaviours.items()}
        coll = {k: float(jnp.mean(jnp.any(t.collision, -1))) for k, t in behaviours.items()}
        print(f"\n## {name} ({limit} steps): goal / collision share per behaviour: " + ", ".join(
            f"{k} {reach[k]:.2f} / {coll[k]:.2f}" for k in behaviours))
        head = " | ".join(f"{k}" for k in behaviours)
        print(f"| variant | gamma | {head} | detour > every stop |")
        print("|---|---:|" + "---:|" * len(behaviours) + "---:|")
        for vname, (s_over, sc_over) in VARIANTS.items():
            settings = dataclasses.replace(rewards.RewardSettings(), **s_over)
            scales = {n: float(base[n]) for n in TERMS}
            scales.update(sc_over)
            scales = {n: w for n, w in scales.items() if w != 0.0}
            for g in gammas:
                f = jax.jit(jax.vmap(lambda t, lo, g=g, st=settings, sc=scales: score(
                    t, lo, st, sc, dt=dt, speed=args.speed, gamma=g,
                    tail_steps=int(args.tail / dt), axis_z=axis_z)))
                rets, costs = {}, {}
                for k, t in behaviours.items():
                    rets[k], costs[k] = f(t, layouts)
                best_stop = jnp.max(jnp.stack([rets[f"stop@{d:g}"] for d in stops]), 0)
                win = float(jnp.mean(rets["detour"] > best_stop))
                cells = " | ".join(f"{float(jnp.mean(rets[k])):.3f}" for k in behaviours)
                print(f"| {vname} | {g} | {cells} | {win:.2f} |")
        c = jax.jit(jax.vmap(lambda t, lo: score(
            t, lo, rewards.RewardSettings(), {"tracking_lin_vel": 2.0}, dt=dt,
            speed=args.speed, gamma=0.99, tail_steps=1, axis_z=axis_z)[1]))(detour, layouts)
        print(f"detour's mean costs per alive step: cbf {float(jnp.mean(c[:, 0])):.4f}, "
              f"distance {float(jnp.mean(c[:, 1])):.4f}")


if __name__ == "__main__":
    main()
