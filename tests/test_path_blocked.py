"""scenarios.path_blocked: a static obstacle on the straight start-goal line (no physics)."""
import jax
import jax.numpy as jnp
import numpy as np

from shc.envs import obstacles as obs_lib
from shc.envs import scenarios


def _layout(xy, radius=0.2, vel=(0.0, 0.0), joystick=False):
    o = obs_lib.empty(obs_lib.DEFAULT_SLOTS)
    i = 12  # the first cylinder slot
    o = o.replace(pos=o.pos.at[i].set(jnp.array([xy[0], xy[1], 0.8])),
                  size=o.size.at[i].set(jnp.array([radius, 0.8, 0.0])),
                  vel=o.vel.at[i, :2].set(jnp.array(vel)), active=o.active.at[i].set(True))
    return scenarios.Layout(obstacles=o, start=jnp.array([0.0, 0.0, 0.0]),
                            goal=jnp.array([6.0, 0.0]), joystick=jnp.array(joystick))


def test_path_blocked_by_a_pillar_on_the_line_only():
    assert bool(scenarios.path_blocked(_layout((3.0, 0.0))))
    # surface 0.34 m from the line: blocked at 0.35, not at 0.3
    assert bool(scenarios.path_blocked(_layout((3.0, 0.54))))
    assert not bool(scenarios.path_blocked(_layout((3.0, 0.54)), radius=0.3))
    assert not bool(scenarios.path_blocked(_layout((3.0, 1.0))))
    # beyond the goal, walking people and joystick episodes do not count
    assert not bool(scenarios.path_blocked(_layout((7.0, 0.0))))
    assert not bool(scenarios.path_blocked(_layout((3.0, 0.0), vel=(0.5, 0.0))))
    assert not bool(scenarios.path_blocked(_layout((3.0, 0.0), joystick=True)))


def test_path_blocked_share_of_training_layouts_rises_with_the_level():
    cfg = scenarios.default_training_config()
    with cfg.unlocked():
        cfg.joystick_prob = 0.0
    f = jax.jit(jax.vmap(lambda k, lv: scenarios.path_blocked(
        scenarios.training_layout(k, obs_lib.DEFAULT_SLOTS, cfg, lv)), in_axes=(0, None)))
    keys = jax.random.split(jax.random.PRNGKey(0), 400)
    share = [float(np.mean(f(keys, jnp.float32(lv)))) for lv in (0.0, 0.1, 0.5, 1.0)]
    assert share[0] == 0.0
    assert 0.1 < share[1] < 0.5 < share[2] <= share[3]


def test_env_reports_blocked_success(g1_env, g1_fns):
    """reset_to_layout stores path_blocked; a goal reached on a blocked episode counts in
    metrics['blocked_success'], one on a free layout only in 'success'."""
    from conftest import nominal_params
    reset, step = g1_fns
    p = nominal_params(g1_env)
    lays = [_layout((3.0, 0.0)), _layout((3.0, 2.0))]
    lay = jax.tree.map(lambda a, b: jnp.stack([a, b]), *lays)
    keys = jax.random.split(jax.random.PRNGKey(0), 2)
    s = jax.jit(jax.vmap(g1_env.reset_to_layout, in_axes=(None, 0, 0)))(p, keys, lay)
    np.testing.assert_array_equal(s.info.blocked, [True, False])
    np.testing.assert_array_equal(s.metrics["blocked"], [0.0, 0.0])  # reset: zeros
    # the goal put under each robot: both reach it on the first step
    s = s.replace(info=s.info.replace(goal=s.data.qpos[:, :2]))
    t = step(p, s, jnp.zeros((2, 29)))
    np.testing.assert_array_equal(t.metrics["success"], [1.0, 1.0])
    np.testing.assert_array_equal(t.metrics["cost/failure"], [0.0, 0.0])  # a goal: no failure
    np.testing.assert_array_equal(t.metrics["blocked"], [1.0, 0.0])
    np.testing.assert_array_equal(t.metrics["blocked_success"], [1.0, 0.0])
