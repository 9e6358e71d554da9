"""Training curriculum: one difficulty level per env in [0, 1].

The level is what :func:`shc.envs.scenarios.training_layout` calls ``difficulty``:
at level ``l`` each obstacle slot is used with probability ``fill_prob * l`` and
people walk at ``l`` times their sampled speed (a share ``joystick_prob`` of
episodes stays obstacle-free whatever the level). Each env's level moves when
one of its episodes ends:

* success (goal reached, no collision, no fall): ``+ step_up``;
* failure (collision or fall): ``- step_down``;
* any other end (time-out, or an obstacle-free joystick episode): ``+ step_timeout``
  (0 by default);

then it is clipped to ``[min_level, max_level]``. An env that keeps failing thus
gets easier layouts, one that keeps succeeding harder ones, and the batch spreads
over the levels the policy can just handle.

Usage with the learner (per-env difficulty by vmapping ``params.difficulty``)::

    cur = curriculum.init(num_envs, curriculum.default_config())
    p = curriculum.apply(env_params, cur)             # difficulty f32 [num_envs]
    axes = curriculum.params_axes(p)                  # vmap in_axes for p
    states = jax.vmap(env.reset, in_axes=(axes, 0))(p, keys)
    ...
    cur = curriculum.update(cur, state.done, state.metrics["success"],
                            jnp.maximum(state.metrics["collision"], state.metrics["fall"]))

All functions are pure and jittable; the state is a flax struct (checkpointable).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import ml_collections
from flax import struct


def default_config() -> ml_collections.ConfigDict:
    c = ml_collections.ConfigDict()
    c.init_level = 0.0  # level of every env at the start of training
    c.init_spread = 0.0  # envs start evenly spread over [init_level, init_level + init_spread]
    c.step_up = 0.05  # per successful episode
    c.step_down = 0.1  # per collision / fall
    c.step_timeout = 0.0  # per other episode end (time-out, joystick episode)
    c.min_level = 0.0
    c.max_level = 1.0
    c.ema = 0.05  # smoothing of the per-env success-rate statistic
    return c


@struct.dataclass
class CurriculumState:
    level: jax.Array  # f32 [num_envs] difficulty in [min_level, max_level]
    episodes: jax.Array  # i32 [num_envs] finished episodes
    success_rate: jax.Array  # f32 [num_envs] EMA of episode success (statistic only)
    step_up: jax.Array  # f32 [] (config values as arrays: the state is self-contained)
    step_down: jax.Array
    step_timeout: jax.Array
    min_level: jax.Array
    max_level: jax.Array
    ema: jax.Array


def init(num_envs: int, cfg: ml_collections.ConfigDict | None = None) -> CurriculumState:
    """Initial state for ``num_envs`` envs."""
    cfg = default_config() if cfg is None else cfg
    f = lambda x: jnp.asarray(x, jnp.float32)  # noqa: E731
    spread = jnp.linspace(0.0, 1.0, num_envs) if num_envs > 1 else jnp.zeros((num_envs,))
    level = jnp.clip(cfg.init_level + cfg.init_spread * spread, cfg.min_level, cfg.max_level)
    return CurriculumState(
        level=level.astype(jnp.float32), episodes=jnp.zeros((num_envs,), jnp.int32),
        success_rate=jnp.zeros((num_envs,), jnp.float32), step_up=f(cfg.step_up),
        step_down=f(cfg.step_down), step_timeout=f(cfg.step_timeout),
        min_level=f(cfg.min_level), max_level=f(cfg.max_level), ema=f(cfg.ema))


def update(state: CurriculumState, done, success, failure) -> CurriculumState:
    """Moves the level of every env whose episode ended this step.

    Args:
      done, success, failure: [num_envs] (bool or 0/1 floats) from the env step:
        ``state.done``, ``metrics['success']`` and collision-or-fall. Success wins if
        both are set (the env never sets both).
    """
    d = jnp.asarray(done) > 0
    s = d & (jnp.asarray(success) > 0)
    f = d & ~s & (jnp.asarray(failure) > 0)
    other = d & ~s & ~f
    delta = (jnp.where(s, state.step_up, 0.0) - jnp.where(f, state.step_down, 0.0)
             + jnp.where(other, state.step_timeout, 0.0))
    level = jnp.clip(state.level + delta, state.min_level, state.max_level)
    rate = jnp.where(d, (1 - state.ema) * state.success_rate + state.ema * s, state.success_rate)
    return state.replace(level=level.astype(jnp.float32), episodes=state.episodes + d,
                         success_rate=rate.astype(jnp.float32))


def levels(state: CurriculumState) -> jax.Array:
    """Per-env difficulty, f32 [num_envs]."""
    return state.level


def apply(env_params, state: CurriculumState):
    """``env_params`` with ``difficulty`` = the per-env levels [num_envs]."""
    return env_params.replace(difficulty=levels(state))


def params_axes(env_params):
    """``jax.vmap`` in_axes for params from :func:`apply`: 0 for ``difficulty``, None
    for every other field."""
    axes = jax.tree.map(lambda _: None, env_params)
    return axes.replace(difficulty=0)


def summary(state: CurriculumState) -> dict:
    """Scalars for logging: mean / min / max level, mean success-rate statistic."""
    return {"curriculum/level_mean": jnp.mean(state.level),
            "curriculum/level_min": jnp.min(state.level),
            "curriculum/level_max": jnp.max(state.level),
            "curriculum/success_rate": jnp.mean(state.success_rate)}
