"""Reward terms, the LDCBF cost, trial metrics and advantage normalization by hand.

Pure functions on small arrays (no env compile): every expected value is computed
in numpy from the term's written definition, not by calling the code under test.
"""

import dataclasses

import jax.numpy as jnp
import numpy as np
import pytest

from conftest import step_quantities
from shc import metrics
from shc.agents import losses
from shc.envs import rewards

SETTINGS = rewards.RewardSettings()
NU = 29
DT = 0.02

_quantities = step_quantities


def _term(name, q, p=SETTINGS):
    return float(getattr(rewards, name)(q, p))


# ------------------------------------------------------------------ gait reward terms
def test_feet_air_time_counts_touchdowns_only_and_only_under_a_command():
    """sum over touchdown feet of (air time - target), 0 at a zero command (by hand)."""
    air = np.array([0.5, 0.2])
    walk = [0.5, 0.0, 0.0]
    one = _quantities(command=walk, feet_air_time=air, foot_first_contact=[True, False])
    assert _term("feet_air_time", one) == pytest.approx(0.5 - 0.3)  # the other foot: no
    both = _quantities(command=walk, feet_air_time=air, foot_first_contact=[True, True])
    assert _term("feet_air_time", both) == pytest.approx((0.5 - 0.3) + (0.2 - 0.3))
    none = _quantities(command=walk, feet_air_time=air, foot_first_contact=[False, False])
    assert _term("feet_air_time", none) == 0.0
    p = dataclasses.replace(SETTINGS, air_time_target=0.4)
    assert _term("feet_air_time", both, p) == pytest.approx((0.5 - 0.4) + (0.2 - 0.4))
    # A turn-in-place command (|cmd| = 0.5 > 0.1) counts as moving.
    turn = _quantities(command=[0.0, 0.0, 0.5], feet_air_time=air,
                       foot_first_contact=[True, False])
    assert _term("feet_air_time", turn) == pytest.approx(0.2)
    # Zero (or below-threshold) command: no air-time reward at all.
    for cmd in ([0.0, 0.0, 0.0], [0.05, 0.05, 0.0]):
        still = _quantities(command=cmd, feet_air_time=air, foot_first_contact=[True, True])
        assert _term("feet_air_time", still) == 0.0


def test_feet_slip_counts_stance_feet_only():
    """sum over feet in contact of |v_xy|^2: 0.3^2 + 0.4^2 = 0.25 for the stance foot."""
    v = np.array([[0.3, 0.4], [1.0, 2.0]])
    q = _quantities(foot_vel_xy=v, foot_contact=[True, False])
    assert _term("feet_slip", q) == pytest.approx(0.25)
    q = _quantities(foot_vel_xy=v, foot_contact=[True, True])
    assert _term("feet_slip", q) == pytest.approx(0.25 + 5.0)
    q = _quantities(foot_vel_xy=v, foot_contact=[False, False])  # both feet swinging
    assert _term("feet_slip", q) == 0.0


def test_stand_still_penalizes_motion_only_at_a_zero_command():
    """sum |q - q0| (L1, by hand) at a zero command; 0 while a command is given."""
    q0 = np.linspace(-0.3, 0.3, NU)
    dq = np.zeros(NU)
    dq[[2, 5, 11]] = [0.1, -0.2, 0.3]
    still = _quantities(qpos=q0 + dq, default_qpos=q0)
    assert _term("stand_still", still) == pytest.approx(0.6, rel=1e-5)
    at_rest = _quantities(qpos=q0, default_qpos=q0)
    assert _term("stand_still", at_rest) == 0.0
    moving = _quantities(qpos=q0 + dq, default_qpos=q0, command=[0.5, 0.0, 0.0])
    assert _term("stand_still", moving) == 0.0


def test_pose_uses_the_per_joint_weights():
    """sum w_i (q_i - q0_i)^2 with pose_weights (by hand); unweighted without them."""
    w = np.ones(NU)
    w[0], w[1] = 2.0, 0.5
    dq = np.zeros(NU)
    dq[[0, 1, 2]] = [0.1, 0.2, -0.3]
    q0 = np.full(NU, 0.1)
    q = _quantities(qpos=q0 + dq, default_qpos=q0)
    p = dataclasses.replace(SETTINGS, pose_weights=tuple(w))
    assert _term("pose", q, p) == pytest.approx(2.0 * 0.01 + 0.5 * 0.04 + 0.09, rel=1e-5)
    assert _term("pose", q) == pytest.approx(0.01 + 0.04 + 0.09, rel=1e-5)


def test_dof_pos_limits_is_the_overshoot_of_the_soft_range():
    """Overshoot beyond mid +- soft * half-range, asymmetric range and soft 0.9 (by hand)."""
    lower, upper = -np.ones(NU), np.ones(NU)
    lower[3], upper[3] = 0.0, 2.0  # mid 1, half 1
    qpos = np.zeros(NU)
    qpos[0] = 0.97   # default soft 0.95: 0.02 over
    qpos[1] = -1.2   # 0.25 under (beyond the hard limit too)
    qpos[2] = 0.9    # inside: 0
    qpos[3] = 0.0    # soft range [0.05, 1.95]: 0.05 under
    q = _quantities(qpos=qpos, joint_lower=lower, joint_upper=upper)
    assert _term("dof_pos_limits", q) == pytest.approx(0.02 + 0.25 + 0.05, rel=1e-5)
    # soft 0.9: [-0.9, 0.9] and [0.1, 1.9] -> 0.07 + 0.3 + 0 + 0.1
    p = dataclasses.replace(SETTINGS, soft_limit=0.9)
    assert _term("dof_pos_limits", q, p) == pytest.approx(0.07 + 0.3 + 0.1, rel=1e-5)
    assert _term("dof_pos_limits", _quantities()) == 0.0


def test_base_height_ang_vel_xy_and_lin_vel_z_by_hand():
    """(h - target)^2, w_x^2 + w_y^2 (not w_z), world-frame v_z^2 (not body frame)."""
    q = _quantities(base_height=0.6, base_ang_vel=[0.3, -0.4, 5.0],
                    base_vel_world=[1.0, 2.0, 0.3], base_lin_vel=[0.0, 0.0, 0.7])
    assert _term("base_height", q) == pytest.approx((0.6 - 0.75) ** 2, rel=1e-5)
    p = dataclasses.replace(SETTINGS, base_height_target=0.7)
    assert _term("base_height", q, p) == pytest.approx(0.01, rel=1e-5)
    assert _term("ang_vel_xy", q) == pytest.approx(0.25, rel=1e-5)
    assert _term("lin_vel_z", q) == pytest.approx(0.09, rel=1e-5)


def test_squared_effort_terms_by_hand():
    """torques, dof_vel, dof_acc, link_collision: sums of squares (not of |x|)."""
    x = np.zeros(NU)
    x[[0, 7, 28]] = [3.0, -4.0, 0.5]  # sum of squares 25.25, of |x| 7.5
    assert _term("torques", _quantities(torques=x)) == pytest.approx(25.25, rel=1e-6)
    assert _term("dof_vel", _quantities(qvel=2 * x)) == pytest.approx(4 * 25.25, rel=1e-6)
    assert _term("dof_acc", _quantities(qacc=-x)) == pytest.approx(25.25, rel=1e-6)
    f = np.zeros((27, 2))
    f[4], f[20] = [3.0, 4.0], [-1.0, 2.0]  # |f|^2: 25 + 5
    assert _term("link_collision", _quantities(link_force_xy=f)) == pytest.approx(30.0)


# ------------------------------------------------------------------ comfort and CBF
def test_tangential_avoidance_at_45_degrees():
    """1 - max(0, v_hat . -eta): 1 - cos 45 deg whatever the speed; 1 when leaving or far."""
    eta = np.array([-1.0, 0.0, 0.0])  # the obstacle is at +x
    for speed in (0.5, 2.0):
        v = speed * np.array([1.0, 1.0, 0.0]) / np.sqrt(2.0)
        q = _quantities(d_obs=1.0, eta=eta, base_vel_world=v)
        assert _term("tangential_avoidance", q) == pytest.approx(1.0 - np.cos(np.pi / 4),
                                                                 abs=1e-6)
    # 135 deg (moving away at an angle): no head-on component.
    q = _quantities(d_obs=1.0, eta=eta, base_vel_world=[-1.0, 1.0, 0.0])
    assert _term("tangential_avoidance", q) == pytest.approx(1.0)
    # Beyond comfort_range (1.5 m): the obstacle-free value 1.
    q = _quantities(d_obs=2.0, eta=eta, base_vel_world=[1.0, 1.0, 0.0])
    assert _term("tangential_avoidance", q) == 1.0


def test_tangential_avoidance_fades_in_below_tangential_v0():
    """Head-on at speed s: 1 - min(1, s / v0) (v0 = 0.1 m/s), continuous at standstill
    (the bare unit vector made it 1 at 0 m/s and 0 at 1e-5 m/s); v0 = 0: the paper's."""
    eta = np.array([-1.0, 0.0, 0.0])
    assert SETTINGS.tangential_v0 == 0.1
    for speed, want in ((0.0, 1.0), (1e-5, 1.0 - 1e-4), (0.05, 0.5), (0.1, 0.0), (0.8, 0.0)):
        q = _quantities(d_obs=1.0, eta=eta, base_vel_world=[speed, 0.0, 0.0])
        assert _term("tangential_avoidance", q) == pytest.approx(want, abs=1e-6), speed
    bare = dataclasses.replace(SETTINGS, tangential_v0=0.0)
    q = _quantities(d_obs=1.0, eta=eta, base_vel_world=[1e-5, 0.0, 0.0])
    assert _term("tangential_avoidance", q, bare) == pytest.approx(0.0, abs=1e-6)


def test_cbf_cost_with_its_own_d_min_gamma_and_dt():
    """C_D = max(0, -(gamma h_D + dt eta.u)) / dt with h_D = D_obs - D_min (README)."""
    p = dataclasses.replace(SETTINGS, cbf_d_min=0.5, d_safe=0.8, cbf_gamma=0.1, ctrl_dt=0.01)
    eta = np.array([-1.0, 0.0, 0.0])

    def by_hand(d, u):
        g = p.cbf_gamma * (d - p.cbf_d_min) + p.ctrl_dt * float(eta @ np.asarray(u))
        return max(0.0, -g) / p.ctrl_dt

    # Closing in at 3 m/s from 0.7 m: G_D/dt = 0.1 * 0.2 / 0.01 - 3 = -1 -> cost 1.
    for d, u, want in ((0.7, [3.0, 0.0, 0.0], 1.0), (0.7, [1.0, 0.0, 0.0], 0.0),
                       (0.6, [2.0, 1.0, 0.0], 1.0), (0.45, [0.0, 0.0, 0.0], 0.5)):
        assert by_hand(d, u) == pytest.approx(want)
        q = _quantities(d_obs=d, eta=eta, rel_vel=u)
        assert float(rewards.cost_cbf(q, p)) == pytest.approx(want, abs=1e-5), (d, u)
    # No obstacle (D_obs = FAR): no cost even when "closing in".
    q = _quantities(eta=eta, rel_vel=[50.0, 0.0, 0.0])
    assert float(rewards.cost_cbf(q, p)) == 0.0


# ------------------------------------------------------------------ trial metrics
def test_jerk_rms_of_a_cubic_and_a_quadratic_velocity():
    """v = c t^3: second difference / dt^2 = 6 c t at the middle sample, exactly;
    v = 3 c t^2 (position c t^3): jerk 6 c."""
    c, T = 2.0, 40
    t = np.arange(T) * DT
    zeros = np.zeros(T)
    alive = np.ones(T, bool)
    vel = np.stack([c * t ** 3, zeros, zeros], -1)
    want = np.sqrt(np.mean((6 * c * t[1:-1]) ** 2))
    assert float(metrics.jerk_rms(vel, alive, DT)) == pytest.approx(want, rel=1e-3)
    vel = np.stack([zeros, 3 * c * t ** 2, zeros], -1)
    assert float(metrics.jerk_rms(vel, alive, DT)) == pytest.approx(6 * c, rel=1e-3)
    # Only triples of running steps count: 10 running steps, garbage after them.
    alive = np.arange(T) < 10
    vel[10:] = 1e3
    assert float(metrics.jerk_rms(vel, alive, DT)) == pytest.approx(6 * c, rel=1e-3)
    assert float(metrics.jerk_rms(vel, np.arange(T) < 2, DT)) == 0.0  # too few steps


def test_accel_rms_ignores_the_steps_after_the_end():
    """RMS of |dv/dt| over pairs of running steps only (hand values, padding garbage)."""
    T, n = 12, 5
    vel = np.zeros((T, 3))
    vel[:n, 0] = 0.04 * np.arange(n)      # 2 m/s^2 along x
    vel[:n, 1] = -0.02 * np.arange(n)     # -1 m/s^2 along y
    vel[n:] = [7.0, -3.0, 9.0]            # after the end: ignored
    alive = np.arange(T) < n
    assert float(metrics.accel_rms(vel, alive, DT)) == pytest.approx(np.sqrt(5.0), rel=1e-4)
    # Accelerations 1, 1, 3 m/s^2 on three pairs: RMS sqrt(11 / 3).
    vel = np.zeros((T, 3))
    vel[1:4, 2] = [0.02, 0.04, 0.10]
    vel[4:, 2] = -50.0
    assert float(metrics.accel_rms(vel, np.arange(T) < 4, DT)) == pytest.approx(
        np.sqrt(11.0 / 3.0), rel=1e-4)
    assert float(metrics.accel_rms(vel, np.arange(T) < 1, DT)) == 0.0


def test_outcome_with_a_divergence():
    """Priorities collision > fall > diverged > timeout; a diverged trial never succeeds."""
    alive = np.array([1, 1, 1, 1, 0], bool)
    z = np.zeros(5, bool)
    at = lambda i: np.arange(5) == i  # noqa: E731
    cases = [  # (reached, collision, fall, diverged) -> the one outcome
        ((at(3), z, z, at(2)), "diverged"),      # diverged before "reaching": no success
        ((at(1), z, z, at(3)), "diverged"),      # reached, then NaN: still not a success
        ((z, z, at(2), at(2)), "fall"),
        ((at(3), z, at(1), at(2)), "fall"),
        ((at(3), at(1), at(2), at(2)), "collision"),
        ((z, z, z, at(1)), "diverged"),          # not a timeout
        ((z, z, z, z), "timeout"),
        ((at(2), z, z, at(4)), "success"),       # NaN after the end does not count
        ((z, z, z, at(4)), "timeout"),
    ]
    for (reached, col, fall, div), want in cases:
        o = {k: bool(v) for k, v in metrics.outcome(alive, reached, col, fall, div).items()}
        assert set(o) == set(metrics.OUTCOMES)
        assert [k for k, v in o.items() if v] == [want], (want, o)


# ------------------------------------------------------------------ losses
def test_normalize_advantages_floors_the_std():
    """std_min: a near-constant batch is divided by std_min; unit variance is untouched."""
    rng = np.random.default_rng(0)
    flat = 5.0 + 1e-4 * rng.standard_normal(64)
    n, mu, sigma = losses.normalize_advantages(jnp.asarray(flat, jnp.float32), std_min=0.1)
    assert float(sigma) == pytest.approx(0.1)
    assert float(mu) == pytest.approx(flat.mean(), rel=1e-6)
    np.testing.assert_allclose(n, (flat - flat.mean()) / 0.1, atol=1e-4)
    assert float(jnp.max(jnp.abs(n))) < 1e-2                 # noise stays noise
    unit = np.array([-1.0, 1.0, -1.0, 1.0, 1.0, -1.0]) + 3.0  # mean 3, population std 1
    n, mu, sigma = losses.normalize_advantages(jnp.asarray(unit, jnp.float32), std_min=0.1)
    assert float(mu) == pytest.approx(3.0) and float(sigma) == pytest.approx(1.0)
    np.testing.assert_allclose(n, unit - 3.0, rtol=1e-6)
    # Per cost: the floor applies to the near-constant cost only.
    both = np.stack([unit, flat[:6]], -1)
    _, _, sigma = losses.normalize_advantages(jnp.asarray(both, jnp.float32), cost_axis=True,
                                              std_min=0.1)
    np.testing.assert_allclose(sigma, [1.0, 0.1], rtol=1e-6)
