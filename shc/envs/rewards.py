"""Named reward terms and the cost vector.

Each reward term is a pure function ``term(q, p) -> f32 []`` of the step
quantities ``q`` (a :class:`StepQuantities`) and the static reward settings
``p`` (a :class:`RewardSettings`). The environment scales each term by the config
key of the same name (``env.reward_scales.<name>``), multiplies the sum by the
control period (``ctrl_dt``; legged_gym / Playground convention, so the paper's
weights keep their meaning) and logs each *unscaled* term as ``reward/<name>``.

Terms from the paper's table (weights in ``default_scales``):

* task: ``tracking_lin_vel`` 2.0, ``tracking_ang_vel`` 0.5
* auxiliary: ``lin_vel_z`` -3e-4, ``link_collision`` -0.02, ``torques`` -1e-6,
  ``dof_vel`` -1e-6, ``dof_acc`` -2.5e-7, ``action_rate`` -5e-3,
  ``action_smoothness`` -1e-5
* comfort: ``proxemic_comfort`` 1.5, ``approach_velocity`` -1.0,
  ``approach_acceleration`` -1.0, ``tangential_avoidance`` 1.0

The paper writes the approach terms as ``-max(0, -v.eta)`` *and* gives them
weight -1.0, a double negative that would reward approaching. The text says they
are penalties, so here the terms are the non-negative ``max(0, -v.eta)`` with
weight -1.0.

Additions (not in the paper's table; what walking needs, after MuJoCo
Playground's G1 joystick task and the authors' own G1 config): ``orientation``,
``ang_vel_xy``, ``base_height``, ``feet_air_time``, ``feet_slip``, ``pose``,
``dof_pos_limits``, ``stand_still``, ``termination``. Baseline shaping terms
(``ppo_shaping`` only): ``proximity``, ``shaped_joint_limit``,
``shaped_self_collision``.

Navigation additions, weight 0 unless a config gives one (``env.reward_scales.<name>``):
``goal_progress`` (m/s, the base's horizontal velocity towards the goal of a
goal-directed episode, a dense progress term) and ``goal_reached`` (1 on the step that
reaches the goal, after the clip). The paper's rewards track the goal rule's velocity
command only: a robot facing a blocked line gets less ``tracking_lin_vel`` while it walks
round the obstacle than while it stands, and with ``gamma`` = 0.99 at 50 Hz (a ~2 s
horizon) the later gain past the obstacle is discounted away; the ``p3o_cbf`` chunks 5-7
(training/README.md) learned to stop ~1.5 m short of the obstacles.

Also an addition: with ``only_positive`` (default on; legged_gym's
``only_positive_rewards``, Playground's ``clip(sum * dt, 0)``) the sum of the terms
is clipped at 0 before ``termination`` and the shaping terms are added
(``UNCLIPPED``). Without it the G1 learned to fall: every step alive cost more than
the fall penalty (H100 run of 28M env steps: per-step reward -0.09 at the start,
all episodes ending in falls after 0.4-0.9 s, the trained policy falling sooner than
zero actions do).

The approach and tangential-avoidance terms act within ``comfort_range`` of the
nearest obstacle (an addition: the paper does not say how far they reach; ungated, the
approach penalty would fight velocity tracking towards any obstacle in the arena).
Proxemic comfort is not gated: the paper's Gaussian around ``d_social`` falls off by
itself (it is 0 only when no person is in the scene).

Costs (a vector; names in ``COST_NAMES``):

* ``cbf``: the LDCBF cost ``max(0, -G_D)``. Model: the robot base is a single
  integrator relative to the nearest obstacle's closest point,
  ``p_{k+1} - o_{k+1} = (p_k - o_k) + dt * u_k`` (``A_L = I``, ``B_L = dt I``)
  where ``u_k`` is the base velocity relative to the obstacle that results from
  action ``a_k`` (measured after the step). With ``h_D = eta^T (p - o) - D_min``
  (= ``D_obs - D_min``) and the hyperplane held fixed over one step, the DCBF
  condition ``h(s_{k+1}) >= (1 - gamma_CBF) h(s_k)`` is
  ``G_D = gamma_CBF h_D + dt eta^T u_k >= 0``. The cost is reported per second,
  ``max(0, -G_D) / dt`` (m/s), so its scale does not depend on the control rate.
  Defaults: ``D_min = d_safe = 0.8 m``, ``gamma_CBF = 0.05`` (per 20 ms step: a
  robot at 1.2 m may approach at up to 1 m/s).
* ``distance``: ``1[D_obs < d_safe]``, ``d_safe = 0.8 m``.
* ``joint_limit``: number of actuated joints outside their model range.
* ``self_collision``: ``1[any self-collision pair of the Menagerie scene
  overlaps]`` (capsule cores against capsule cores, see :mod:`shc.envs.geometry`).
* ``failure`` (an addition, not in the paper): ``1`` on the step whose fall or
  collision ends the episode. Every cost stops at a termination, so without it ending
  the episode is the cheapest way out of the costs ahead. The second ``p3o_cbf`` chunk
  (2026-12-22, training/README.md) traded collisions for falls: of its goal episodes'
  ends, falls rose from 2 % to 20 % over 80 train steps and to 57 % five steps later,
  while collisions went 98 % → 49 % → 26 % and goals 0 → 30 % → 16 %. The termination
  reward does not hold that off: P3O weighs each cost's normalized advantages against
  the reward's, and the reward's loss at a fall is small beside the costs it ends.
"""

from __future__ import annotations

import dataclasses
from typing import Callable

import jax
import jax.numpy as jnp
from flax import struct

COST_NAMES = ("cbf", "distance", "joint_limit", "self_collision", "failure")


@struct.dataclass
class StepQuantities:
    """What the reward and cost terms read, for one env and one control step."""

    base_lin_vel: jax.Array  # [3] body frame
    base_ang_vel: jax.Array  # [3] body frame
    base_vel_world: jax.Array  # [3]
    base_acc_world: jax.Array  # [3] finite difference over the control step
    gravity: jax.Array  # [3] body frame
    base_height: jax.Array  # []
    command: jax.Array  # [3]
    qpos: jax.Array  # [nu] actuated joint positions
    qvel: jax.Array  # [nu]
    qacc: jax.Array  # [nu] finite difference over the control step
    default_qpos: jax.Array  # [nu]
    joint_lower: jax.Array  # [nu]
    joint_upper: jax.Array  # [nu]
    torques: jax.Array  # [nu]
    action: jax.Array  # [nu]
    last_action: jax.Array  # [nu]
    last_last_action: jax.Array  # [nu]
    link_force_xy: jax.Array  # [L, 2] robot-link contact forces with obstacles
    foot_contact: jax.Array  # [2] bool
    foot_first_contact: jax.Array  # [2] bool
    feet_air_time: jax.Array  # [2] seconds in the air before this touchdown
    foot_vel_xy: jax.Array  # [2, 2]
    d_obs: jax.Array  # [] D_obs to the nearest obstacle
    eta: jax.Array  # [3] outward normal of the nearest obstacle
    rel_vel: jax.Array  # [3] base velocity relative to the nearest obstacle
    d_human: jax.Array  # [] D_obs to the nearest person (FAR if none)
    self_collision: jax.Array  # [] bool
    terminated: jax.Array  # [] bool
    # [2] world-frame unit vector from the base to the goal (0 in joystick episodes)
    goal_dir: jax.Array
    reached: jax.Array  # [] bool: the goal is reached on this step


def standing_quantities(nu: int = 29, links: int = 27, **kw) -> StepQuantities:
    """:class:`StepQuantities` of a robot standing still (``nu`` joints at 0 in a range of
    +-1, feet down, no command, no obstacle or person within reach, not at a goal);
    ``kw`` replaces fields. For tests and kinematic checks (``bench.reward_design``)."""
    from shc.envs import geometry

    z3, znu = jnp.zeros(3), jnp.zeros(nu)
    base = dict(base_lin_vel=z3, base_ang_vel=z3, base_vel_world=z3, base_acc_world=z3,
                gravity=jnp.array([0.0, 0.0, -1.0]), base_height=jnp.asarray(0.75),
                command=z3, qpos=znu, qvel=znu, qacc=znu, default_qpos=znu,
                joint_lower=-jnp.ones(nu), joint_upper=jnp.ones(nu), torques=znu,
                action=znu, last_action=znu, last_last_action=znu,
                link_force_xy=jnp.zeros((links, 2)), foot_contact=jnp.ones(2, bool),
                foot_first_contact=jnp.zeros(2, bool), feet_air_time=jnp.zeros(2),
                foot_vel_xy=jnp.zeros((2, 2)), d_obs=jnp.asarray(geometry.FAR),
                eta=jnp.array([1.0, 0.0, 0.0]), rel_vel=z3,
                d_human=jnp.asarray(geometry.FAR), self_collision=jnp.asarray(False),
                terminated=jnp.asarray(False), goal_dir=jnp.zeros(2),
                reached=jnp.asarray(False))
    base.update(kw)
    return StepQuantities(**base)


@dataclasses.dataclass(frozen=True)
class RewardSettings:
    """Static constants of the terms (from ``env.reward`` in the config)."""

    alpha_v: float = 4.0
    alpha_w: float = 4.0
    alpha_p: float = 2.0
    d_social: float = 1.2
    d_safe: float = 0.8
    comfort_range: float = 1.5
    # True: proxemic_comfort's Gaussian only on the near side of d_social (1 beyond it while
    # a person is in the scene), so the term no longer pays the robot to go to people and
    # stay at d_social from them (an option of ours; False = the paper's two-sided term)
    proxemic_closer_only: bool = False
    # m/s: tangential_avoidance's head-on part is v_hat . (-eta) scaled by
    # min(1, |v| / tangential_v0), so a robot standing still does not flip between 1 and
    # 0 with millimetre-per-second jitter (an addition: v_hat is undefined at v = 0;
    # 0 = the bare unit vector)
    tangential_v0: float = 0.1
    base_height_target: float = 0.75
    air_time_target: float = 0.3
    cbf_gamma: float = 0.05
    cbf_d_min: float = 0.8
    ctrl_dt: float = 0.02
    pose_weights: tuple = ()  # per actuated joint, for ``pose``
    soft_limit: float = 0.95  # fraction of the joint range for ``dof_pos_limits``
    only_positive: bool = True  # clip the sum of the terms (but UNCLIPPED) at 0


def _moving_cmd(q):
    return jnp.linalg.norm(q.command) > 0.1


# --- task -----------------------------------------------------------------------------
def tracking_lin_vel(q, p):
    return jnp.exp(-p.alpha_v * jnp.sum((q.base_lin_vel[:2] - q.command[:2]) ** 2))


def tracking_ang_vel(q, p):
    return jnp.exp(-p.alpha_w * (q.base_ang_vel[2] - q.command[2]) ** 2)


# --- auxiliary (paper) ----------------------------------------------------------------
def lin_vel_z(q, p):
    return q.base_vel_world[2] ** 2


def link_collision(q, p):
    return jnp.sum(q.link_force_xy ** 2)


def torques(q, p):
    return jnp.sum(q.torques ** 2)


def dof_vel(q, p):
    return jnp.sum(q.qvel ** 2)


def dof_acc(q, p):
    return jnp.sum(q.qacc ** 2)


def action_rate(q, p):
    return jnp.sum((q.last_action - q.action) ** 2)


def action_smoothness(q, p):
    return jnp.sum((q.last_last_action - 2 * q.last_action + q.action) ** 2)


# --- comfort (paper) ------------------------------------------------------------------
def _near(q, p):
    return q.d_obs < p.comfort_range


def proxemic_comfort(q, p):
    d = jnp.minimum(q.d_human, p.d_social) if p.proxemic_closer_only else q.d_human
    return jnp.where(q.d_human < 1e2, jnp.exp(-p.alpha_p * (d - p.d_social) ** 2), 0.0)


def approach_velocity(q, p):
    return jnp.where(_near(q, p), jnp.maximum(0.0, -jnp.dot(q.base_vel_world, q.eta)), 0.0)


def approach_acceleration(q, p):
    return jnp.where(_near(q, p), jnp.maximum(0.0, -jnp.dot(q.base_acc_world, q.eta)), 0.0)


def tangential_avoidance(q, p):
    v = q.base_vel_world
    # v_hat, shrunk below tangential_v0: v / max(|v|, v0) = v_hat * min(1, |v| / v0)
    v_hat = v / jnp.maximum(jnp.linalg.norm(v), max(p.tangential_v0, 1e-6))
    # d_obs_hat points from the obstacle to the robot (= eta), so -d_hat points at it.
    head_on = jnp.maximum(0.0, jnp.dot(v_hat, -q.eta))
    return jnp.where(_near(q, p), 1.0 - head_on, 1.0)


# --- additions for walking ------------------------------------------------------------
def orientation(q, p):
    return jnp.sum(q.gravity[:2] ** 2)


def ang_vel_xy(q, p):
    return jnp.sum(q.base_ang_vel[:2] ** 2)


def base_height(q, p):
    return (q.base_height - p.base_height_target) ** 2


def feet_air_time(q, p):
    r = jnp.sum((q.feet_air_time - p.air_time_target) * q.foot_first_contact)
    return jnp.where(_moving_cmd(q), r, 0.0)


def feet_slip(q, p):
    return jnp.sum(q.foot_contact * jnp.sum(q.foot_vel_xy ** 2, -1))


def pose(q, p):
    w = jnp.asarray(p.pose_weights) if p.pose_weights else 1.0
    return jnp.sum(w * (q.qpos - q.default_qpos) ** 2)


def dof_pos_limits(q, p):
    mid, half = (q.joint_upper + q.joint_lower) / 2, (q.joint_upper - q.joint_lower) / 2
    lo, hi = mid - p.soft_limit * half, mid + p.soft_limit * half
    return jnp.sum(jnp.maximum(lo - q.qpos, 0.0) + jnp.maximum(q.qpos - hi, 0.0))


def stand_still(q, p):
    return jnp.where(_moving_cmd(q), 0.0, jnp.sum(jnp.abs(q.qpos - q.default_qpos)))


def termination(q, p):
    return q.terminated.astype(jnp.float32)


# --- navigation additions (default weight 0) ----------------------------------------
def goal_progress(q, p):
    """m/s: the base's horizontal velocity towards the goal (0 in joystick episodes)."""
    return jnp.dot(q.base_vel_world[:2], q.goal_dir)


def goal_reached(q, p):
    return q.reached.astype(jnp.float32)


# --- baseline shaping (ppo_shaping) ---------------------------------------------------
def proximity(q, p):
    return (q.d_obs < p.d_safe).astype(jnp.float32)


def shaped_joint_limit(q, p):
    return cost_joint_limit(q, p)


def shaped_self_collision(q, p):
    return cost_self_collision(q, p)


TASK = ("tracking_lin_vel", "tracking_ang_vel")
AUXILIARY = ("lin_vel_z", "link_collision", "torques", "dof_vel", "dof_acc", "action_rate",
             "action_smoothness")
COMFORT = ("proxemic_comfort", "approach_velocity", "approach_acceleration",
           "tangential_avoidance")
GAIT = ("orientation", "ang_vel_xy", "base_height", "feet_air_time", "feet_slip", "pose",
        "dof_pos_limits", "stand_still", "termination")
NAVIGATION = ("goal_progress", "goal_reached")
SHAPING = ("proximity", "shaped_joint_limit", "shaped_self_collision")
ALL_TERMS = TASK + AUXILIARY + COMFORT + GAIT + NAVIGATION + SHAPING
# Added after the ``only_positive`` clip, so they stay penalties (legged_gym adds the
# termination term after its clip; the shaping baseline's safety penalties must not
# vanish under it either) and the goal bonus is not eaten by a negative sum. (With
# ``agent.timeout_bootstrap = "drop"`` the reaching step, a truncation, has weight 0 in
# the losses, so ``goal_reached`` then teaches nothing.)
UNCLIPPED = ("termination", "goal_reached") + SHAPING


def default_scales() -> dict[str, float]:
    """Paper weights for its terms; our weights for the additions."""
    return dict(
        tracking_lin_vel=2.0, tracking_ang_vel=0.5,
        lin_vel_z=-3e-4, link_collision=-0.02, torques=-1e-6, dof_vel=-1e-6,
        dof_acc=-2.5e-7, action_rate=-5e-3, action_smoothness=-1e-5,
        proxemic_comfort=1.5, approach_velocity=-1.0, approach_acceleration=-1.0,
        tangential_avoidance=1.0,
        orientation=-2.0, ang_vel_xy=-0.05, base_height=-10.0, feet_air_time=1.0,
        feet_slip=-0.25, pose=-0.5, dof_pos_limits=-1.0, stand_still=-0.5,
        termination=-20.0,
        goal_progress=0.0, goal_reached=0.0,
        proximity=-10.0, shaped_joint_limit=-1.0, shaped_self_collision=-10.0,
    )


# --- costs ----------------------------------------------------------------------------
def cbf_condition(q, p):
    """G_D in m/s: ``gamma_CBF h_D / dt + eta^T u`` (>= 0 is safe)."""
    h = q.d_obs - p.cbf_d_min
    return p.cbf_gamma * h / p.ctrl_dt + jnp.dot(q.eta, q.rel_vel)


def cost_cbf(q, p):
    return jnp.where(q.d_obs < 1e2, jnp.maximum(0.0, -cbf_condition(q, p)), 0.0)


def cost_distance(q, p):
    return (q.d_obs < p.d_safe).astype(jnp.float32)


def cost_joint_limit(q, p):
    return jnp.sum((q.qpos > q.joint_upper) | (q.qpos < q.joint_lower)).astype(jnp.float32)


def cost_self_collision(q, p):
    return q.self_collision.astype(jnp.float32)


def cost_failure(q, p):
    """The episode ends here by a fall or collision (the env zeroes every cost of a
    non-finite step, the third kind of termination)."""
    return q.terminated.astype(jnp.float32)


COSTS: dict[str, Callable] = dict(cbf=cost_cbf, distance=cost_distance,
                                  joint_limit=cost_joint_limit,
                                  self_collision=cost_self_collision,
                                  failure=cost_failure)
TERMS: dict[str, Callable] = {n: globals()[n] for n in ALL_TERMS}


def compute(q: StepQuantities, p: RewardSettings, scales: dict[str, float],
            cost_names: tuple[str, ...]):
    """All enabled terms.

    Args:
      q: quantities of one step; p: settings; scales: {term name: weight}, only the
        terms listed are computed (weight 0 terms are skipped);
      cost_names: the costs to return, in order.
    Returns:
      reward: f32 [] ``ctrl_dt * (sum(scale * term) + sum over UNCLIPPED)``, the first
        sum clipped at 0 when ``p.only_positive``,
      cost: f32 [len(cost_names)],
      terms: {name: unscaled term value}.
    """
    terms = {n: TERMS[n](q, p) for n, w in scales.items() if w != 0.0}
    body = sum((scales[n] * v for n, v in terms.items() if n not in UNCLIPPED),
               jnp.zeros((), jnp.float32))
    if p.only_positive:
        body = jnp.maximum(body, 0.0)
    after = sum((scales[n] * v for n, v in terms.items() if n in UNCLIPPED),
                jnp.zeros((), jnp.float32))
    reward = p.ctrl_dt * (body + after)
    cost = jnp.stack([COSTS[n](q, p) for n in cost_names]) if cost_names else jnp.zeros((0,))
    return jnp.asarray(reward, jnp.float32), cost.astype(jnp.float32), terms
