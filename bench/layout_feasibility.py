"""How passable the training curriculum's obstacle layouts are, level by level.

    python -m bench.layout_feasibility [--levels 0.25,0.5,0.75,1] [--layouts 200]
        [--radii 0.3,0.4,0.8] [--seed 0] [--scenarios] [--lane-half-width W]
        [--json OUT.json]

For each curriculum level it samples ``--layouts`` goal-directed training layouts
(``scenarios.training_layout`` with the default ``env.layout`` config, joystick episodes
left out) and reports how many obstacles are active and the share of layouts in which a
disc of each radius in ``--radii`` can go from the start to the goal without coming
closer than that radius to any obstacle (``scenarios.free_path_exists``: ``D_obs`` from
the robot axis on a 5 cm grid, obstacles at their t = 0 positions, so walking people are
frozen where they start). A radius of 0.4 m is the evaluation scenarios' own passability
check (tests/test_scenarios.py); 0.8 m is ``d_safe``, the distance at which the
``distance`` cost and the CBF's ``h_D`` turn on, so the 0.8 m column is the share of
layouts in which a policy can reach the goal without paying them at all. With
``--scenarios`` the same columns for the evaluation scenarios' trial layouts (seed 0).
``--lane-half-width W`` samples the training layouts with ``env.layout.lane_half_width =
W`` (a lane kept free of the static obstacles; walking people still cross it).

Host-side numpy/scipy around one jitted distance program: ~0.1-0.3 s a layout on a
2-core CPU. It says what the curriculum asks for at each level, not what a policy does.
"""

from __future__ import annotations

import argparse
import json
import time

import jax
import numpy as np

from shc.envs import obstacles as obs_lib
from shc.envs import scenarios


def _floats(text: str, name: str) -> list[float]:
    try:
        vals = [float(v) for v in text.split(",") if v.strip()]
    except ValueError:
        raise ValueError(f"--{name} must be comma-separated numbers, got {text!r}") from None
    if not vals:
        raise ValueError(f"--{name} is empty")
    return vals


def check_levels(levels) -> None:
    bad = [lv for lv in levels if not 0.0 <= lv <= 1.0]
    if bad:
        raise ValueError(f"--levels must be curriculum difficulties in [0, 1], got {bad}")


def check_radii(radii) -> None:
    bad = [r for r in radii if r <= 0.0]
    if bad:
        raise ValueError(f"--radii must be positive distances in metres, got {bad}")


def _one(batch, i):
    return jax.tree.map(lambda x: x[i], batch)


def goal_layouts(level: float, num: int, seed: int, cfg=None):
    """``num`` goal-directed training layouts at difficulty ``level`` (batched, host)."""
    cfg = (scenarios.default_training_config() if cfg is None else cfg
           ).copy_and_resolve_references()
    with cfg.unlocked():
        cfg.joystick_prob = 0.0
    keys = jax.random.split(jax.random.fold_in(jax.random.PRNGKey(seed), int(level * 1000)),
                            num)
    fn = jax.jit(jax.vmap(lambda k: scenarios.training_layout(k, obs_lib.DEFAULT_SLOTS, cfg,
                                                              level)))
    return jax.device_get(fn(keys))


def passability(batch, radii) -> dict:
    """Per radius, the share of the batch's layouts with a free start-goal path, and the
    mean / max number of active obstacles."""
    n = int(np.asarray(batch.goal).shape[0])
    active = np.asarray(batch.obstacles.active).sum(-1)
    free = {r: 0 for r in radii}
    for i in range(n):
        lay = _one(batch, i)
        for r in radii:
            free[r] += scenarios.free_path_exists(lay, radius=r)
    return {"layouts": n, "active_mean": float(active.mean()), "active_max": int(active.max()),
            "free": {f"{r:g}": free[r] / n for r in radii}}


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--levels", default="0.25,0.5,0.75,1")
    ap.add_argument("--layouts", type=int, default=200)
    ap.add_argument("--radii", default="0.3,0.4,0.8")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--scenarios", action="store_true",
                    help="also the evaluation scenarios' trial layouts (seed 0)")
    ap.add_argument("--lane-half-width", type=float, default=None,
                    help="env.layout.lane_half_width of the training layouts (default: "
                         "the config's, 0 = no lane)")
    ap.add_argument("--json", default="", help="write the rows to this file")
    a = ap.parse_args(argv)
    levels, radii = _floats(a.levels, "levels"), _floats(a.radii, "radii")
    check_levels(levels)
    check_radii(radii)
    if a.layouts < 1:
        raise ValueError(f"--layouts must be at least 1, got {a.layouts}")

    cfg = scenarios.default_training_config()
    if a.lane_half_width is not None:
        if a.lane_half_width < 0:
            raise ValueError(f"--lane-half-width must be >= 0, got {a.lane_half_width}")
        cfg.lane_half_width = a.lane_half_width
    rows = []
    head = f"{'layouts':<22}{'n':>5}{'active':>8}{'max':>5}" + "".join(
        f"{'free r=' + format(r, 'g'):>12}" for r in radii)
    print(head)
    t0 = time.time()

    def show(name, row):
        rows.append(dict(name=name, **row))
        print(f"{name:<22}{row['layouts']:>5}{row['active_mean']:>8.2f}{row['active_max']:>5}"
              + "".join(f"{row['free'][format(r, 'g')]:>12.2f}" for r in radii), flush=True)

    for lv in levels:
        show(f"training level {lv:g}", passability(goal_layouts(lv, a.layouts, a.seed, cfg),
                                                   radii))
    if a.scenarios:
        for name in scenarios.SCENARIOS:
            keys = scenarios.trial_keys(name, 0, 30 if name != "ablation" else 10)
            show(f"scenario {name}", passability(jax.device_get(scenarios.make_layouts(name, keys)),
                                                 radii))
    print(f"({time.time() - t0:.0f} s)")
    if a.json:
        with open(a.json, "w") as f:
            json.dump({"seed": a.seed, "radii": radii,
                       "lane_half_width": float(cfg.lane_half_width), "rows": rows}, f, indent=1)


if __name__ == "__main__":
    main()
