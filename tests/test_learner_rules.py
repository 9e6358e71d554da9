"""Rules of the learner checked against independent references (CPU, toy CMDP).

Each test rebuilds what the learner computes from its inputs with numpy (or a formula
written out by hand), so a change to the rule itself fails it:

* ``losses.approx_kl`` is the k3 estimator ``E[(r - 1) - log r]`` of KL(old || new);
* the KL-adaptive learning rate (``agent.lr_schedule = "adaptive"``): ``lr / 1.5`` when
  the minibatch KL exceeds ``2 desired_kl``, ``lr * 1.5`` below ``desired_kl / 2``,
  clipped to ``[lr_min, lr_max]``;
* PPO-Lagrangian: the policy loss uses ``(A_R - Σ λ_j A_Cj) / (1 + Σ λ_j)`` and the
  multipliers move by ``clip(λ + lagrange_lr * violation, 0, lagrange_max)``;
* ``agent.timeout_bootstrap = "drop"``: time-out rows get loss weight 0;
* ``shc.envs.curriculum.update``: success-rate EMA and the per-outcome level steps.

The learners run with one epoch of one minibatch (the whole batch), so the logged
per-step metrics are those of that one minibatch. ``train_step.update`` is called with
a state whose actor differs from the one that collected the rollout (``log_std``
shifted), which sets the minibatch's KL to a known size. The learners are compiled
once per module.
"""

import copy

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from configs import g1 as g1_configs
from shc.agents import learner as learner_lib
from shc.agents import losses
from shc.agents import normalizer as norm_lib
from shc.envs import curriculum
from shc.envs.toy import ToyEnv

LR0, LR_MIN, LR_MAX, DESIRED_KL = 1e-3, 3e-4, 3e-3, 0.01
LAMBDA0, LAG_LR = 0.3, 0.5


def _toy_cfg(lagrange_lr):
    """Lidar-free toy, PPO-Lagrangian, drop-mode time-outs, adaptive lr, E = M = 1."""
    cfg = copy.deepcopy(g1_configs.get_config("toy"))
    with cfg.unlocked():
        cfg.env.lidar = False
        cfg.env.episode_length = 6      # time-outs inside every unroll
        cfg.env.hazard_radius = 1.0     # the start region straddles the hazard's edge ...
        cfg.env.wall_y = 0.1            # ... and the wall: both costs occur in the batch
        cfg.agent.algo = "ppo_lag"
        cfg.agent.timeout_bootstrap = "drop"
        cfg.agent.lr_schedule = "adaptive"
        cfg.agent.learning_rate = LR0
        cfg.agent.desired_kl = DESIRED_KL
        cfg.agent.lr_min, cfg.agent.lr_max = LR_MIN, LR_MAX
        cfg.agent.lagrange_lr = lagrange_lr
        cfg.agent.lagrange_init = LAMBDA0
        cfg.agent.cost_limit.wall = 100.0   # (1 - γ_c) d = 5: the wall's violation is < 0
        cfg.agent.num_epochs = 1
        cfg.agent.num_minibatches = 1
        cfg.agent.network.actor_hidden = (16,)
        cfg.agent.network.critic_hidden = (16,)
        cfg.train.num_envs = 8
        cfg.train.unroll_length = 12
    return cfg


class _Toy:
    """A learner, its initial state and one collected rollout (host copies)."""

    def __init__(self, lagrange_lr):
        self.cfg = _toy_cfg(lagrange_lr)
        self.env = ToyEnv(self.cfg.env)
        self.learner = learner_lib.make_learner(self.env, self.cfg)
        self.ts = self.learner.train_step
        self.state0 = self.learner.init(jax.random.PRNGKey(0))
        traj, new_ro, keys = self.ts.collect(self.state0, self.ts.env_params)
        self.traj = jax.device_get(traj)
        self.new_ro, self.keys = new_ro, keys

    def state(self, log_std_shift=0.0, lr=LR0):
        """The initial state with the actor's ``log_std`` shifted and the given lr."""
        s = self.state0
        params = dict(s.params, log_std=s.params["log_std"] + log_std_shift)
        hyper = dict(s.opt_state.hyperparams, learning_rate=jnp.float32(lr))
        s = s.replace(params=params, opt_state=s.opt_state._replace(hyperparams=hyper))
        return self.learner.shard_state(s)

    def update(self, state, traj=None):
        traj = self.traj if traj is None else traj
        new, m = self.ts.update(state, traj, self.new_ro, self.keys)
        return new, jax.device_get(m)


@pytest.fixture(scope="module")
def toy():
    """ppo_lag learner with lagrange_lr = 0: λ stays at 0.3 (compiled once)."""
    return _Toy(0.0)


@pytest.fixture(scope="module")
def toy_lag():
    """ppo_lag learner with lagrange_lr = 0.5 (compiled once)."""
    return _Toy(LAG_LR)


# -- numpy references ----------------------------------------------------------------------


def _np_gae_drop(r, v, nv, done, trunc, gamma, lam):
    """GAE with Brax-style dropped time-outs, written out as a loop ([T, B] or [T, B, m])."""
    ex = (lambda x: x[..., None]) if r.ndim == 3 else (lambda x: x)
    done, trunc = ex(done), ex(trunc)
    term = done * (1 - trunc)
    delta = (r + gamma * (1 - term) * nv - v) * (1 - trunc)
    adv = np.zeros_like(r, dtype=np.float64)
    acc = np.zeros_like(r[0], dtype=np.float64)
    for t in range(r.shape[0] - 1, -1, -1):
        acc = delta[t] + gamma * lam * (1 - done[t]) * acc
        adv[t] = acc
    return adv, adv + v


def _np_normalize(adv, w, eps, std_min=0.0):
    wx = w[..., None] if adv.ndim == 3 else w
    n = max(w.sum(), 1.0)
    mu = (adv * wx).sum(axis=(0, 1)) / n
    sigma = np.sqrt((((adv - mu) ** 2) * wx).sum(axis=(0, 1)) / n)
    sigma = np.maximum(sigma, std_min)
    return (adv - mu) / (sigma + eps), mu, sigma


def _np_logp(mean, log_std, x):
    z = (x - mean) / np.exp(log_std)
    return np.sum(-0.5 * z ** 2 - log_std - 0.5 * np.log(2 * np.pi), axis=-1)


def _np_k3(logp, old_logp, w):
    lr = np.asarray(logp, np.float64) - np.asarray(old_logp, np.float64)
    return np.sum((np.expm1(lr) - lr) * w) / max(w.sum(), 1.0)


def _np_new_logp(toy, state):
    """Log-probs of the rollout's actions under ``state``'s actor (network forward only)."""
    host = jax.device_get(state)
    tr = toy.traj
    obs = norm_lib.normalize(host.normalizer, tr["obs"], toy.cfg.agent.obs_clip)
    out, _ = toy.learner.networks.apply(host.params, obs, host.rollout.carry, tr["first"])
    out = jax.device_get(out)
    return _np_logp(np.float64(out["mean"]), np.float64(out["log_std"]),
                    np.float64(tr["action"]))


def _np_lagrange(toy, lam0):
    """(violation, new λ) of the Lagrange step, from the rollout's costs."""
    a = toy.cfg.agent
    limits = np.array([a.cost_limit[n] for n in toy.env.cost_names])
    viol = toy.traj["cost"].reshape(-1, len(limits)).mean(0) - (1 - a.cost_gamma) * limits
    lam = np.clip(lam0 + float(a.lagrange_lr) * viol, 0.0, float(a.lagrange_max))
    return viol, lam


def _np_toy_gae(toy):
    """(adv, returns) of the reward and of the costs of the toy's rollout (numpy loop)."""
    a, tr = toy.cfg.agent, toy.traj
    return (_np_gae_drop(tr["reward"], tr["value"], tr["next_value"], tr["done"],
                         tr["truncated"], a.gamma, a.gae_lambda),
            _np_gae_drop(tr["cost"], tr["cost_value"], tr["next_cost_value"], tr["done"],
                         tr["truncated"], a.cost_gamma, a.cost_gae_lambda))


def _np_ppo_lag_policy_loss(toy, state, lam):
    """The PPO-Lagrangian policy loss of the one-minibatch update, rebuilt in numpy."""
    a, tr = toy.cfg.agent, toy.traj
    w = 1.0 - tr["truncated"]
    (adv_r, _), (adv_c, _) = _np_toy_gae(toy)
    adv_r, _, _ = _np_normalize(adv_r, w, a.adv_eps)
    adv_c, _, _ = _np_normalize(adv_c, w, a.adv_eps, a.cost_adv_std_min)
    adv_c = np.where(np.any(tr["cost"] != 0, axis=(0, 1)), adv_c, 0.0)
    lam = np.maximum(lam, 0.0)
    adv = (adv_r - np.sum(adv_c * lam, axis=-1)) / (1.0 + lam.sum())
    ratio = np.exp(_np_new_logp(toy, state) - tr["logp"])
    eps = a.clip_eps
    obj = np.minimum(ratio * adv, np.clip(ratio, 1 - eps, 1 + eps) * adv)
    return -np.sum(obj * w) / max(w.sum(), 1.0)


def _lr_rule(lr, kl):
    """The documented KL-adaptive rule, by hand."""
    if kl > 2 * DESIRED_KL:
        return max(lr / 1.5, LR_MIN)
    if kl < DESIRED_KL / 2:
        return min(lr * 1.5, LR_MAX)
    return lr


def _lr(state):
    return float(jax.device_get(state.opt_state.hyperparams["learning_rate"]))


# -- 1. approx_kl ----------------------------------------------------------------------------


def test_approx_kl_is_the_k3_estimate_of_the_gaussian_kl():
    """Reference: numpy k3 mean on the same log-probs, and the closed-form KL(old || new)
    of two diagonal Gaussians (numpy) for 400k samples drawn from the old one."""
    rng = np.random.default_rng(0)
    mu_o, ls_o = np.array([0.1, -0.3, 0.5]), np.array([-0.5, 0.0, 0.2])
    mu_n, ls_n = np.array([0.3, -0.2, 0.4]), np.array([-0.3, 0.1, 0.0])
    x = mu_o + np.exp(ls_o) * rng.standard_normal((400_000, 3))
    lp_o, lp_n = _np_logp(mu_o, ls_o, x), _np_logp(mu_n, ls_n, x)
    w = (rng.uniform(size=x.shape[0]) > 0.3).astype(np.float64)
    kl = float(losses.approx_kl(jnp.float32(lp_n), jnp.float32(lp_o)))
    kl_w = float(losses.approx_kl(jnp.float32(lp_n), jnp.float32(lp_o), jnp.float32(w)))
    np.testing.assert_allclose(kl, _np_k3(lp_n, lp_o, np.ones_like(w)), rtol=1e-3)
    np.testing.assert_allclose(kl_w, _np_k3(lp_n, lp_o, w), rtol=1e-3)
    var_o, var_n = np.exp(2 * ls_o), np.exp(2 * ls_n)
    exact = np.sum(ls_n - ls_o + (var_o + (mu_o - mu_n) ** 2) / (2 * var_n) - 0.5)
    assert exact > 0.05
    np.testing.assert_allclose(kl, exact, rtol=0.03)
    np.testing.assert_allclose(kl_w, exact, rtol=0.03)


def test_logged_kl_is_the_k3_estimate_on_the_minibatch(toy):
    """Reference: numpy k3 over the rollout's actions, the update's log-probs rebuilt
    from the network outputs, weighted by 1 - truncated (drop mode)."""
    tr = toy.traj
    w = 1.0 - tr["truncated"]
    for shift in (0.0, 0.3):
        state = toy.state(log_std_shift=shift)
        _, m = toy.update(state)
        ref = _np_k3(_np_new_logp(toy, state), tr["logp"], w)
        if shift:
            assert ref > 0.05
        np.testing.assert_allclose(m["train/kl"], ref, rtol=1e-4, atol=1e-6)


# -- 2. KL-adaptive learning rate ---------------------------------------------------------


def test_adaptive_lr_goes_down_to_lr_min_when_the_kl_is_large(toy):
    """Reference: the rule by hand from each update's logged KL, and the sequence
    1e-3 / 1.5, 1e-3 / 1.5^2, then lr_min = 3e-4 (KL > 2 desired_kl every update)."""
    lr, lrs = LR0, []
    for _ in range(4):
        new, m = toy.update(toy.state(log_std_shift=0.5, lr=lr))
        assert m["train/kl"] > 2 * DESIRED_KL
        np.testing.assert_allclose(_lr(new), _lr_rule(lr, m["train/kl"]), rtol=1e-6)
        np.testing.assert_allclose(m["train/learning_rate"], _lr(new), rtol=1e-6)
        lr = _lr(new)
        lrs.append(lr)
    np.testing.assert_allclose(lrs, [LR0 / 1.5, LR0 / 2.25, LR_MIN, LR_MIN], rtol=1e-6)


def test_adaptive_lr_goes_up_to_lr_max_over_train_steps_with_small_kl(toy):
    """Reference: the rule by hand from each step's logged KL over real steps (collect,
    then update: ratio 1 at the one minibatch, KL ~ 0), the sequence 1.5e-3, 2.25e-3,
    lr_max = 3e-3; a KL between desired_kl / 2 and 2 desired_kl keeps the rate."""
    state, lrs = toy.state(), []
    for _ in range(4):
        lr = _lr(state)
        traj, new_ro, keys = toy.ts.collect(state, toy.ts.env_params)
        state, m = toy.ts.update(state, traj, new_ro, keys)
        assert m["train/kl"] < DESIRED_KL / 2
        np.testing.assert_allclose(_lr(state), _lr_rule(lr, float(m["train/kl"])), rtol=1e-6)
        lrs.append(_lr(state))
    np.testing.assert_allclose(lrs, [LR0 * 1.5, LR0 * 2.25, LR_MAX, LR_MAX], rtol=1e-6)
    new, m = toy.update(toy.state(log_std_shift=0.07, lr=LR0))
    assert DESIRED_KL / 2 < m["train/kl"] < 2 * DESIRED_KL
    np.testing.assert_allclose(_lr(new), LR0, rtol=1e-6)


# -- 3. PPO-Lagrangian -------------------------------------------------------------------------


def test_ppo_lag_policy_loss_uses_the_lagrangian_advantage(toy):
    """Reference: numpy rebuild of the one-minibatch policy loss (drop-mode GAE, weighted
    normalization, absent-cost masking, (A_R - Σ λ A_C) / (1 + Σ λ), clipped ratio) with
    λ fixed at 0.3 (lagrange_lr = 0); it differs from the λ = 0 rebuild."""
    assert np.all(toy.traj["cost"].reshape(-1, 2).any(0))  # both costs occur
    state = toy.state(log_std_shift=0.3)
    new, m = toy.update(state)
    np.testing.assert_array_equal(np.asarray(new.lagrange), np.float32([LAMBDA0, LAMBDA0]))
    lam = np.full(2, LAMBDA0)
    ref = _np_ppo_lag_policy_loss(toy, state, lam)
    ref0 = _np_ppo_lag_policy_loss(toy, state, np.zeros(2))
    assert abs(ref - ref0) > 1e-3 * max(1.0, abs(ref0))
    np.testing.assert_allclose(m["loss/policy"], ref, rtol=1e-4, atol=1e-6)


def test_ppo_lag_multipliers_step_by_the_logged_violation(toy_lag):
    """Reference: violation = batch mean cost - (1 - γ_c) d in numpy (it matches the log),
    λ = clip(0.3 + 0.5 violation, 0, lagrange_max) by hand; the loss uses the new λ."""
    toy = toy_lag
    state = toy.state(log_std_shift=0.3)
    new, m = toy.update(state)
    viol, lam = _np_lagrange(toy, LAMBDA0)
    for j, name in enumerate(toy.env.cost_names):
        np.testing.assert_allclose(m[f"constraint/violation/{name}"], viol[j], rtol=1e-5,
                                   atol=1e-6)
        np.testing.assert_allclose(m[f"lagrange/{name}"], lam[j], rtol=1e-5, atol=1e-6)
    logged = np.array([m[f"constraint/violation/{n}"] for n in toy.env.cost_names])
    np.testing.assert_allclose(np.asarray(new.lagrange),
                               np.maximum(LAMBDA0 + LAG_LR * logged, 0.0), rtol=1e-6)
    assert lam[0] > LAMBDA0 and lam[1] == 0.0  # hazard up, wall (d = 100) projected to 0
    ref = _np_ppo_lag_policy_loss(toy, state, lam)
    np.testing.assert_allclose(m["loss/policy"], ref, rtol=1e-4, atol=1e-6)


# -- 4. drop-mode time-outs ----------------------------------------------------------------


def test_drop_mode_gives_timeout_rows_zero_weight(toy):
    """Reference: invariance. Changing every field of the time-out rows that the loss
    reads (reward, value = its return target, cost value, action, old log-prob) leaves
    the losses, KL, gradient norm and new parameters as they are; the same change on as
    many non-time-out rows changes them."""
    tr = toy.traj
    trunc = tr["truncated"] > 0
    assert 4 <= trunc.sum() < trunc.size // 2
    state = toy.state(log_std_shift=0.3)
    base, m0 = toy.update(state)

    def perturbed(rows):
        t = dict(tr)
        t["reward"] = np.where(rows, tr["reward"] + 3.0, tr["reward"])
        t["value"] = np.where(rows, tr["value"] - 2.0, tr["value"])
        t["cost_value"] = np.where(rows[..., None], tr["cost_value"] + 1.5, tr["cost_value"])
        t["action"] = np.where(rows[..., None], tr["action"] + 0.7, tr["action"])
        t["logp"] = np.where(rows, tr["logp"] - 0.4, tr["logp"])
        return toy.update(state, t)

    keys = ("loss/policy", "loss/value", "loss/cost_value", "loss/total", "train/kl",
            "train/clip_frac", "train/grad_norm")
    new, m = perturbed(trunc)
    for k in keys:
        np.testing.assert_allclose(m[k], m0[k], rtol=1e-6, atol=1e-9, err_msg=k)
    for x, y in zip(jax.tree.leaves(new.params), jax.tree.leaves(base.params)):
        np.testing.assert_allclose(np.asarray(x), np.asarray(y), rtol=1e-6, atol=1e-9)

    # the same number of rows that did not time out (not done either)
    others = np.flatnonzero((tr["done"] == 0).ravel())[: int(trunc.sum())]
    rows = np.zeros(trunc.size, bool)
    rows[others] = True
    new, m = perturbed(rows.reshape(trunc.shape))
    for k in ("loss/policy", "loss/value", "loss/cost_value", "train/grad_norm"):
        assert abs(m[k] - m0[k]) > 1e-4 * max(1.0, abs(m0[k])), k
    assert any(not np.allclose(np.asarray(x), np.asarray(y), rtol=1e-6, atol=1e-9)
               for x, y in zip(jax.tree.leaves(new.params), jax.tree.leaves(base.params)))


# -- 5. curriculum -----------------------------------------------------------------------------


def _cur_cfg(**kw):
    c = curriculum.default_config()
    c.update(kw)
    return c


def test_critic_explained_variance_metrics(toy):
    """``critic/value_ev`` and ``critic/cost_value_ev/<cost>``: the rollout's critic
    values against its GAE returns (numpy loop), weighted as the losses (time-outs out),
    EV = 1 - Var(R - V) / Var(R); and the weighted mean returns."""
    tr = toy.traj
    w = 1.0 - tr["truncated"]
    (_, ret_r), (_, ret_c) = _np_toy_gae(toy)

    def wvar(x):
        ww = w.reshape(w.shape + (1,) * (x.ndim - 2))
        mu = np.sum(x * ww, (0, 1)) / w.sum()
        return np.sum((x - mu) ** 2 * ww, (0, 1)) / w.sum()

    _, m = toy.update(toy.state())
    np.testing.assert_allclose(m["critic/value_ev"],
                               1 - wvar(ret_r - tr["value"]) / wvar(ret_r), rtol=1e-4,
                               atol=1e-5)
    np.testing.assert_allclose(m["critic/return_mean"], np.sum(ret_r * w) / w.sum(), rtol=1e-5)
    ev_c = 1 - wvar(ret_c - tr["cost_value"]) / wvar(ret_c)
    for j, name in enumerate(toy.learner.cost_names):
        np.testing.assert_allclose(m[f"critic/cost_value_ev/{name}"], ev_c[j], rtol=1e-4,
                                   atol=1e-5)
        np.testing.assert_allclose(m[f"critic/cost_return_mean/{name}"],
                                   np.sum(ret_c[..., j] * w) / w.sum(), rtol=1e-5, atol=1e-6)


def test_cost_value_clip_acts_on_the_cost_critics_only():
    """Two epochs (the second sees moved critics): a cost clip of 1e-6 against none
    changes ``loss/cost_value`` and leaves ``loss/value`` (its own clip, 0.2) as it is."""
    out = {}
    for clip in (0.0, 1e-6):
        cfg = _toy_cfg(0.0)
        with cfg.unlocked():
            cfg.agent.num_epochs = 2
            cfg.agent.value_clip = 0.2
            cfg.agent.cost_value_clip = clip
        learner = learner_lib.make_learner(ToyEnv(cfg.env), cfg)
        _, m = learner.train_step(learner.init(jax.random.PRNGKey(0)))
        out[clip] = jax.device_get(m)
    assert float(out[0.0]["loss/value"]) == pytest.approx(float(out[1e-6]["loss/value"]),
                                                          rel=1e-6)
    assert float(out[1e-6]["loss/cost_value"]) > float(out[0.0]["loss/cost_value"]) * (1 + 1e-4)


def test_curriculum_success_rate_is_an_ema():
    """Reference: r <- (1 - ema) r + ema * success by hand, ema = 0.05: 0.05 after one
    success, 0.0975 after two, 0.092625 after a failure; envs without an end keep r."""
    cfg = _cur_cfg(ema=0.05)
    st = curriculum.init(3, cfg)
    one, zero = jnp.array([1.0, 1.0, 0.0]), jnp.zeros(3)
    st = curriculum.update(st, one, one, zero, cfg)        # env 0, 1 succeed, env 2 runs on
    np.testing.assert_allclose(np.asarray(st.success_rate), [0.05, 0.05, 0.0], rtol=1e-6)
    st = curriculum.update(st, jnp.array([1.0, 0.0, 0.0]), jnp.ones(3), zero, cfg)
    np.testing.assert_allclose(np.asarray(st.success_rate), [0.0975, 0.05, 0.0], rtol=1e-6)
    st = curriculum.update(st, jnp.ones(3), zero, jnp.array([1.0, 0.0, 0.0]), cfg)
    np.testing.assert_allclose(np.asarray(st.success_rate),
                               [0.95 * 0.0975, 0.95 * 0.05, 0.0], rtol=1e-6)
    np.testing.assert_array_equal(np.asarray(st.episodes), [3, 2, 1])


def test_curriculum_logged_success_rate_is_bias_corrected():
    """Reference by hand, ema = 0.05: env 0 succeeds twice (EMA 0.0975, weight
    1 - 0.95^2 = 0.0975: rate 1), env 1 fails once (0), env 2 never ends (left out):
    mean 0.5. Always succeeding, the corrected rate is 1 after any number of episodes
    (the plain EMA read 0.05, 0.0975, ...); no finished episode: 0."""
    cfg = _cur_cfg(ema=0.05)
    st = curriculum.init(3, cfg)
    assert float(curriculum.success_rate(st, 0.05)) == 0.0
    st = curriculum.update(st, jnp.array([1.0, 1.0, 0.0]), jnp.array([1.0, 0.0, 0.0]),
                           jnp.array([0.0, 1.0, 0.0]), cfg)
    st = curriculum.update(st, jnp.array([1.0, 0.0, 0.0]), jnp.ones(3), jnp.zeros(3), cfg)
    assert float(curriculum.success_rate(st, 0.05)) == pytest.approx(0.5, rel=1e-5)
    assert float(curriculum.summary(st, 0.05)["curriculum/success_rate"]) == pytest.approx(
        0.5, rel=1e-5)
    st = curriculum.init(2, cfg)
    for _ in range(7):
        st = curriculum.update(st, jnp.ones(2), jnp.ones(2), jnp.zeros(2), cfg)
        assert float(curriculum.success_rate(st, 0.05)) == pytest.approx(1.0, rel=1e-5)
    assert float(jnp.mean(st.success_rate)) == pytest.approx(1 - 0.95 ** 7, rel=1e-5)


def test_curriculum_level_steps_per_outcome():
    """Reference: level + step_up (success), - step_down (failure), + step_timeout = 0.02
    (any other end), unchanged without an end, clipped to [min_level, max_level]."""
    cfg = _cur_cfg(init_level=0.5, step_up=0.05, step_down=0.1, step_timeout=0.02)
    st = curriculum.init(5, cfg)
    done = jnp.array([1.0, 1.0, 1.0, 0.0, 1.0])
    success = jnp.array([1.0, 0.0, 0.0, 1.0, 1.0])
    failure = jnp.array([0.0, 1.0, 0.0, 1.0, 1.0])   # env 4: success wins
    st2 = curriculum.update(st, done, success, failure, cfg)
    np.testing.assert_allclose(np.asarray(st2.level), [0.55, 0.4, 0.52, 0.5, 0.55], rtol=1e-6)
    top = curriculum.init(2, _cur_cfg(init_level=0.99, step_timeout=0.02))
    top = curriculum.update(top, jnp.ones(2), jnp.zeros(2), jnp.zeros(2),
                            _cur_cfg(step_timeout=0.02))
    np.testing.assert_allclose(np.asarray(top.level), [1.0, 1.0], rtol=1e-6)
    # the default config keeps the level on a time-out (step_timeout = 0)
    st3 = curriculum.update(st, jnp.ones(5), jnp.zeros(5), jnp.zeros(5), _cur_cfg())
    np.testing.assert_allclose(np.asarray(st3.level), np.full(5, 0.5), rtol=1e-6)
    # a negative step_timeout lowers the level on a time-out; ``hold`` ends leave it (and
    # still count as episodes, as non-successes)
    neg = _cur_cfg(init_level=0.5, step_timeout=-0.03)
    hold = jnp.array([0.0, 1.0, 1.0, 0.0, 0.0])
    st4 = curriculum.update(st, done, jnp.zeros(5), jnp.array([0.0, 0.0, 1.0, 0.0, 0.0]), neg,
                            hold=hold)
    np.testing.assert_allclose(np.asarray(st4.level), [0.47, 0.5, 0.4, 0.5, 0.47], rtol=1e-6)
    np.testing.assert_array_equal(np.asarray(st4.episodes), [1, 1, 1, 0, 1])
    with pytest.raises(ValueError, match="step_down must be >= 0"):
        curriculum.init(2, _cur_cfg(step_down=-0.1))


def test_unknown_lr_schedule_is_refused():
    """Any string but the two schedules was a constant rate while shc.train's resume
    said "KL-adaptive" (it tested ``!= "constant"``)."""
    cfg = _toy_cfg(0.0)
    with cfg.unlocked():
        cfg.agent.lr_schedule = "kl_adaptive"
    with pytest.raises(ValueError, match=r"agent.lr_schedule='kl_adaptive'; expected one of "
                                         r"\('constant', 'adaptive'\)"):
        learner_lib.make_learner(ToyEnv(cfg.env), cfg)

