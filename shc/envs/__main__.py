"""Demo: roll out 2 vmapped G1 envs for a few steps and print rewards and costs per term.

    python -m shc.envs [--steps 10] [--lidar]
"""

import argparse

import jax
import jax.numpy as jnp

from shc.envs import nav


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--steps", type=int, default=10)
    ap.add_argument("--envs", type=int, default=2)
    ap.add_argument("--lidar", action="store_true", help="also cast the Mid-360 (1000 rays)")
    a = ap.parse_args()
    cfg = nav.default_config()
    if a.lidar:
        from shc.lidar import sensor
        cfg.lidar = sensor.default_config()
        cfg.lidar.enabled = True
        cfg.lidar.n_rays = 1000
    env = nav.NavEnv(cfg)
    params = env.default_params()
    print(f"compiling reset/step for {a.envs} envs (about a minute on a CPU)...", flush=True)
    reset = jax.jit(jax.vmap(env.reset, in_axes=(None, 0)))
    step = jax.jit(jax.vmap(env.step, in_axes=(None, 0, 0)))
    state = reset(params, jax.random.split(jax.random.PRNGKey(0), a.envs))
    key = jax.random.PRNGKey(1)
    total_r = jnp.zeros(a.envs)
    total_c = jnp.zeros((a.envs, len(env.cost_names)))
    for _ in range(a.steps):
        key, k = jax.random.split(key)
        state = step(params, state, 0.1 * jax.random.normal(k, (a.envs, env.action_size)))
        total_r += state.reward
        total_c += state.cost
    print(f"after {a.steps} steps: return {total_r}, costs {dict(zip(env.cost_names, total_c.T))}")
    print("last step, per term (unscaled):")
    for k, v in sorted(state.metrics.items()):
        print(f"  {k:34s} {v}")
    for k, v in state.obs.items():
        print(f"obs[{k!r}] {v.shape} {v.dtype}")


if __name__ == "__main__":
    main()
