"""Unit tests of shc.agents: GAE, P3O / PPO / Lagrangian losses, networks, normalizer,
reset pool, and the toy env protocol (all small, CPU)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from shc.agents import learner as learner_lib
from shc.agents import losses
from shc.agents import networks as nets_lib
from shc.agents import normalizer as norm_lib
from shc.envs.toy import ToyEnv, default_config

# --------------------------------------------------------------------------------------
# GAE


def _col(x):
    return jnp.asarray(x, jnp.float32)[:, None]  # [T] -> [T, B=1]


R = [1.0, 2.0, 3.0, 4.0]
V = [0.5, 1.0, 1.5, 2.0]
# next_values: V(s_{t+1}) for steps that continue; at step 2 the value of the final
# observation (10.0); at step 3 the bootstrap value after the unroll (2.5).
NV = [1.0, 1.5, 10.0, 2.5]
G, L = 0.9, 0.5


def test_gae_timeout_bootstraps_final_value():
    done, trunc = _col([0, 0, 1, 0]), _col([0, 0, 1, 0])
    adv, ret = losses.gae(_col(R), _col(V), _col(NV), done, trunc, G, L)
    # delta3 = 4 + .9*2.5 - 2 = 4.25 ; delta2 = 3 + .9*10 - 1.5 = 10.5 (time-out: bootstrap)
    # A1 = (2 + .9*1.5 - 1) + .45*10.5 = 7.075 ; A0 = (1 + .9 - .5) + .45*7.075 = 4.58375
    np.testing.assert_allclose(adv[:, 0], [4.58375, 7.075, 10.5, 4.25], rtol=1e-6)
    np.testing.assert_allclose(ret[:, 0], np.array([4.58375, 7.075, 10.5, 4.25]) + V, rtol=1e-6)


def test_gae_termination_does_not_bootstrap():
    done, trunc = _col([0, 0, 1, 0]), _col([0, 0, 0, 0])
    adv, _ = losses.gae(_col(R), _col(V), _col(NV), done, trunc, G, L)
    # delta2 = 3 - 1.5 = 1.5 ; A1 = 2.35 + .45*1.5 = 3.025 ; A0 = 1.4 + .45*3.025 = 2.76125
    np.testing.assert_allclose(adv[:, 0], [2.76125, 3.025, 1.5, 4.25], rtol=1e-6)


def test_gae_drop_truncated_brax_style():
    done, trunc = _col([0, 0, 1, 0]), _col([0, 0, 1, 0])
    adv, ret = losses.gae(_col(R), _col(V), _col(NV), done, trunc, G, L, drop_truncated=True)
    # the time-out transition gets delta 0; A1 = 2.35 ; A0 = 1.4 + .45*2.35 = 2.4575
    np.testing.assert_allclose(adv[:, 0], [2.4575, 2.35, 0.0, 4.25], rtol=1e-6)
    np.testing.assert_allclose(ret[2, 0], V[2])


def test_gae_costs_with_cost_axis_and_batch():
    # [T=3, B=2, m=2]; env 0 times out at t=1, env 1 terminates at t=0.
    c = jnp.array([[[1, 0], [0, 1]], [[1, 1], [0, 0]], [[0, 1], [1, 0]]], jnp.float32)
    v = jnp.zeros_like(c)
    nv = jnp.full_like(c, 2.0)
    done = jnp.array([[0, 1], [1, 0], [0, 0]], jnp.float32)
    trunc = jnp.array([[0, 0], [1, 0], [0, 0]], jnp.float32)
    adv, _ = losses.gae(c, v, nv, done, trunc, 0.5, 1.0)
    # env 0: t2: c + .5*2 ; t1 (time-out): c + .5*2 ; t0: c0 + .5*2 + .5*A1
    a0_t2 = np.array([0, 1]) + 1.0
    a0_t1 = np.array([1, 1]) + 1.0
    a0_t0 = np.array([1, 0]) + 1.0 + 0.5 * a0_t1
    # env 1: t2: c + 1 ; t1: c + 1 + .5*A2 ; t0 (terminated): c only
    a1_t2 = np.array([1, 0]) + 1.0
    a1_t1 = np.array([0, 0]) + 1.0 + 0.5 * a1_t2
    a1_t0 = np.array([0, 1]) + 0.0
    np.testing.assert_allclose(adv[:, 0], [a0_t0, a0_t1, a0_t2])
    np.testing.assert_allclose(adv[:, 1], [a1_t0, a1_t1, a1_t2])


# --------------------------------------------------------------------------------------
# policy losses

RATIO = np.array([1.0, 1.5, 0.5, 1.1], np.float32)
ADV_R = jnp.array([1.0, -1.0, 1.0, -1.0])
ADV_C = jnp.array([[0.5, 0.5], [1.0, 1.0], [-1.0, -1.0], [2.0, 2.0]])


def test_ppo_clip_objective_hand_computed():
    obj = losses.ppo_clip_objective(jnp.asarray(RATIO), ADV_R, 0.2)
    # min terms: 1, min(-1.5,-1.2)=-1.5, min(.5,.8)=.5, -1.1 -> mean -0.275
    np.testing.assert_allclose(obj, -0.275, rtol=1e-6)


def test_cost_surrogate_is_pessimistic():
    s = losses.cost_clip_surrogate(jnp.asarray(RATIO), ADV_C, 0.2)
    # max terms: .5, max(1.5,1.2)=1.5, max(-.5,-.8)=-.5, 2.2 -> mean 0.925
    np.testing.assert_allclose(s, [0.925, 0.925], rtol=1e-6)


def test_p3o_loss_hand_computed_active_and_inactive():
    logp_old = jnp.zeros(4)
    logp = jnp.log(jnp.asarray(RATIO))
    violation = jnp.array([0.1, -5.0])
    mu, sigma = jnp.array([0.2, 0.0]), jnp.array([2.0, 1.0])
    kappa = jnp.array([2.0, 3.0])
    loss, aux = losses.p3o_policy_loss(logp, logp_old, ADV_R, ADV_C, violation, mu, sigma,
                                       kappa, 0.2, eps=0.0)
    # cost 0: viol = .925 + (.1 + .2)/2 = 1.075 > 0 -> penalty 2*1.075 = 2.15
    # cost 1: viol = .925 + (-5 + 0)/1 = -4.075 < 0 -> penalty 0
    np.testing.assert_allclose(aux["viol"], [1.075, -4.075], rtol=1e-6)
    np.testing.assert_allclose(aux["penalty"], [2.15, 0.0], rtol=1e-6)
    np.testing.assert_allclose(loss, 0.275 + 2.15, rtol=1e-6)  # loss = -L


def test_inactive_penalty_has_zero_gradient():
    logp_old = jnp.zeros(4)
    logp = jnp.log(jnp.asarray(RATIO))

    def penalty(lp):
        surr = losses.cost_clip_surrogate(jnp.exp(lp - logp_old), ADV_C, 0.2)
        pen, _ = losses.p3o_penalty(surr, jnp.array([-5.0, -5.0]), jnp.zeros(2), jnp.ones(2),
                                    jnp.array([3.0, 3.0]))
        return jnp.sum(pen)

    assert float(penalty(logp)) == 0.0
    np.testing.assert_array_equal(jax.grad(penalty)(logp), np.zeros(4))

    # and the full P3O loss then has the PPO gradient
    def p3o(lp):
        return losses.p3o_policy_loss(lp, logp_old, ADV_R, ADV_C, jnp.array([-5.0, -5.0]),
                                      jnp.zeros(2), jnp.ones(2), jnp.array([3.0, 3.0]), 0.2)[0]

    def ppo(lp):
        return losses.ppo_policy_loss(lp, logp_old, ADV_R, 0.2)[0]

    np.testing.assert_array_equal(jax.grad(p3o)(logp), jax.grad(ppo)(logp))


def test_active_penalty_gradient_matches_cost_surrogate():
    logp_old = jnp.zeros(4)
    logp = jnp.log(jnp.asarray(RATIO))
    kappa = jnp.array([2.0, 0.0])

    def pen(lp):
        surr = losses.cost_clip_surrogate(jnp.exp(lp), ADV_C, 0.2)
        return jnp.sum(losses.p3o_penalty(surr, jnp.array([1.0, 1.0]), jnp.zeros(2),
                                          jnp.ones(2), kappa)[0])

    def surr0(lp):
        return 2.0 * losses.cost_clip_surrogate(jnp.exp(lp), ADV_C, 0.2)[0]

    np.testing.assert_allclose(jax.grad(pen)(logp), jax.grad(surr0)(logp), rtol=1e-6)
    del logp_old


def test_p3o_with_zero_kappa_equals_ppo_loss_and_grads():
    key = jax.random.PRNGKey(3)
    k1, k2, k3, k4, k5 = jax.random.split(key, 5)
    obs = jax.random.normal(k1, (32, 5))
    act = jax.random.normal(k2, (32, 2))
    params = {"w": 0.1 * jax.random.normal(k3, (5, 2)), "log_std": jnp.zeros(2)}
    logp_old = nets_lib.gaussian_log_prob(obs @ params["w"] * 0.9, params["log_std"], act)
    adv_r = jax.random.normal(k4, (32,))
    adv_c = jax.random.normal(k5, (32, 3))

    def logp(p):
        return nets_lib.gaussian_log_prob(obs @ p["w"], p["log_std"], act)

    def p3o(p):
        return losses.p3o_policy_loss(logp(p), logp_old, adv_r, adv_c, jnp.array([1.0, 2., 3.]),
                                      jnp.ones(3), jnp.ones(3), jnp.zeros(3), 0.2)[0]

    def ppo(p):
        return losses.ppo_policy_loss(logp(p), logp_old, adv_r, 0.2)[0]

    v1, g1 = jax.jit(jax.value_and_grad(p3o))(params)
    v2, g2 = jax.jit(jax.value_and_grad(ppo))(params)
    np.testing.assert_array_equal(v1, v2)
    jax.tree.map(np.testing.assert_array_equal, g1, g2)


def test_normalize_advantages_and_violation():
    adv = jnp.array([[1.0, 0.0], [3.0, 0.0], [5.0, 4.0], [7.0, 0.0]])
    w = jnp.array([1.0, 1.0, 1.0, 0.0])
    n, mu, sigma = losses.normalize_advantages(adv, w, cost_axis=True, eps=0.0)
    np.testing.assert_allclose(mu, [3.0, 4.0 / 3.0], rtol=1e-6)
    np.testing.assert_allclose(sigma, [np.sqrt(8 / 3), np.std([0, 0, 4])], rtol=1e-6)
    np.testing.assert_allclose(n[:3, 0], (np.array([1, 3, 5]) - 3) / np.sqrt(8 / 3), rtol=1e-6)
    costs = jnp.array([[[1.0, 0.0]], [[0.0, 0.0]], [[1.0, 1.0]], [[0.0, 1.0]]])  # [T,B,m]
    v = losses.constraint_violation(costs, jnp.array([10.0, 0.0]), 0.99)
    # (1-γ) J ≈ mean per-step cost: [.5, .5]; minus (1-γ) d = [.1, 0]
    np.testing.assert_allclose(v, [0.4, 0.5], rtol=1e-5)


def test_absent_cost_gets_zero_advantage_and_no_penalty_gradient():
    # Cost 0 occurs, cost 1 never does: its advantages are only critic noise, which
    # normalization would blow up to unit variance; the mask zeroes them (and μ).
    k = jax.random.split(jax.random.PRNGKey(4), 3)
    costs = jnp.zeros((6, 5, 2)).at[2, 3, 0].set(1.0)                     # [T, B, m]
    raw = jnp.stack([jax.random.normal(k[0], (6, 5)),
                     1e-3 * jax.random.normal(k[1], (6, 5))], -1)        # critic noise
    adv_n, mu, sigma = losses.normalize_advantages(raw, cost_axis=True)
    assert float(jnp.std(adv_n[..., 1])) > 0.99                           # noise -> unit σ
    adv_m, mu_m = losses.mask_absent_costs(costs, adv_n, mu)
    np.testing.assert_array_equal(adv_m[..., 0], adv_n[..., 0])
    np.testing.assert_array_equal(adv_m[..., 1], 0.0)
    np.testing.assert_array_equal(mu_m, [mu[0], 0.0])
    old_lp = jax.random.normal(k[2], (6, 5))
    adv_r = jnp.ones((6, 5))

    def loss(lp, a_c, m_c):
        return losses.p3o_policy_loss(lp, old_lp, adv_r, a_c, jnp.zeros(2), m_c, sigma,
                                      jnp.array([0.0, 1.0]), 0.2)[0]
    # With κ = (0, 1), only cost 1's penalty differs from PPO; masked, it adds nothing.
    g_masked = jax.grad(loss)(old_lp + 0.01, adv_m, mu_m)
    g_ppo = jax.grad(lambda lp: losses.ppo_policy_loss(lp, old_lp, adv_r, 0.2)[0])(old_lp + 0.01)
    np.testing.assert_allclose(g_masked, g_ppo, rtol=1e-6, atol=1e-9)
    # Unmasked, the noise's μ/σ (> 0 here) switches the penalty on and its gradient is
    # larger than the reward's own.
    g_noise = jax.grad(loss)(old_lp + 0.01, adv_n, mu)
    assert float(jnp.max(jnp.abs(g_noise - g_ppo))) > float(jnp.max(jnp.abs(g_ppo)))


def test_lagrangian_pieces():
    adv_r = jnp.array([1.0, -1.0])
    adv_c = jnp.array([[1.0, 0.0], [0.0, 2.0]])
    lam = jnp.array([1.0, 0.5])
    a = losses.lagrangian_advantage(adv_r, adv_c, lam)
    np.testing.assert_allclose(a, [(1 - 1) / 2.5, (-1 - 1) / 2.5])
    np.testing.assert_allclose(
        losses.lagrange_update(jnp.array([0.1, 1.0]), jnp.array([-1.0, 0.5]), 0.5),
        [0.0, 1.25])
    np.testing.assert_allclose(losses.lagrangian_advantage(adv_r, adv_c, jnp.zeros(2)), adv_r)


def test_value_loss_clipping_and_cost_axis():
    v = jnp.array([1.0, 3.0])
    old = jnp.array([0.0, 0.0])
    ret = jnp.array([2.0, 0.0])
    np.testing.assert_allclose(losses.value_loss(v, old, ret), 0.5 * (1 + 9) / 2)
    # clipped: v_clip = [0.2, 0.2]; max((1-2)^2,(0.2-2)^2)=3.24 ; max(9, .04)=9
    np.testing.assert_allclose(losses.value_loss(v, old, ret, clip=0.2), 0.5 * (3.24 + 9) / 2,
                               rtol=1e-6)
    vc = jnp.stack([v, 2 * v], -1)
    np.testing.assert_allclose(
        losses.value_loss(vc, jnp.zeros_like(vc), jnp.zeros_like(vc), cost_axis=True),
        0.5 * (1 + 9) / 2 + 0.5 * (4 + 36) / 2)


def test_explained_variance_by_hand():
    # target [1, 2, 3, 4] (var 1.25); pred [1, 2, 3, 3]: residual [0, 0, 0, 1] with mean
    # 0.25, var 0.1875 -> EV 1 - 0.1875 / 1.25 = 0.85. A perfect critic: 1; the mean: 0.
    t = jnp.array([1.0, 2.0, 3.0, 4.0])
    assert float(losses.explained_variance(jnp.array([1.0, 2, 3, 3]), t)) == pytest.approx(0.85)
    assert float(losses.explained_variance(t, t)) == pytest.approx(1.0)
    assert float(losses.explained_variance(jnp.full(4, 2.5), t)) == pytest.approx(0.0)
    # weights drop the last sample: target [1, 2, 3] (var 2/3), pred exact there -> 1
    w = jnp.array([1.0, 1.0, 1.0, 0.0])
    assert float(losses.explained_variance(jnp.array([1.0, 2, 3, 9]), t, w)) == pytest.approx(1.0)
    # per cost: column 0 as above, column 1 constant target -> 0 (no variance to explain)
    pc = jnp.stack([jnp.array([1.0, 2, 3, 3]), jnp.zeros(4)], -1)
    tc = jnp.stack([t, jnp.ones(4)], -1)
    np.testing.assert_allclose(losses.explained_variance(pc, tc, cost_axis=True), [0.85, 0.0],
                               rtol=1e-6)


# --------------------------------------------------------------------------------------
# networks


def _tiny_net_cfg():
    return {"point_hidden": (8,), "lidar_embed": 8, "gru_size": 6, "actor_hidden": (16,),
            "critic_hidden": (16,), "init_log_std": -0.5}


@pytest.fixture(scope="module")
def toy_nets():
    env = ToyEnv()
    nets = nets_lib.make_networks(env.observation_spec, env.action_size, len(env.cost_names),
                                  _tiny_net_cfg())
    return env, _Jitted(nets), jax.jit(nets.init)(jax.random.PRNGKey(0))


class _Jitted:
    """The Networks object with jitted apply / apply_step (eager linen is slow)."""

    def __init__(self, nets):
        self._nets = nets
        self.apply = jax.jit(nets.apply)
        self.apply_step = jax.jit(nets.apply_step)

    def __getattr__(self, name):
        return getattr(self._nets, name)


def _rand_obs(nets, lead, key):
    out = {}
    for i, (k, (shape, dtype)) in enumerate(nets.observation_spec.items()):
        kk = jax.random.fold_in(key, i)
        if dtype == jnp.bool_:
            out[k] = jax.random.bernoulli(kk, 0.7, tuple(lead) + shape)
        else:
            out[k] = jax.random.normal(kk, tuple(lead) + shape, dtype)
    return out


def test_network_shapes(toy_nets):
    env, nets, params = toy_nets
    obs = _rand_obs(nets, (5, 3), jax.random.PRNGKey(1))
    out, carry = nets.apply(params, obs, nets.init_carry((3,)), jnp.zeros((5, 3)))
    assert out["mean"].shape == (5, 3, 2)
    assert out["value"].shape == (5, 3)
    assert out["cost_value"].shape == (5, 3, len(env.cost_names))
    assert out["log_std"].shape == (2,)
    np.testing.assert_allclose(out["log_std"], -0.5)
    assert carry["gru"].shape == (3, 6)


def test_reset_carry_zeroes_where_first():
    carry = {"gru": jnp.ones((3, 4))}
    out = nets_lib.reset_carry(carry, jnp.array([1.0, 0.0, 1.0]))
    np.testing.assert_array_equal(out["gru"], [[0] * 4, [1] * 4, [0] * 4])


def test_gru_resets_at_episode_boundaries(toy_nets):
    _, nets, params = toy_nets
    obs = _rand_obs(nets, (6, 2), jax.random.PRNGKey(2))
    first = jnp.array([[1, 1], [0, 0], [0, 0], [1, 0], [0, 0], [0, 0]], jnp.float32)
    junk = {"gru": 3.0 * jnp.ones((2, 6))}  # an arbitrary stale carry
    out, _ = nets.apply(params, obs, junk, first)
    # env 0 starts a new episode at t=3: its outputs from t=3 on equal a fresh run of
    # obs[3:] from a zero carry, whatever came before.
    sub = jax.tree.map(lambda x: x[3:, :1], obs)
    fresh, _ = nets.apply(params, sub, {"gru": jnp.full((1, 6), 7.0)},
                          jnp.array([[1], [0], [0]], jnp.float32))
    np.testing.assert_allclose(out["mean"][3:, 0], fresh["mean"][:, 0], atol=1e-6)
    np.testing.assert_allclose(out["value"][3:, 0], fresh["value"][:, 0], atol=1e-6)
    # the stale carry was dropped at t=0 (first=1): same as starting from zeros
    zero, _ = nets.apply(params, obs, nets.init_carry((2,)), first)
    np.testing.assert_allclose(out["mean"], zero["mean"], atol=1e-6)
    # without the episode start at t=3, env 0's outputs differ there
    other, _ = nets.apply(params, obs, junk, first.at[3, 0].set(0.0))
    assert not np.allclose(other["mean"][3:, 0], out["mean"][3:, 0])


def test_sequence_equals_step_by_step(toy_nets):
    _, nets, params = toy_nets
    obs = _rand_obs(nets, (5, 3), jax.random.PRNGKey(4))
    first = jnp.array([[1, 1, 1], [0, 0, 0], [0, 1, 0], [0, 0, 0], [0, 0, 1]], jnp.float32)
    out, carry = nets.apply(params, obs, nets.init_carry((3,)), first)
    c = nets.init_carry((3,))
    for t in range(5):
        o, c = nets.apply_step(params, jax.tree.map(lambda x: x[t], obs), c, first[t])
        np.testing.assert_allclose(o["mean"], out["mean"][t], atol=1e-5)
        np.testing.assert_allclose(o["cost_value"], out["cost_value"][t], atol=1e-5)
    np.testing.assert_allclose(c["gru"], carry["gru"], atol=1e-5)


def test_masked_points_are_ignored(toy_nets):
    _, nets, params = toy_nets
    obs = _rand_obs(nets, (1, 2), jax.random.PRNGKey(5))
    mask = obs["lidar_mask"].at[..., :3].set(False)
    mask = mask.at[:, 1].set(False)  # env 1: no valid point at all
    obs["lidar_mask"] = mask
    out1, _ = nets.apply(params, obs, nets.init_carry((2,)), jnp.ones((1, 2)))
    pts = jnp.where(mask[..., None], obs["lidar"], 1e3 * jnp.ones_like(obs["lidar"]))
    out2, _ = nets.apply(params, {**obs, "lidar": pts}, nets.init_carry((2,)), jnp.ones((1, 2)))
    np.testing.assert_allclose(out1["mean"], out2["mean"], atol=1e-6)
    assert np.all(np.isfinite(out1["mean"]))
    g = jax.jit(jax.grad(lambda p: jnp.sum(nets.apply(p, obs, nets.init_carry((2,)),
                                                      jnp.ones((1, 2)))[0]["value"])))(params)
    assert all(np.all(np.isfinite(x)) for x in jax.tree.leaves(g))


def test_chunked_point_encoder_equals_one_chunk_with_padding():
    """Encoding at most 3 / 2 frames per scan step (a time step of 6 envs in 2 / 3
    strided slices), a whole time step per scan step, or 1 frame per step (5 is prime)
    gives the outputs and parameter gradients of the plain PointEncoder math on the
    same parameters."""
    kp, kx, km = jax.random.split(jax.random.PRNGKey(7), 3)
    pts = jax.random.normal(kx, (2, 6, 6, 3))  # [T, B, N, 3]: 12 frames
    mask = jax.random.bernoulli(km, 0.7, (2, 6, 6)).at[0, 1].set(False)
    mk = lambda c: nets_lib.ChunkedPointEncoder((8, 4), 5, chunk=c)  # noqa: E731
    params = mk(3).init(kp, pts, mask)
    outs, grads = [], []
    for c in (3, 0, 2, 64, 1):
        f = lambda p, c=c: mk(c).apply(p, pts, mask)  # noqa: E731
        outs.append(f(params))
        grads.append(jax.grad(lambda p, f=f: jnp.sum(jnp.sin(f(p))))(params))
    plain = nets_lib.PointEncoder((8, 4), 5).apply(
        {"params": params["params"]["chunks"]["enc"]}, pts, mask)
    assert outs[0].shape == (2, 6, 5)
    odd = jax.random.normal(kx, (3, 5, 6, 3))  # 5 envs per step, chunk 2: 5 slices of 1
    np.testing.assert_allclose(mk(2).apply(params, odd, jnp.ones((3, 5, 6), bool)),
                               mk(0).apply(params, odd, jnp.ones((3, 5, 6), bool)), atol=1e-6)
    for o, g in zip(outs[1:], grads[1:]):
        np.testing.assert_allclose(o, outs[0], atol=1e-6)
        for a, b in zip(jax.tree.leaves(g), jax.tree.leaves(grads[0])):
            np.testing.assert_allclose(a, b, atol=1e-5)
    np.testing.assert_allclose(plain, outs[0], atol=1e-6)
    np.testing.assert_array_equal(outs[0][0, 1], nets_lib.PointEncoder((8, 4), 5).apply(
        {"params": params["params"]["chunks"]["enc"]}, jnp.zeros((6, 3)),
        jnp.zeros((6,), bool)))  # a frame without valid points pools to zeros


def _frames(seed, lead, n, p_valid, empty):
    """(init key, points f32 [*lead, n, 3], mask bool [*lead, n]) with frame ``empty``
    holding no valid point."""
    kp, kx, km = jax.random.split(jax.random.PRNGKey(seed), 3)
    pts = 2.0 * jax.random.normal(kx, (*lead, n, 3))
    mask = jax.random.bernoulli(km, p_valid, (*lead, n)).at[empty].set(False)
    return kp, pts, mask


def test_bfloat16_encoder_same_tree_close_outputs_and_bad_dtype():
    kp, pts, mask = _frames(8, (3, 4), 50, 0.8, (1, 2))
    f32 = nets_lib.ChunkedPointEncoder((16, 32), 8, chunk=2)
    b16 = nets_lib.ChunkedPointEncoder((16, 32), 8, chunk=2, dtype="bfloat16")
    params = f32.init(kp, pts, mask)
    assert (jax.tree.structure(params) == jax.tree.structure(b16.init(kp, pts, mask)))
    y32, y16 = f32.apply(params, pts, mask), b16.apply(params, pts, mask)
    assert y16.dtype == jnp.float32
    np.testing.assert_allclose(y16, y32, atol=0.05 * float(jnp.max(jnp.abs(y32))))
    np.testing.assert_array_equal(y16[1, 2], y32[1, 2])  # no valid point: same zero pooling
    g = jax.grad(lambda p: jnp.sum(b16.apply(p, pts, mask) ** 2))(params)
    assert all(x.dtype == jnp.float32 and np.all(np.isfinite(x)) for x in jax.tree.leaves(g))
    with pytest.raises(ValueError, match="encoder_dtype"):
        nets_lib.make_networks(ToyEnv(default_config()).observation_spec, 2, 2,
                               {**_tiny_net_cfg(), "encoder_dtype": "float16"})


def test_fused_encoder_impl_equals_xla_outputs_and_gradients():
    # The Pallas kernel (interpret mode on the CPU) inside the chunked encoder: same
    # parameter tree, outputs and parameter gradients as the XLA path; "pallas" off a
    # GPU is the XLA path itself.
    kp, pts, mask = _frames(9, (2, 3), 37, 0.7, (1, 1))
    xla = nets_lib.ChunkedPointEncoder((16, 32), 8, chunk=2)
    fused = nets_lib.ChunkedPointEncoder((16, 32), 8, chunk=2, impl="pallas_interpret")
    params = xla.init(kp, pts, mask)
    assert jax.tree.structure(params) == jax.tree.structure(fused.init(kp, pts, mask))
    np.testing.assert_allclose(fused.apply(params, pts, mask), xla.apply(params, pts, mask),
                               rtol=1e-5, atol=1e-6)
    r = jax.random.normal(jax.random.PRNGKey(1), (2, 3, 8))
    gx = jax.grad(lambda p: jnp.sum(xla.apply(p, pts, mask) * r))(params)
    gf = jax.grad(lambda p: jnp.sum(fused.apply(p, pts, mask) * r))(params)
    for a, b in zip(jax.tree.leaves(gf), jax.tree.leaves(gx)):
        np.testing.assert_allclose(a, b, rtol=1e-4, atol=1e-6)
    if jax.default_backend() != "gpu":
        off_gpu = nets_lib.ChunkedPointEncoder((16, 32), 8, chunk=2, impl="pallas")
        np.testing.assert_array_equal(off_gpu.apply(params, pts, mask),
                                      xla.apply(params, pts, mask))
    spec = ToyEnv(default_config()).observation_spec
    with pytest.raises(ValueError, match="encoder_impl"):
        nets_lib.make_networks(spec, 2, 2, {**_tiny_net_cfg(), "encoder_impl": "cuda"})
    with pytest.raises(ValueError, match="unknown knob"):
        nets_lib.make_networks(spec, 2, 2, {**_tiny_net_cfg(), "encoder_kernel": {"warps": 8}})
    nets = nets_lib.make_networks(spec, 2, 2, {**_tiny_net_cfg(), "encoder_impl": "pallas",
                                               "encoder_kernel": {"num_warps": 8,
                                                                  "block_points": 0}})
    assert nets.module.encoder_kernel == (("num_warps", 8),)
    with pytest.raises(ValueError, match="needs activation 'elu'"):
        nets_lib.make_networks(spec, 2, 2, {**_tiny_net_cfg(), "encoder_impl": "pallas",
                                            "activation": "relu"})


def test_lidar_free_spec():
    env = ToyEnv({"lidar": False})
    assert "lidar" not in env.observation_spec
    nets = nets_lib.make_networks(env.observation_spec, 2, 2, _tiny_net_cfg())
    params = jax.jit(nets.init)(jax.random.PRNGKey(0))
    assert "gru" not in params and "point_encoder" not in params
    assert nets.init_carry((4,)) == {}
    out, carry = jax.jit(nets.apply)(params, _rand_obs(nets, (3, 4), jax.random.PRNGKey(1)),
                                     {}, jnp.zeros((3, 4)))
    assert carry == {} and out["mean"].shape == (3, 4, 2)


def test_gaussian_helpers():
    mean, log_std = jnp.array([0.5, -1.0]), jnp.array([0.1, -0.3])
    x = jnp.array([0.2, 0.4])
    std = np.exp(np.asarray(log_std))
    ref = np.sum(-0.5 * ((np.asarray(x) - np.asarray(mean)) / std) ** 2 - np.log(std)
                 - 0.5 * np.log(2 * np.pi))
    np.testing.assert_allclose(nets_lib.gaussian_log_prob(mean, log_std, x), ref, rtol=1e-6)
    np.testing.assert_allclose(nets_lib.gaussian_entropy(log_std),
                               np.sum(0.5 * np.log(2 * np.pi * np.e * std ** 2)), rtol=1e-6)
    np.testing.assert_allclose(nets_lib.gaussian_kl(mean, log_std, mean, log_std), 0.0,
                               atol=1e-7)


# --------------------------------------------------------------------------------------
# normalizer


def test_normalizer_matches_numpy():
    spec = {"proprio": ((2, 3), jnp.float32), "privileged": ((4,), jnp.float32),
            "lidar": ((5, 3), jnp.float32)}
    st = norm_lib.init_normalizer(spec, ("proprio", "privileged"))
    assert set(st) == {"proprio", "privileged"}
    rng = np.random.default_rng(0)
    a = rng.normal(3.0, 2.0, (7, 5, 2, 3)).astype(np.float32)
    b = rng.normal(-1.0, 0.5, (4, 5, 2, 3)).astype(np.float32)
    pa = rng.normal(size=(7, 5, 4)).astype(np.float32)
    pb = rng.normal(size=(4, 5, 4)).astype(np.float32)
    update = jax.jit(norm_lib.update_normalizer)
    st = update(st, {"proprio": a, "privileged": pa})
    st = update(st, {"proprio": b, "privileged": pb})
    allx = np.concatenate([a.reshape(-1, 2, 3), b.reshape(-1, 2, 3)])
    np.testing.assert_allclose(st["proprio"]["mean"], allx.mean(0), rtol=1e-4, atol=1e-5)
    np.testing.assert_allclose(st["proprio"]["var"], allx.var(0), rtol=1e-4)
    assert float(st["proprio"]["count"]) == 55
    lid = jnp.ones((5, 3))
    out = norm_lib.normalize(st, {"proprio": jnp.asarray(allx[:2]), "lidar": lid}, clip=100.0)
    np.testing.assert_array_equal(out["lidar"], lid)  # never normalized
    ref = (allx[:2] - allx.mean(0)) / np.sqrt(allx.var(0) + 1e-6)
    np.testing.assert_allclose(out["proprio"], ref, rtol=1e-3, atol=1e-4)
    clipped = norm_lib.normalize(st, {"proprio": jnp.asarray(allx[:2]) * 1e3}, clip=5.0)
    assert float(jnp.max(jnp.abs(clipped["proprio"]))) <= 5.0


def test_normalizer_weights_select_samples():
    """With weights, the statistics are numpy's over the weight-1 samples alone, even
    when a weight-0 sample is NaN; an all-zero mask keeps the state; weights of another
    shape than the batch are refused (they broadcast to a wrong mean)."""
    spec = {"proprio": ((3,), jnp.float32)}
    st0 = norm_lib.init_normalizer(spec, ("proprio",))
    rng = np.random.default_rng(1)
    x = rng.normal(2.0, 3.0, (4, 5, 3)).astype(np.float32)  # [T, B, F]
    w = (rng.uniform(size=(4, 5)) > 0.4).astype(np.float32)
    x[w == 0] = np.nan  # what a masked-out (e.g. after-the-end) sample may hold
    st = norm_lib.update_normalizer(st0, {"proprio": jnp.asarray(x)}, jnp.asarray(w))
    kept = x[w == 1]
    np.testing.assert_allclose(st["proprio"]["mean"], kept.mean(0), rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(st["proprio"]["var"], kept.var(0), rtol=1e-4)
    assert float(st["proprio"]["count"]) == w.sum()
    same = norm_lib.update_normalizer(st, {"proprio": jnp.asarray(x)}, jnp.zeros((4, 5)))
    jax.tree.map(np.testing.assert_array_equal, same, st)
    with pytest.raises(ValueError, match=r"weights of shape \(5,\) for 'proprio'"):
        norm_lib.update_normalizer(st0, {"proprio": jnp.asarray(x)}, jnp.ones(5))


# --------------------------------------------------------------------------------------
# reset pool and per-cost settings


def test_reset_done_envs_swaps_only_done():
    state = {"a": jnp.arange(3.0), "b": jnp.arange(12.0).reshape(3, 2, 2),
             "flag": jnp.array([True, False, True])}
    pool = {"a": -jnp.ones(3), "b": -jnp.ones((3, 2, 2)), "flag": jnp.array([False] * 3)}
    out = learner_lib.reset_done_envs(jnp.array([0.0, 1.0, 0.0]), state, pool)
    np.testing.assert_array_equal(out["a"], [0, -1, 2])
    np.testing.assert_array_equal(out["b"][1], -np.ones((2, 2)))
    np.testing.assert_array_equal(out["b"][0], state["b"][0])
    np.testing.assert_array_equal(out["flag"], [True, False, True])


def test_per_cost_resolution():
    names = ("a", "b", "c")
    np.testing.assert_array_equal(learner_lib.per_cost({"a": 2.0, "z": 9.0}, 1.0, names),
                                  [2, 1, 1])
    np.testing.assert_array_equal(learner_lib.per_cost(0.5, 1.0, names), [0.5] * 3)
    np.testing.assert_array_equal(learner_lib.per_cost((1, 2, 3), 0.0, names), [1, 2, 3])
    with pytest.raises(ValueError, match="3 costs"):
        learner_lib.per_cost((1, 2), 0.0, names)


# --------------------------------------------------------------------------------------
# toy env protocol


def test_toy_env_protocol():
    cfg = default_config()
    env = ToyEnv(cfg)
    params = env.default_params()
    reset = jax.jit(env.reset)
    state = reset(params, jax.random.PRNGKey(0))
    for k, (shape, dtype) in env.observation_spec.items():
        assert state.obs[k].shape == tuple(shape), k
        assert state.obs[k].dtype == dtype, k
    assert state.cost.shape == (len(env.cost_names),)
    step = jax.jit(env.step)
    # standing still: time-out after episode_length steps (truncated), no termination
    for t in range(cfg.episode_length):
        assert float(state.done) == 0.0
        state = step(params, state, jnp.zeros(2))
    assert float(state.done) == 1.0 and float(state.truncated) == 1.0
    # walking straight to the goal: passes the hazard (cost), terminates with success
    state = reset(params, jax.random.PRNGKey(1))
    hazard = 0.0
    for _ in range(cfg.episode_length):
        state = step(params, state, jnp.array([1.0, 0.0]))
        hazard += float(state.cost[0])
        if float(state.done):
            break
    assert float(state.done) == 1.0 and float(state.truncated) == 0.0
    assert float(state.metrics["success"]) == 1.0 and hazard >= 5
    assert set(state.metrics) >= {"success", "cost/hazard", "cost/wall"}
    # leaving the arena terminates (not a time-out)
    state = reset(params, jax.random.PRNGKey(2))
    for _ in range(cfg.episode_length):
        state = step(params, state, jnp.array([0.0, 1.0]))
        if float(state.done):
            break
    assert float(state.done) == 1.0 and float(state.truncated) == 0.0
    assert float(state.metrics["success"]) == 0.0


def test_toy_hazard_jitter_moves_the_disc_per_episode():
    """Each reset draws the disc's centre within the jitter box; the LiDAR ring, the
    privileged offset and the hazard cost all follow that centre; no jitter: fixed."""
    cfg = default_config()
    cfg.hazard_jitter = (0.1, 0.5)
    env = ToyEnv(cfg)
    params = env.default_params()
    states = jax.vmap(env.reset, in_axes=(None, 0))(params, jax.random.split(
        jax.random.PRNGKey(0), 64))
    shift = np.asarray(states.hazard - params.hazard_center)
    assert np.all(np.abs(shift[:, 0]) <= 0.1) and np.all(np.abs(shift[:, 1]) <= 0.5)
    assert shift[:, 1].std() > 0.2  # spread over the box, not a constant
    hz, pos = np.asarray(states.hazard), np.asarray(states.pos)
    np.testing.assert_allclose(np.asarray(states.obs["privileged"][:, :2]), hz - pos,
                               rtol=0, atol=1e-6)
    pts = np.asarray(states.obs["lidar"][:, :, :2]) + pos[:, None]  # back to the world frame
    valid = np.asarray(states.obs["lidar_mask"])
    radius = np.linalg.norm(pts - hz[:, None], axis=-1)
    np.testing.assert_allclose(radius[valid], float(params.hazard_radius), atol=1e-5)
    # the cost follows the episode's centre: an agent placed there is in the hazard
    inside = jax.vmap(lambda s: env.step(params, s.replace(pos=s.hazard), jnp.zeros(2)))(states)
    assert np.all(np.asarray(inside.cost[:, 0]) == 1.0)
    fixed = jax.vmap(env.reset, in_axes=(None, 0))(
        params, jax.random.split(jax.random.PRNGKey(0), 4))
    base = jax.vmap(ToyEnv(default_config()).reset, in_axes=(None, 0))(
        params, jax.random.split(jax.random.PRNGKey(0), 4))
    np.testing.assert_array_equal(np.asarray(base.hazard),
                                  np.tile(np.asarray(params.hazard_center), (4, 1)))
    np.testing.assert_array_equal(np.asarray(base.pos), np.asarray(fixed.pos))  # same starts
    with pytest.raises(ValueError, match="hazard_jitter"):
        ToyEnv(dict(hazard_jitter=(0.1, -0.1)))


def test_toy_env_vmaps_and_lidar_mask():
    env = ToyEnv()
    params = env.default_params()
    states = jax.jit(jax.vmap(env.reset, in_axes=(None, 0)))(params, jax.random.split(
        jax.random.PRNGKey(0), 4))
    assert states.obs["lidar"].shape == (4,) + env.observation_spec["lidar"][0]
    # padding rows are never valid
    assert not bool(jnp.any(states.obs["lidar_mask"][:, env.num_points:]))
    states = jax.jit(jax.vmap(env.step, in_axes=(None, 0, 0)))(params, states, jnp.ones((4, 2)))
    assert states.reward.shape == (4,) and states.cost.shape == (4, 2)


def test_raise_action_std_floors_the_log_std_only():
    # train.init_std_floor: stds below the floor become the floor, the others and every
    # other parameter stay; the count is of those raised (one equal to it is not).
    from shc.agents.networks import raise_action_std

    actor = {"out": {"bias": np.ones(2, np.float32)}}
    params = {"log_std": np.log(np.float32([0.1, 0.5, 0.9])).astype(np.float32), "actor": actor}
    out, raised = raise_action_std(params, 0.5)
    np.testing.assert_allclose(np.exp(np.asarray(out["log_std"])), [0.5, 0.5, 0.9], rtol=1e-6)
    assert raised == 1 and out["actor"] is actor
    np.testing.assert_array_equal(np.asarray(params["log_std"])[1:],
                                  np.asarray(out["log_std"])[1:])
    with pytest.raises(ValueError, match="must be > 0"):
        raise_action_std(params, 0.0)
    # the policy clips log_std to [-5, 2]: a floor outside (e^-5, e^2] cannot act (it
    # counted raw entries raised while the policy's std stayed e^-5 or e^2)
    for floor in (np.exp(-6.0), 8.0):
        with pytest.raises(ValueError, match="outside the policy's std range"):
            raise_action_std(params, floor)
