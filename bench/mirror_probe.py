"""Does a policy pick its detour side by what it sees? The evaluation layouts against their
mirror images.

    python -m bench.mirror_probe --checkpoint training/p3o_cbf/policy \
        [--scenarios ablation,cluttered,narrow] [--trials 10] [--seconds 8]

Each trial layout of the chosen evaluation scenarios (``scenarios.trial_keys``, seed 0, as
``shc.evaluate`` draws them) is run with the deterministic policy in MJX as drawn and
mirrored in the start-goal frame's lateral axis (every obstacle's, the start's and the goal's
``y`` negated, yaws and lateral velocities too: the world's reflection ``y -> -y``, a valid
layout of its own; the scenarios start at the origin with the goal ahead on ``+x``, so
it swaps left and right of the course). Per trial it takes the
robot's signed lateral excursion over the first ``--seconds`` (the ``y`` of the alive
point farthest from the x axis; of the mirrored run with its sign flipped back). A policy
that reads where the obstacles are mirrors its path: the two excursions agree in sign
("mirrors"). A policy with a fixed preference goes the same way in the world in both runs:
opposite signs after the flip ("same world side"). Excursions under ``--min-excursion``
(default 0.3 m) in either run count as "straight". A third run, the control, has every
obstacle removed (its excursion says how far the goal rule alone takes the robot off the
line: the goals lie up to ~0.3 m off it). The MJX G1 is not exactly
left-right symmetric (its model and the float order), so paths that mirror still differ a
little. Prints one row per trial and the counts; CPU, ~5 min for 30 trials of 8 s.
"""

from __future__ import annotations

import argparse
import dataclasses

import jax.numpy as jnp
import numpy as np

from shc import evaluate as ev
from shc.envs import mirror
from shc.envs import obstacles as obs_lib
from shc.envs import scenarios as scen


def mirror_layout(layout: scen.Layout) -> scen.Layout:
    """``y -> -y`` of a layout (any leading batch axes): positions, velocities, yaws,
    the start pose and the goal."""
    start = layout.start * jnp.array([1.0, -1.0, -1.0])
    goal = layout.goal * jnp.array([1.0, -1.0])
    return layout.replace(obstacles=mirror.mirror_obstacles(layout.obstacles), start=start,
                          goal=goal)


def without_obstacles(layout: scen.Layout) -> scen.Layout:
    """The layout with every obstacle slot parked and inactive (the control run)."""
    o = layout.obstacles
    park = jnp.broadcast_to(jnp.asarray(obs_lib.PARK_POS, o.pos.dtype), o.pos.shape)
    mo = o.replace(pos=park, vel=jnp.zeros_like(o.vel), active=jnp.zeros_like(o.active))
    return layout.replace(obstacles=mo)


def lateral_excursion(xy: np.ndarray, alive: np.ndarray, steps: int) -> float:
    """Signed ``y`` of the alive point farthest from the x axis among the first ``steps``
    (0 if none is alive). xy f32 [T, 2], alive bool [T]."""
    y = np.where(alive[:steps], xy[:steps, 1], 0.0)
    i = int(np.argmax(np.abs(y)))
    return float(y[i])


def classify(e_orig: float, e_mirror_flipped: float, min_excursion: float) -> str:
    """"straight" / "mirrors" / "same world side" (see the module doc)."""
    if min(abs(e_orig), abs(e_mirror_flipped)) < min_excursion:
        return "straight"
    return "mirrors" if np.sign(e_orig) == np.sign(e_mirror_flipped) else "same world side"


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--checkpoint", required=True)
    ap.add_argument("--scenarios", default="ablation,cluttered,narrow")
    ap.add_argument("--trials", type=int, default=10)
    ap.add_argument("--seconds", type=float, default=8.0)
    ap.add_argument("--min-excursion", type=float, default=0.3)
    args = ap.parse_args(argv)
    names = [s for s in args.scenarios.split(",") if s]
    for n in names:
        scen._check_name(n)
    if args.trials < 1 or args.seconds <= 0:
        raise ValueError("--trials must be >= 1 and --seconds > 0")
    policy = ev.checkpoint_policy(args.checkpoint)
    env_cfg = policy.env_cfg
    dt = float(env_cfg.ctrl_dt)
    steps = max(1, int(round(args.seconds / dt)))
    batch = ev.make_batch(names, args.trials, args.trials, 0, ev.slot_kinds_of(env_cfg), dt,
                          max_steps=steps)
    mirrored = dataclasses.replace(batch, layouts=mirror_layout(batch.layouts))
    goal_speed = ev.DEFAULT_GOAL_SPEED
    tr, _ = ev.run_policy(policy, batch, goal_speed=goal_speed, env_cfg=env_cfg)
    tm, _ = ev.run_policy(policy, mirrored, goal_speed=goal_speed, env_cfg=env_cfg)
    empty = dataclasses.replace(batch, layouts=without_obstacles(batch.layouts))
    tc, _ = ev.run_policy(policy, empty, goal_speed=goal_speed, env_cfg=env_cfg)
    counts = {}
    print("scenario   trial  excursion m: as drawn / mirrored, flipped back / no obstacles"
          "  verdict")
    for name in names:
        for k, i in enumerate(range(*batch.slices[name].indices(len(batch.limits)))):
            e0 = lateral_excursion(np.asarray(tr.xy[i]), np.asarray(tr.alive[i]), steps)
            e1 = -lateral_excursion(np.asarray(tm.xy[i]), np.asarray(tm.alive[i]), steps)
            ec = lateral_excursion(np.asarray(tc.xy[i]), np.asarray(tc.alive[i]), steps)
            v = classify(e0, e1, args.min_excursion)
            counts[v] = counts.get(v, 0) + 1
            print(f"{name:10s} {k:5d}  {e0:+6.2f} / {e1:+6.2f} / {ec:+6.2f}{'':22s}  {v}")
    print("counts: " + ", ".join(f"{k} {v}" for k, v in sorted(counts.items())))


if __name__ == "__main__":
    main()
