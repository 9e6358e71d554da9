"""Training curriculum: one difficulty level per env in [0, 1].

The level is what :func:`shc.envs.scenarios.training_layout` calls ``difficulty``:
at level ``l`` each obstacle slot is used with probability ``fill_prob * l`` and
people walk at ``l`` times their sampled speed (a share ``joystick_prob`` of
episodes stays obstacle-free whatever the level). Each env's level moves when
one of its episodes ends:

* success (goal reached, no collision, no fall): ``+ step_up``;
* failure (collision or fall): ``- step_down``;
* any other end (a time-out): ``+ step_timeout`` (0 by default; < 0 lowers the level, so
  a policy that times out at a level does not climb past it on its rare goals);
* an end the caller marks ``hold`` (the G1 env: obstacle-free joystick episodes, which say
  nothing about the obstacle level): no change;

then it is clipped to ``[min_level, max_level]``. An env that keeps failing thus
gets easier layouts, one that keeps succeeding harder ones, and the batch spreads
over the levels the policy can just handle.

Usage with the learner (per-env difficulty by vmapping ``params.difficulty``)::

    cfg = curriculum.default_config()
    cur = curriculum.init(num_envs, cfg)
    p = curriculum.apply(env_params, cur)             # difficulty f32 [num_envs]
    axes = curriculum.params_axes(p)                  # vmap in_axes for p
    states = jax.vmap(env.reset, in_axes=(axes, 0))(p, keys)
    ...
    cur = curriculum.update(cur, state.done, state.metrics["success"],
                            jnp.maximum(state.metrics["collision"], state.metrics["fall"]), cfg)

All functions are pure and jittable; the state is a flax struct (checkpointable) of the
per-env statistics only, and the settings always come from ``cfg``, so a run resumed with
another ``env.curriculum.step_down`` (say) uses it.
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
    c.step_timeout = 0.0  # per other episode end (time-out); may be < 0
    c.min_level = 0.0
    c.max_level = 1.0
    c.ema = 0.05  # smoothing of the per-env success-rate statistic
    return c


@struct.dataclass
class CurriculumState:
    """The per-env statistics only: the settings (step sizes, bounds, ``ema``) are the
    config's, passed to :func:`update`, so a resumed run follows its own config."""
    level: jax.Array  # f32 [num_envs] difficulty in [min_level, max_level]
    episodes: jax.Array  # i32 [num_envs] finished episodes
    success_rate: jax.Array  # f32 [num_envs] EMA of episode success (statistic only)


def check_config(cfg: ml_collections.ConfigDict) -> None:
    """Raises ValueError unless 0 <= min_level <= max_level <= 1, step_up, step_down and
    init_spread are >= 0 (step_timeout may take either sign) and 0 < ema <= 1 (a swapped
    pair of bounds silently pinned every level to max_level)."""
    lo, hi = float(cfg.min_level), float(cfg.max_level)
    if not 0.0 <= lo <= hi <= 1.0:
        raise ValueError(f"env.curriculum needs 0 <= min_level <= max_level <= 1, got "
                         f"min_level={lo}, max_level={hi}")
    for k in ("step_up", "step_down", "init_spread"):
        if float(cfg.get(k, 0.0)) < 0:  # (older saved configs lack some keys)
            raise ValueError(f"env.curriculum.{k} must be >= 0, got {cfg[k]}")
    if not 0.0 < float(cfg.get("ema", 0.05)) <= 1.0:
        raise ValueError(f"env.curriculum.ema must lie in (0, 1], got {cfg.ema}")


def init(num_envs: int, cfg: ml_collections.ConfigDict | None = None) -> CurriculumState:
    """Initial state for ``num_envs`` envs (``cfg`` checked by :func:`check_config`)."""
    cfg = default_config() if cfg is None else cfg
    check_config(cfg)
    spread = jnp.linspace(0.0, 1.0, num_envs) if num_envs > 1 else jnp.zeros((num_envs,))
    level = jnp.clip(cfg.init_level + cfg.init_spread * spread, cfg.min_level, cfg.max_level)
    return CurriculumState(
        level=level.astype(jnp.float32), episodes=jnp.zeros((num_envs,), jnp.int32),
        success_rate=jnp.zeros((num_envs,), jnp.float32))


def update(state: CurriculumState, done, success, failure,
           cfg: ml_collections.ConfigDict, hold=None) -> CurriculumState:
    """Moves the level of every env whose episode ended this step.

    Args:
      done, success, failure: [num_envs] (bool or 0/1 floats) from the env step:
        ``state.done``, ``metrics['success']`` and collision-or-fall. Success wins if
        both are set (the env never sets both).
      cfg: the curriculum settings (:func:`default_config`; Python numbers, constants
        of the compiled step).
      hold: optional [num_envs] (bool or 0/1): ends that leave the level as it is (they
        still count as episodes, and as non-successes in the success rate).
    """
    d = jnp.asarray(done) > 0
    s = d & (jnp.asarray(success) > 0)
    f = d & ~s & (jnp.asarray(failure) > 0)
    other = d & ~s & ~f
    if hold is not None:
        other = other & ~(jnp.asarray(hold) > 0)
    delta = (jnp.where(s, float(cfg.step_up), 0.0) - jnp.where(f, float(cfg.step_down), 0.0)
             + jnp.where(other, float(cfg.step_timeout), 0.0))
    level = jnp.clip(state.level + delta, float(cfg.min_level), float(cfg.max_level))
    ema = float(cfg.ema)
    rate = jnp.where(d, (1 - ema) * state.success_rate + ema * s, state.success_rate)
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


def success_rate(state: CurriculumState, ema: float) -> jax.Array:
    """Mean over the envs that finished an episode of their bias-corrected success EMA,
    f32 []: ``success_rate / (1 - (1 - ema)^episodes)`` (the EMA starts at 0, so after n
    episodes it holds only ``1 - (1 - ema)^n`` of the weight: 0.35 after the ~8.5
    episodes per env of ``p3o_cbf`` chunk 1, at ema 0.05). 0 if none finished."""
    n = state.episodes.astype(jnp.float32)
    weight = 1.0 - (1.0 - float(ema)) ** n
    done = state.episodes > 0
    rate = jnp.where(done, state.success_rate / jnp.where(done, weight, 1.0), 0.0)
    return jnp.sum(rate) / jnp.maximum(jnp.sum(done), 1)


def summary(state: CurriculumState, ema: float) -> dict:
    """Scalars for logging: mean / min / max level, and :func:`success_rate` (until the
    twenty-fourth session the plain mean of the uncorrected EMAs, 0.35-0.46 of the rate
    in the ``p3o_cbf`` chunks)."""
    return {"curriculum/level_mean": jnp.mean(state.level),
            "curriculum/level_min": jnp.min(state.level),
            "curriculum/level_max": jnp.max(state.level),
            "curriculum/success_rate": success_rate(state, ema)}
