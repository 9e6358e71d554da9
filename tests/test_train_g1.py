"""The learner on the real G1 env: one compile, two steps, LiDAR and per-env curriculum."""

import jax
import numpy as np

from configs import g1 as g1_configs
from shc.agents import learner as learner_lib
from shc.envs import nav


def test_g1_smoke_train_step_runs_twice_with_lidar_and_curriculum():
    cfg = g1_configs.get_config("smoke")
    env = nav.NavEnv(cfg.env)
    assert env.observation_spec["lidar"][0] == (cfg.env.lidar.obs_points, 3)
    assert cfg.env.lidar.n_rays == 4 * cfg.env.lidar.obs_points  # nearest of every 4 rays
    learner = learner_lib.make_learner(env, cfg)
    state = learner.init(jax.random.PRNGKey(0))
    n = cfg.train.num_envs
    assert state.curriculum.level.shape == (n,)
    for _ in range(2):
        state, m = learner.train_step(state)
    m = jax.device_get(m)
    assert learner.train_step.trace_count() == 1
    assert int(state.env_steps) == 2 * n * cfg.train.unroll_length
    for k in ("loss/total", "rollout/reward", "rollout/cost/cbf", "curriculum/level_mean"):
        assert np.isfinite(m[k]), k
    for leaf in jax.tree.leaves(state.params):
        assert np.all(np.isfinite(np.asarray(leaf)))
    levels = np.asarray(state.curriculum.level)
    assert np.all((levels >= 0.0) & (levels <= 1.0))


def test_nav_env_curriculum_moves_each_env_by_its_own_episodes():
    import jax.numpy as jnp
    env = nav.NavEnv(nav.default_config())
    cur = env.init_curriculum(3)
    cur = cur.replace(level=jnp.full((3,), 0.5))
    done = jnp.array([[1.0, 1.0, 0.0], [0.0, 0.0, 0.0]])  # [T=2, B=3]
    metrics = {"success": jnp.array([[1.0, 0.0, 0.0], [0.0, 0.0, 0.0]]),
               "collision": jnp.array([[0.0, 1.0, 0.0], [0.0, 0.0, 0.0]]),
               "fall": jnp.zeros((2, 3)), "joystick": jnp.zeros((2, 3))}
    new = env.update_curriculum(cur, done, metrics)
    np.testing.assert_allclose(new.level, [0.55, 0.4, 0.5], atol=1e-6)
    p = env.apply_curriculum(env.default_params(), new)
    assert p.difficulty.shape == (3,) and env.curriculum_axes(p).difficulty == 0
