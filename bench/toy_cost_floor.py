"""Does normalized P3O keep pushing away from a cost once it has nearly vanished? A check
of ``agent.cost_adv_std_min`` on the toy CMDP.

    python -m bench.toy_cost_floor [--seeds 0 1] [--steps 300] [--floors 0,0.05,0.2,1]

P3O divides each cost's advantages by their batch std ``σ_C`` (and the violation term by
it too), so a cost that has become rare still enters the policy loss with unit variance
as long as its violation term is positive, which with ``d_j = 0`` it is whenever the
cost is ever paid. On the G1 (``p3o_cbf`` chunks 3-4, training/README.md) ``σ_C`` of the
``cbf`` and ``distance`` costs fell 6.5x / 4x while the policy learned to walk wide
detours that time out. ``agent.cost_adv_std_min`` floors ``σ_C``: below the floor a
cost's advantages are no longer scaled up (the G1 variants: 0, the paper's plain
normalization; the toy config: 0.05). This trains the toy's P3O (``configs/g1.py:toy``,
the hazard disc on the straight line, cost limits as configured there) with each floor
for ``--steps`` train steps per seed and prints, per floor (means over seeds): reward and
hazard / wall cost per step and the success rate over the last 20 steps, the mean length
of the episodes that ended there (nearly all reach the goal; a wider or slower detour is
longer), and the
hazard's ``σ_C`` at the start and at the end. The toy is not the G1: it says whether the
mechanism exists on a task where the answer takes minutes, not what a G1 floor should be.
"""

from __future__ import annotations

import argparse
import time

import jax
import numpy as np

from bench.layout_feasibility import _floats as parse_floats
from configs import g1 as g1_configs
from shc.agents import learner as learner_lib
from shc.envs.toy import ToyEnv

KEYS = ("rollout/reward", "rollout/cost/hazard", "rollout/cost/wall", "episode_end/success",
        "episode/length", "constraint/cost_adv_std/hazard")


def _floats(text: str) -> list[float]:
    vals = parse_floats(text, "floors")
    if any(v < 0 for v in vals):
        raise ValueError(f"--floors must be non-negative numbers, got {text!r}")
    return vals


def run(floor: float, seed: int, steps: int) -> dict[str, np.ndarray]:
    """Train the toy P3O with ``agent.cost_adv_std_min = floor``; per-step metric series."""
    cfg = g1_configs.get_config("toy")
    with cfg.unlocked():
        cfg.agent.cost_adv_std_min = float(floor)
    learner = learner_lib.make_learner(ToyEnv(cfg.env), cfg)
    state = learner.init(jax.random.PRNGKey(seed))
    out = {k: [] for k in KEYS}
    for _ in range(steps):
        state, m = learner.train_step(state)
        m = jax.device_get(m)
        for k in KEYS:
            out[k].append(float(m[k]) if k in m else float("nan"))
    return {k: np.asarray(v) for k, v in out.items()}


def summary(series: dict[str, np.ndarray], last: int = 20) -> dict[str, float]:
    """Means over the last ``last`` steps (NaN-aware: steps without an episode end)."""
    tail = {k: v[-last:] for k, v in series.items()}
    s = series["constraint/cost_adv_std/hazard"]
    return {
        "reward": float(np.nanmean(tail["rollout/reward"])),
        "hazard": float(np.nanmean(tail["rollout/cost/hazard"])),
        "wall": float(np.nanmean(tail["rollout/cost/wall"])),
        "success": float(np.nanmean(tail["episode_end/success"])),
        "length": float(np.nanmean(tail["episode/length"])),
        "sigma_first": float(np.nanmean(s[:10])),
        "sigma_last": float(np.nanmean(s[-last:])),
    }


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1])
    ap.add_argument("--steps", type=int, default=300)
    ap.add_argument("--floors", default="0,0.05,0.2,1")
    args = ap.parse_args(argv)
    floors = _floats(args.floors)
    if args.steps < 20:
        raise ValueError(f"--steps must be at least 20 (the summary's window), got {args.steps}")
    print("floor   reward  hazard    wall  success  ep.len  sigma_C first->last   (s)")
    for f in floors:
        t0 = time.time()
        rows = [summary(run(f, s, args.steps)) for s in args.seeds]
        m = {k: np.mean([r[k] for r in rows]) for k in rows[0]}
        print(f"{f:5.2f}  {m['reward']:7.4f} {m['hazard']:7.4f} {m['wall']:7.4f} "
              f"{m['success']:8.3f} {m['length']:7.1f}  {m['sigma_first']:8.4f} -> "
              f"{m['sigma_last']:.4f}   ({time.time() - t0:.0f})")
        print("       per seed hazard: " + " ".join(f"{r['hazard']:.4f}" for r in rows)
              + "  length: " + " ".join(f"{r['length']:.1f}" for r in rows), flush=True)


if __name__ == "__main__":
    main()
