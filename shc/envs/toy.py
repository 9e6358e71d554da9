"""A tiny constrained point-mass task that follows the ``shc`` environment protocol.

It exists for tests and for a learning check of the agents (seconds of CPU, not
hours of physics). The protocol is the one the G1 navigation env implements::

    env = ToyEnv(cfg)                      # python object, static data
    params = env.default_params()          # flax.struct pytree, shared by all envs
    state = env.reset(params, key)         # one env, unbatched (vmap it yourself)
    state = env.step(params, state, action)
    env.observation_spec                   # name -> (shape, dtype)
    env.action_size, env.cost_names

There is no auto-reset: after ``state.done`` the learner must put a fresh
``env.reset`` state in its place.

The task: a point in the plane starts near ``(-1, 0)`` and must reach the goal
at ``(1, 0)``. The action is a velocity command in ``[-1, 1]^2`` (clipped, then
norm-clipped to 1), scaled by ``max_step`` per step. The reward is the progress
towards the goal (``+1`` per step when moving straight at full speed) plus a
bonus when the goal is reached, minus a small action penalty. A hazard disc
(radius ``hazard_radius``, centre ``(0, hazard_offset)``) blocks the straight line
between start and goal: cost ``"hazard"`` is 1 for every step that ends inside it.
The small offset breaks the up/down symmetry so one detour side is shorter. With
``hazard_jitter`` = (jx, jy) > 0 each episode moves the disc by U(-jx, jx) x U(-jy, jy)
(the state's ``hazard``): only the LiDAR points and the critics' privileged inputs tell
where it is, so a policy must read its LiDAR to pick the detour side (the test of the
LiDAR pathway's learning). A
second cost ``"wall"`` is 1 for every step that ends with ``|y| > wall_y``, so a
detour around the hazard must stay reasonably tight. The greedy (reward-only)
policy walks straight through the hazard; the constrained optimum walks around.

Episodes end by termination (goal reached, or the point leaves the arena) or by
time-out after ``episode_length`` steps (``truncated = 1``).

Observations:
  * ``"proprio"``: f32 [H, 6] history (oldest first) of
    (goal - pos, velocity / max_step, previous action).
  * ``"lidar"``: f32 [N, 3] fake "points": ``num_points`` points on the hazard
    boundary, relative to the agent (z = 0), then ``num_pad_points`` padding rows;
    ``"lidar_mask"``: bool [N], True for boundary points within ``sense_range``
    (padding rows are always False). Absent when ``cfg.lidar`` is False.
  * ``"privileged"``: f32 [4] (hazard centre - pos, signed distance to the hazard
    edge, fraction of the episode elapsed).

Optional curriculum hooks (used by the learner when present):
``init_curriculum(num_envs)``, ``update_curriculum(cur, done, metrics)`` and
``apply_curriculum(params, cur)``; with ``cfg.curriculum`` True the hazard radius
grows from half to its full value as the success rate rises.
"""

from __future__ import annotations

from typing import Any, Mapping

import flax.struct
import jax
import jax.numpy as jnp
import ml_collections
import numpy as np


def default_config() -> ml_collections.ConfigDict:
    """Default toy env config (``kind`` is read by ``shc.train``)."""
    c = ml_collections.ConfigDict()
    c.kind = "toy"
    c.episode_length = 40
    c.history = 3
    c.max_step = 0.1
    c.hazard_radius = 0.4
    c.hazard_offset = 0.15  # y of the hazard centre (off-axis: one detour side is shorter)
    c.wall_y = 0.9
    c.goal_radius = 0.15
    c.goal_bonus = 2.0
    c.action_cost = 0.01
    c.start_noise = 0.2
    c.lidar = True
    c.num_points = 8
    c.num_pad_points = 4
    c.sense_range = 1.0
    c.hazard_jitter = (0.0, 0.0)  # per-episode (x, y) half-ranges of the disc's shift
    c.second_cost = True
    c.curriculum = False
    return c


@flax.struct.dataclass
class ToyParams:
    goal: jax.Array            # f32 [2]
    hazard_center: jax.Array   # f32 [2]
    hazard_radius: jax.Array   # f32 []


@flax.struct.dataclass
class ToyState:
    pos: jax.Array          # f32 [2]
    hazard: jax.Array       # f32 [2] this episode's hazard centre
    vel: jax.Array          # f32 [2]
    prev_action: jax.Array  # f32 [2]
    t: jax.Array            # i32 []
    history: jax.Array      # f32 [H, 6]
    obs: dict
    reward: jax.Array       # f32 []
    cost: jax.Array         # f32 [m]
    done: jax.Array         # f32 []
    truncated: jax.Array    # f32 []
    metrics: dict


class ToyEnv:
    """2D point mass with a hazard disc between start and goal (see module doc)."""

    def __init__(self, cfg: Mapping[str, Any] | None = None):
        base = default_config()
        cfg = cfg if cfg is not None else {}
        get = (lambda k: cfg.get(k, base[k])) if hasattr(cfg, "get") else (lambda k: base[k])
        self.episode_length = int(get("episode_length"))
        self.history = int(get("history"))
        self.max_step = float(get("max_step"))
        self.hazard_radius = float(get("hazard_radius"))
        self.hazard_offset = float(get("hazard_offset"))
        self.wall_y = float(get("wall_y"))
        self.goal_radius = float(get("goal_radius"))
        self.goal_bonus = float(get("goal_bonus"))
        self.action_cost = float(get("action_cost"))
        self.start_noise = float(get("start_noise"))
        self.lidar = bool(get("lidar"))
        self.num_points = int(get("num_points"))
        self.num_pad_points = int(get("num_pad_points"))
        self.sense_range = float(get("sense_range"))
        self.second_cost = bool(get("second_cost"))
        self.curriculum = bool(get("curriculum"))
        self.hazard_jitter = tuple(float(v) for v in get("hazard_jitter"))
        if len(self.hazard_jitter) != 2 or min(self.hazard_jitter) < 0:
            raise ValueError(f"toy hazard_jitter must be two half-ranges >= 0, got "
                             f"{self.hazard_jitter}")
        self.arena = (2.0, 1.5)
        self.cost_names = ("hazard", "wall") if self.second_cost else ("hazard",)
        self.action_size = 2
        spec = {"proprio": ((self.history, 6), jnp.float32)}
        if self.lidar:
            n = self.num_points + self.num_pad_points
            spec["lidar"] = ((n, 3), jnp.float32)
            spec["lidar_mask"] = ((n,), jnp.bool_)
        spec["privileged"] = ((4,), jnp.float32)
        self.observation_spec = spec
        if self.curriculum:
            # Bound methods only exist when the curriculum is on, so the learner's
            # ``hasattr`` check sees "no curriculum" otherwise.
            self.init_curriculum = self._init_curriculum
            self.update_curriculum = self._update_curriculum
            self.apply_curriculum = self._apply_curriculum

    # -- protocol -----------------------------------------------------------------
    def default_params(self) -> ToyParams:
        return ToyParams(goal=jnp.array([1.0, 0.0], jnp.float32),
                         hazard_center=jnp.array([0.0, self.hazard_offset], jnp.float32),
                         hazard_radius=jnp.asarray(self.hazard_radius, jnp.float32))

    def reset(self, params: ToyParams, key: jax.Array) -> ToyState:
        kx, ky = jax.random.split(key)
        kh = jax.random.fold_in(key, 1)  # apart: the start draws stay those of no jitter
        shift = jnp.asarray(self.hazard_jitter, jnp.float32) * jax.random.uniform(
            kh, (2,), minval=-1.0, maxval=1.0)
        hazard = params.hazard_center + shift
        pos = jnp.stack([-1.0 + 0.5 * self.start_noise * jax.random.uniform(kx, (), minval=-1, maxval=1),
                         self.start_noise * jax.random.uniform(ky, (), minval=-1, maxval=1)])
        zeros2 = jnp.zeros(2, jnp.float32)
        frame = self._frame(params, pos, zeros2, zeros2)
        history = jnp.tile(frame[None], (self.history, 1))
        t = jnp.zeros((), jnp.int32)
        m = len(self.cost_names)
        metrics = self._metrics(params, pos, jnp.zeros(()), jnp.zeros(()), jnp.zeros(()),
                                jnp.zeros(m))
        return ToyState(pos=pos, hazard=hazard, vel=zeros2, prev_action=zeros2, t=t,
                        history=history, obs=self._obs(params, hazard, pos, history, t),
                        reward=jnp.zeros(()), cost=jnp.zeros(m), done=jnp.zeros(()),
                        truncated=jnp.zeros(()), metrics=metrics)

    def step(self, params: ToyParams, state: ToyState, action: jax.Array) -> ToyState:
        a = jnp.clip(action.astype(jnp.float32), -1.0, 1.0)
        a = a / jnp.maximum(1.0, jnp.linalg.norm(a))
        vel = self.max_step * a
        pos = state.pos + vel
        d_old = jnp.linalg.norm(params.goal - state.pos)
        d_new = jnp.linalg.norm(params.goal - pos)
        progress = (d_old - d_new) / self.max_step
        success = (d_new < self.goal_radius).astype(jnp.float32)
        out = jnp.logical_or(jnp.abs(pos[0]) > self.arena[0],
                             jnp.abs(pos[1]) > self.arena[1]).astype(jnp.float32)
        t = state.t + 1
        terminated = jnp.maximum(success, out)
        timeout = (t >= self.episode_length).astype(jnp.float32)
        done = jnp.maximum(terminated, timeout)
        truncated = timeout * (1.0 - terminated)
        act_pen = self.action_cost * jnp.sum(a ** 2)
        reward = progress + self.goal_bonus * success - act_pen
        in_hazard = (jnp.linalg.norm(pos - state.hazard)
                     < params.hazard_radius).astype(jnp.float32)
        costs = [in_hazard]
        if self.second_cost:
            costs.append((jnp.abs(pos[1]) > self.wall_y).astype(jnp.float32))
        cost = jnp.stack(costs)
        frame = self._frame(params, pos, vel, a)
        history = jnp.concatenate([state.history[1:], frame[None]], axis=0)
        metrics = self._metrics(params, pos, progress, act_pen, success, cost)
        return ToyState(pos=pos, hazard=state.hazard, vel=vel, prev_action=a, t=t,
                        history=history, obs=self._obs(params, state.hazard, pos, history, t),
                        reward=reward, cost=cost,
                        done=done, truncated=truncated, metrics=metrics)

    # -- curriculum hooks (only bound when cfg.curriculum) ---------------------------
    def _init_curriculum(self, num_envs):
        return {"level": jnp.zeros((), jnp.float32)}

    def _update_curriculum(self, cur, done, metrics):
        """One shared level: +0.1 when over half of this unroll's episodes succeed."""
        n = jnp.sum(done)
        rate = jnp.where(n > 0, jnp.sum(metrics.get("success", jnp.zeros_like(done)) * done)
                         / jnp.maximum(n, 1.0), 0.0)
        level = jnp.clip(cur["level"] + jnp.where(rate > 0.5, 0.1, 0.0), 0.0, 1.0)
        return {"level": level}

    def _apply_curriculum(self, params: ToyParams, cur) -> ToyParams:
        return params.replace(hazard_radius=params.hazard_radius * (0.5 + 0.5 * cur["level"]))

    def mirror_spec(self):
        """The mirror ``y -> -y`` (:mod:`shc.envs.mirror`; the symmetry loss,
        ``agent.mirror_coef``): every x-y pair of the proprio frame and the action flips
        its y. The hazard's ``hazard_offset`` makes the toy world itself asymmetric (one
        detour is shorter), so there the loss is a bias, not a symmetry of the task."""
        from shc.envs import mirror
        sign = jnp.asarray([1.0, -1.0] * 3, jnp.float32)
        return mirror.MirrorSpec(proprio_perm=jnp.arange(6, dtype=jnp.int32),
                                 proprio_sign=sign,
                                 action_perm=jnp.arange(2, dtype=jnp.int32),
                                 action_sign=jnp.asarray([1.0, -1.0], jnp.float32))

    # -- helpers --------------------------------------------------------------------
    def _frame(self, params, pos, vel, action):
        return jnp.concatenate([params.goal - pos, vel / self.max_step, action]).astype(jnp.float32)

    def _obs(self, params, hazard, pos, history, t):
        obs = {"proprio": history}
        if self.lidar:
            ang = jnp.linspace(0.0, 2 * np.pi, self.num_points, endpoint=False)
            ring = hazard + params.hazard_radius * jnp.stack(
                [jnp.cos(ang), jnp.sin(ang)], axis=-1)
            rel = ring - pos
            valid = jnp.linalg.norm(rel, axis=-1) < self.sense_range
            rel = jnp.where(valid[:, None], rel, 0.0)
            pts = jnp.concatenate([rel, jnp.zeros((self.num_points, 1))], axis=-1)
            pad = jnp.zeros((self.num_pad_points, 3))
            obs["lidar"] = jnp.concatenate([pts, pad], axis=0).astype(jnp.float32)
            obs["lidar_mask"] = jnp.concatenate(
                [valid, jnp.zeros(self.num_pad_points, bool)])
        sd = jnp.linalg.norm(pos - hazard) - params.hazard_radius
        obs["privileged"] = jnp.concatenate(
            [hazard - pos, sd[None],
             (t / self.episode_length)[None]]).astype(jnp.float32)
        return obs

    def _metrics(self, params, pos, progress, act_pen, success, cost):
        m = {"reward/progress": progress, "reward/action": -act_pen, "success": success,
             "dist_goal": jnp.linalg.norm(params.goal - pos)}
        for i, name in enumerate(self.cost_names):
            m["cost/" + name] = cost[i]
        return {k: jnp.asarray(v, jnp.float32) for k, v in m.items()}
