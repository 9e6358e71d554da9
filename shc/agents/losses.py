"""Pure loss functions: GAE, PPO clip, normalized P3O, PPO-Lagrangian, value losses, the
symmetry (mirror) loss.

Conventions
-----------
* Arrays are time-major: ``[T, *batch]`` (``[T, *batch, m]`` for the ``m`` costs).
* ``weights`` are 0/1 sample weights (same shape as the per-sample quantity,
  without the cost axis); weighted means divide by ``max(sum(weights), 1)``.
* Objectives named ``*_objective`` / ``*_surrogate`` are to be *maximized*
  (as written in the papers); the ``*_loss`` functions return the quantity the
  optimizer *minimizes* (``loss = -L``).

Normalized P3O (paper, "Training with P3O")::

    L(θ') = L_R^{CLIP,N} - Σ_j κ_j max{0, L_Cj^{CLIP,N} + ((1-γ)(J_Cj - d_j) + μ_Cj) / σ_Cj}

with ``L_R^{CLIP,N} = E[min(r Â_R, clip(r) Â_R)]`` and the *pessimistic* cost
surrogate ``L_C^{CLIP,N} = E[max(r Â_C, clip(r) Â_C)]`` (``r`` the probability
ratio, ``Â`` the advantages normalized by the batch mean/std ``μ``, ``σ``).
The ``max{0, .}`` is applied to the batch means (one scalar per cost).

Estimate of ``J_Cj``: :func:`constraint_violation` uses ``(1-γ_c) J_Cj ≈`` the
mean per-step cost of the batch (the discounted-visitation average of the cost
approximated by the on-policy sample average), so the violation term is
``mean_step_cost_j - (1-γ_c) d_j``. ``d_j`` keeps the paper's units
(discounted cumulative cost); ``(1-γ_c) d_j`` is the per-step budget.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp


def wmean(x: jax.Array, weights: jax.Array | None = None, axis=None) -> jax.Array:
    """Weighted mean of ``x`` (weights broadcast against x's leading dims)."""
    if weights is None:
        return jnp.mean(x, axis=axis)
    w = weights.reshape(weights.shape + (1,) * (x.ndim - weights.ndim)).astype(x.dtype)
    w = jnp.broadcast_to(w, x.shape)
    return jnp.sum(x * w, axis=axis) / jnp.maximum(jnp.sum(w, axis=axis), 1.0)


def _expand_like(flag: jax.Array, x: jax.Array) -> jax.Array:
    flag = jnp.asarray(flag, x.dtype)
    return flag.reshape(flag.shape + (1,) * (x.ndim - flag.ndim))


def gae(rewards: jax.Array, values: jax.Array, next_values: jax.Array, done: jax.Array,
        truncated: jax.Array, gamma: float, lam: float, drop_truncated: bool = False):
    """Generalized advantage estimation with termination / time-out handling.

    Args:
      rewards: f32 [T, *b] (or [T, *b, m] for costs): reward (cost) of step t.
      values: f32 like rewards: V(s_t).
      next_values: f32 like rewards: value of the observation that follows step t
        *in the same episode* -- V(s_{t+1}) when the episode goes on, the value of
        the final observation when step t ended the episode (only used when it
        ended by time-out). With ``agent.timeout_bootstrap="final_value"`` the
        learner passes the critic's value of the step's final observation; with
        ``"drop"`` V(s_{t+1}), after an episode end the next episode's first value,
        unused (the time-out step's delta is 0).
      done: [T, *b] 0/1: the episode ended at step t (termination or time-out).
      truncated: [T, *b] 0/1: it ended by time-out only (so ``done`` is also 1).
      gamma, lam: discount and GAE lambda.
      drop_truncated: Brax-style alternative for when no final-observation value is
        available: the time-out transition gets ``delta = 0`` (its reward is not
        learned from, its advantage is 0 and its target is its own value; the
        learner also gives it zero loss weight) while the steps before it still
        bootstrap from the value of the last observation they saw.
    Returns:
      (advantages, returns), both like ``rewards``; ``returns = advantages + values``
      (the value targets).

    ``delta_t = r_t + γ (1 - terminated_t) next_values_t - values_t`` with
    ``terminated = done * (1 - truncated)`` (bootstrap through time-outs, not
    through terminations), and ``A_t = delta_t + γ λ (1 - done_t) A_{t+1}``
    (no accumulation across episode boundaries), ``A_T = 0``.
    """
    done = _expand_like(done, rewards)
    truncated = _expand_like(truncated, rewards)
    terminated = done * (1.0 - truncated)
    deltas = rewards + gamma * (1.0 - terminated) * next_values - values
    if drop_truncated:
        deltas = deltas * (1.0 - truncated)
    cont = gamma * lam * (1.0 - done)

    def body(acc, xs):
        delta, c = xs
        acc = delta + c * acc
        return acc, acc

    _, adv = jax.lax.scan(body, jnp.zeros_like(rewards[0]), (deltas, cont), reverse=True)
    return adv, adv + values


def _moments(x: jax.Array, weights: jax.Array | None, cost_axis: bool):
    """Weighted mean and variance over the batch axes of x [*n] (or [*n, m] with
    ``cost_axis``: per cost); weights [*n] or None."""
    if weights is None:
        weights = jnp.ones(x.shape[: x.ndim - int(cost_axis)], x.dtype)
    axes = tuple(range(weights.ndim))
    mu = wmean(x, weights, axis=axes)
    return mu, wmean((x - mu) ** 2, weights, axis=axes)


def normalize_advantages(adv: jax.Array, weights: jax.Array | None = None,
                         cost_axis: bool = False, eps: float = 1e-8, std_min: float = 0.0):
    """(adv - μ) / (σ + eps) over the batch (per cost when ``cost_axis``).

    Args:
      adv: f32 [*n] or, with ``cost_axis``, [*n, m]; weights: [*n] or None.
      std_min: floor on σ (``σ = max(std, std_min)``). With a floor, a batch whose
        advantages are nearly constant (e.g. a cost that no longer occurs, leaving only
        critic noise) is not blown up to unit variance.
    Returns: (normalized adv, μ, σ) with μ, σ f32 [] or [m] (σ floored, without eps).
    """
    mu, var = _moments(adv, weights, cost_axis)
    sigma = jnp.sqrt(var)
    if std_min and std_min > 0:
        sigma = jnp.maximum(sigma, std_min)
    return (adv - mu) / (sigma + eps), mu, sigma


def explained_variance(pred: jax.Array, target: jax.Array, weights: jax.Array | None = None,
                       cost_axis: bool = False) -> jax.Array:
    """``1 - Var(target - pred) / Var(target)`` over the batch (per cost when
    ``cost_axis``): 1 for a critic that predicts its returns, 0 for one that predicts
    their mean, negative for worse. A target without variance gives 0.

    Shapes: pred, target [*n] or, with ``cost_axis``, [*n, m]; weights [*n] or None.
    Returns f32 [] or [m].
    """
    v_t = _moments(target, weights, cost_axis)[1]
    v_res = _moments(target - pred, weights, cost_axis)[1]
    return jnp.where(v_t > 1e-12, 1.0 - v_res / jnp.maximum(v_t, 1e-12), 0.0)


def mask_absent_costs(costs: jax.Array, adv_c: jax.Array, mu_c: jax.Array):
    """Zero the normalized advantages (and their mean) of costs that never occur.

    A cost that is 0 at every step of the batch (e.g. obstacle costs in an
    obstacle-free episode) has a true advantage of 0; its GAE advantages are only the
    cost critic's errors, and normalizing them by their own tiny σ turns that noise into
    unit-variance advantages that the P3O penalty (whose ``max{0, ·}`` the noisy
    ``μ/σ`` switches on and off) or the Lagrangian mix then feed to the policy.

    Args:
      costs: f32 [*n, m] per-step costs of the batch; adv_c: f32 [*n, m] normalized
        cost advantages; mu_c: f32 [m] their un-normalized batch mean.
    Returns: (adv_c, mu_c) with cost j's entries 0 wherever ``costs[..., j]`` is all 0.
    """
    present = jnp.any(costs != 0, axis=tuple(range(costs.ndim - 1)))   # [m]
    return jnp.where(present, adv_c, 0.0), jnp.where(present, mu_c, 0.0)


def constraint_violation(costs: jax.Array, cost_limits: jax.Array, gamma_c,
                         weights: jax.Array | None = None) -> jax.Array:
    """``(1-γ_c)(J_C - d)`` per cost, with ``(1-γ_c) J_C`` ≈ batch mean per-step cost.

    Args:
      costs: f32 [*n, m] per-step costs; cost_limits: f32 [m] thresholds d_j (units of
        discounted cumulative cost); gamma_c: f32 [] or [m]; weights: [*n] or None.
    Returns: f32 [m].
    """
    axes = tuple(range(costs.ndim - 1))
    mean_cost = wmean(costs, weights, axis=axes)
    return mean_cost - (1.0 - jnp.asarray(gamma_c)) * cost_limits


def ppo_clip_objective(ratio: jax.Array, adv: jax.Array, clip_eps: float,
                       weights: jax.Array | None = None) -> jax.Array:
    """``E[min(r A, clip(r, 1-ε, 1+ε) A)]`` (to maximize); ratio, adv f32 [*n] -> []."""
    return wmean(jnp.minimum(ratio * adv, jnp.clip(ratio, 1 - clip_eps, 1 + clip_eps) * adv),
                 weights)


def cost_clip_surrogate(ratio: jax.Array, adv_c: jax.Array, clip_eps: float,
                        weights: jax.Array | None = None) -> jax.Array:
    """Pessimistic clipped cost surrogate ``E[max(r A_C, clip(r) A_C)]`` per cost.

    Args: ratio f32 [*n]; adv_c f32 [*n, m] (normalized); weights [*n] or None.
    Returns: f32 [m].
    """
    r = ratio[..., None]
    s = jnp.maximum(r * adv_c, jnp.clip(r, 1 - clip_eps, 1 + clip_eps) * adv_c)
    return wmean(s, weights, axis=tuple(range(ratio.ndim)))


def p3o_penalty(cost_surrogate: jax.Array, violation: jax.Array, mu_c: jax.Array,
                sigma_c: jax.Array, kappa: jax.Array, eps: float = 1e-8):
    """``κ_j max{0, L_Cj^{CLIP,N} + ((1-γ)(J_Cj - d_j) + μ_Cj)/σ_Cj}``, each f32 [m].

    Returns: (penalty f32 [m], violation term L^{VIOL,N} f32 [m]).
    Where the violation term is negative the penalty is 0 and so is its gradient.
    """
    viol = cost_surrogate + (violation + mu_c) / (sigma_c + eps)
    return kappa * jax.nn.relu(viol), viol


def ppo_policy_loss(log_prob: jax.Array, old_log_prob: jax.Array, adv: jax.Array,
                    clip_eps: float, weights: jax.Array | None = None):
    """Clipped PPO loss ``-L^{CLIP}``; all inputs f32 [*n]. Returns (loss [], aux dict)."""
    ratio = jnp.exp(log_prob - old_log_prob)
    obj = ppo_clip_objective(ratio, adv, clip_eps, weights)
    return -obj, {"ratio": ratio, "objective": obj}


def p3o_policy_loss(log_prob: jax.Array, old_log_prob: jax.Array, adv_r: jax.Array,
                    adv_c: jax.Array, violation: jax.Array, mu_c: jax.Array,
                    sigma_c: jax.Array, kappa: jax.Array, clip_eps: float,
                    weights: jax.Array | None = None, eps: float = 1e-8):
    """Normalized P3O loss ``-L^{P3O}`` (see module doc).

    Args:
      log_prob, old_log_prob: f32 [*n] log-probs of the taken actions (new / rollout).
      adv_r: f32 [*n] normalized reward advantages.
      adv_c: f32 [*n, m] normalized cost advantages.
      violation: f32 [m] ``(1-γ_c)(J_C - d)`` (see :func:`constraint_violation`).
      mu_c, sigma_c: f32 [m] batch mean / std of the *un-normalized* cost advantages.
      kappa: f32 [m] penalty weights.
    Returns: (loss f32 [], aux dict with "penalty" [m], "viol" [m], "reward_objective" []).
    With all κ = 0 this equals :func:`ppo_policy_loss` (value and gradient).
    """
    ratio = jnp.exp(log_prob - old_log_prob)
    obj_r = ppo_clip_objective(ratio, adv_r, clip_eps, weights)
    surr_c = cost_clip_surrogate(ratio, adv_c, clip_eps, weights)
    penalty, viol = p3o_penalty(surr_c, violation, mu_c, sigma_c, kappa, eps)
    loss = -(obj_r - jnp.sum(penalty))
    return loss, {"ratio": ratio, "objective": obj_r, "penalty": penalty, "viol": viol,
                  "cost_surrogate": surr_c}


def lagrangian_advantage(adv_r: jax.Array, adv_c: jax.Array, lagrange: jax.Array) -> jax.Array:
    """``(A_R - Σ_j λ_j A_Cj) / (1 + Σ_j λ_j)``; adv_r [*n], adv_c [*n, m], λ [m] -> [*n]."""
    lam = jax.nn.relu(lagrange)
    return (adv_r - jnp.sum(adv_c * lam, axis=-1)) / (1.0 + jnp.sum(lam))


def lagrange_update(lagrange: jax.Array, violation: jax.Array, lr: float,
                    max_value: float | None = None) -> jax.Array:
    """Projected gradient ascent on the dual: ``λ ← max(0, λ + lr (1-γ)(J_C - d))``."""
    lam = jnp.maximum(lagrange + lr * violation, 0.0)
    if max_value is not None:
        lam = jnp.minimum(lam, max_value)
    return lam


def value_loss(values: jax.Array, old_values: jax.Array, returns: jax.Array,
               clip: float = 0.0, weights: jax.Array | None = None,
               cost_axis: bool = False) -> jax.Array:
    """``0.5 E[(V - R)^2]``, optionally PPO-clipped around the rollout values.

    Shapes: [*n], or with ``cost_axis`` [*n, m] (mean over samples, summed over the
    m costs); weights [*n] or None. ``clip <= 0`` disables clipping.
    """
    if weights is None:
        weights = jnp.ones(values.shape[: values.ndim - int(cost_axis)], values.dtype)
    err = (values - returns) ** 2
    if clip and clip > 0:
        v_clip = old_values + jnp.clip(values - old_values, -clip, clip)
        err = jnp.maximum(err, (v_clip - returns) ** 2)
    axes = tuple(range(weights.ndim))
    return 0.5 * jnp.sum(wmean(err, weights, axis=axes))


def approx_kl(log_prob: jax.Array, old_log_prob: jax.Array, weights=None) -> jax.Array:
    """``E[(r - 1) - log r]`` (non-negative, low-variance KL(old||new) estimate)."""
    log_ratio = log_prob - old_log_prob
    return wmean(jnp.expm1(log_ratio) - log_ratio, weights)


def clip_fraction(ratio: jax.Array, clip_eps: float, weights=None) -> jax.Array:
    return wmean((jnp.abs(ratio - 1.0) > clip_eps).astype(jnp.float32), weights)


def mirror_loss(mean: jax.Array, mean_mirrored: jax.Array, action_perm: jax.Array,
                action_sign: jax.Array, weights=None) -> jax.Array:
    """Symmetry loss (Yu, Turk and Liu, "Learning symmetric and low-energy locomotion",
    2018): the action mean of the mirrored observations against the mirrored action mean.

    Args:
      mean: f32 [T, B, A], the policy's action mean for the observations.
      mean_mirrored: f32 [T, B, A], its action mean for the mirrored observations
        (:func:`shc.envs.mirror.mirror_obs`, with the GRU carried along the mirrored
        sequence).
      action_perm, action_sign: i32 [A], f32 [A], the mirror on actions
        (``mirrored[i] = sign[i] * a[perm[i]]``).
      weights: [T, B] sample weights.
    Returns:
      scalar: the weighted mean over samples of ``0.5 * |mean_mirrored - M(mean)|^2`` (summed
      over the action dims). Zero for a mirror-symmetric policy.
    """
    target = jnp.take(mean, action_perm, axis=-1) * action_sign
    per = 0.5 * jnp.sum(jnp.square(mean_mirrored - target), axis=-1)
    return wmean(per, weights)
