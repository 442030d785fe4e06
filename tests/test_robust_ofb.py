"""Chapter 5 (robust, uncertain Jacobian) and Chapter 6 (output feedback) laws and scenarios."""

import numpy as np
import pytest

import scenarios
from controllers.output_feedback import OutputFeedbackLaw, sdu
from controllers.robust import RobustLaw
from controllers.trajectories import thesis_5_39
from robots import get_robot
from sim import simulate


def test_sdu_decomposition():
    rng = np.random.default_rng(0)
    for _ in range(20):
        A = rng.standard_normal((3, 3)) + 0.5 * np.eye(3)
        S, D, U = sdu(A)
        assert np.allclose(S @ D @ U, A, atol=1e-12)
        assert np.allclose(S, S.T) and np.linalg.eigvalsh(S).min() > 0
        assert np.allclose(np.abs(np.diag(D)), 1.0) and np.allclose(D, np.diag(np.diag(D)))
        assert np.allclose(np.diag(U), 1.0) and np.allclose(np.tril(U, -1), 0.0, atol=1e-12)
    with pytest.raises(ValueError, match="leading principal minors"):
        sdu(np.array([[0.0, 1.0], [1.0, 0.0]]))


def test_robust_law_starts_at_zero_torque_and_projects():
    r = get_robot("omni")
    law = RobustLaw(r, {"alpha": [40.0, 30.0, 20.0], "K": [0.12, 0.03, 0.02], "Gamma_j": 2000.0},
                    phi_j0=[0.1, 0.1], phi_j_min=[0.095, 0.095], phi_j_max=[0.105, 0.105])
    tr = thesis_5_39()
    q0 = np.array([0.0, 0.58, 0.36])
    z0 = law.initial_state(q0, np.zeros(3), tr(0.0))
    out = law.compute(0.0, q0, np.zeros(3), tr(0.0), z0)
    assert np.allclose(out.tau, 0.0, atol=1e-15)  # tau(0) = 0 by the r(0) term of (5.14)
    dt = 1e-3
    res = simulate(r, law, q0, duration=5.0, dt=dt, reference=tr)
    phi = res.z[:, 6:8]
    # a fixed step can cross a bound by at most one step of the largest update seen
    mu = np.array([2000.0 * r.velocity_regressor(q, qd).T @ e for q, qd, e in zip(res.q, res.qd, res.diag["e"], strict=True)])
    slack = 3 * dt * np.abs(mu).max()
    assert phi.min() >= 0.095 - slack and phi.max() <= 0.105 + slack
    at_bound = np.isclose(phi[-1], 0.095, atol=slack) | np.isclose(phi[-1], 0.105, atol=slack)
    assert np.any(at_bound)  # the update pushed an estimate onto a bound, where it stays
    assert slack < 0.005


def test_projection_rule_5_18():
    """At a bound the update is stopped only when it points outward."""
    r = get_robot("omni")
    law = RobustLaw(r, {"Gamma_j": 1.0}, phi_j0=[0.1, 0.1], phi_j_min=[0.05, 0.05], phi_j_max=[0.1, 0.25])
    q, qd = np.array([0.1, 0.6, 0.3]), np.array([0.5, -0.4, 0.3])
    ref = thesis_5_39()(1.0)
    z = law.initial_state(q, qd, ref)
    mu = r.velocity_regressor(q, qd).T @ (ref[0] - r.fk(q))
    out = law.compute(1.0, q, qd, ref, z)
    dphi = out.zdot[6:8]
    # phi_hat_1 = 0.1 sits at its upper bound: blocked if mu_1 > 0, free otherwise; phi_hat_2 free
    assert dphi[0] == (0.0 if mu[0] > 0 else pytest.approx(mu[0]))
    assert dphi[1] == pytest.approx(mu[1])
    z2 = z.copy()
    z2[6] = 0.05  # now at the lower bound: blocked if mu_1 < 0
    d2 = law.compute(1.0, q, qd, ref, z2).zdot[6]
    assert d2 == (0.0 if mu[0] < 0 else pytest.approx(mu[0]))


def test_robust_gain_conditions_are_reported():
    r = get_robot("omni")
    gc = RobustLaw(r, {"alpha": [40.0, 30.0, 20.0], "Gamma": 0.1}, phi_j_min=[0.05, 0.05], phi_j_max=[0.25, 0.25]).gain_conditions()
    assert 0.1 < gc["xi_J_hat"] < 1.0  # ||J_hat||_inf of a 0.1-0.5 m arm
    assert gc["5.22"]["holds"] is True
    assert gc["5.23"]["holds"] == (0.1 > gc["xi_J_hat"] / 2)
    assert "not evaluable" in gc["5.21"]


@pytest.mark.parametrize("name, kw", [("omni", {}), ("ur5", {"pose": True})])
def test_the_gain_conditions_xi_is_the_largest_norm_over_every_corner(name, kw):
    """xi of (5.22)-(5.23) from the affine form J_hat = J_0 + sum_k phi_k B_k equals the
    maximum of ||J_hat(q; c)||_inf over every corner c of the projection box, each Jacobian
    evaluated directly (the same seeded samples)."""
    r = get_robot(name, **kw)
    law = RobustLaw(r, {"alpha": 40.0, "Gamma": 0.1})
    rng = np.random.default_rng(0)
    qs = rng.uniform(r.limits.q_min, r.limits.q_max, (30, r.n))
    corners = np.array(np.meshgrid(*[[a, b] for a, b in zip(law.lo, law.hi, strict=True)])).reshape(law.pk, -1).T
    direct = max(np.abs(r.jacobian(q, phi_kin=c)).sum(axis=1).max() for q in qs for c in corners)
    assert law.gain_conditions(samples=30)["xi_J_hat"] == pytest.approx(direct, rel=1e-12)


@pytest.mark.parametrize("kw", [{"pose": True}, {}, {"axes": "xz"}])
def test_a_urdf_arms_jacobian_is_affine_in_its_link_lengths(kw):
    """UrdfRobot.jacobian_lengths: J_0 + sum_k l_k B_k is the Jacobian of the arm with lengths
    l (robots/urdf.py, J_v column j = z_j x (p - p_j)) at random states and lengths, to 1e-12;
    J_0's position rows are zero."""
    r = get_robot("panda", **kw)
    rng = np.random.default_rng(1)
    for _ in range(10):
        q = rng.uniform(r.limits.q_min, r.limits.q_max)
        lengths = r.phi_kin * rng.uniform(0.5, 1.5, len(r.kin_names))
        J0, B = r.jacobian_lengths(q)
        assert B.shape == (len(r.kin_names), r.m, r.n)
        np.testing.assert_allclose(J0 + np.tensordot(lengths, B, axes=1), r.jacobian(q, phi_kin=lengths), atol=1e-12)
        np.testing.assert_array_equal(J0[:3] if r.pose else J0, 0.0)


def test_robust_rejects_bad_bounds():
    with pytest.raises(ValueError, match="phi_j_min <= phi_j0 <= phi_j_max"):
        RobustLaw(get_robot("omni"), phi_j0=[0.3, 0.1], phi_j_min=[0.05, 0.05], phi_j_max=[0.25, 0.25])
    with pytest.raises(ValueError, match="non-redundant"):
        RobustLaw(get_robot("planar_rrr"))


def _run(sid):
    b = scenarios.build(scenarios.load(sid))
    return b, simulate(b.robot, b.law, b.q0, b.qd0, **b.sim_kwargs())


def test_ch5_scenario_tracks():
    _, res = _run("ch5-robust")
    e = np.linalg.norm(res.diag["e"], axis=1)
    assert e[-1] < 1e-4 and e[-1] < 0.05 * e.max()  # e -> 0 (5.20): 1.2e-5 of an e_max of 1.4e-3 seen
    phi = res.z[:, 6:8]
    assert phi.min() >= 0.05 - 1e-3 and phi.max() <= 0.25 + 1e-3  # projection bounds kept
    assert np.all(np.isfinite(res.tau)) and np.abs(res.tau).max() < 0.9


def test_ch6_scenario_error_bounded_and_small():
    _, res = _run("ch6-ofb")
    e = np.linalg.norm(res.diag["e"], axis=1)
    # seen: e_max 1.6e-5, 5.3e-7 over the second half, observer error 1.4e-11 after the first tenth
    assert e.max() < 2e-4  # bounded and small (Theorem 6.2.1)
    assert e[len(e) // 2 :].max() < 5e-6
    err_obs = np.linalg.norm(res.diag["e"] - res.diag["e_hat"], axis=1)
    assert err_obs[len(e) // 10 :].max() < 2e-10  # the observer follows e
    assert np.abs(res.tau).max() <= 0.4 + 1e-12
    assert np.all(res.diag["D"] == 1.0)  # D of (6.3) is I along the whole path


def test_ch6_with_gravity_bounded_near_G_over_2K():
    b, res = _run("ch6-ofb-gravity")
    e = np.linalg.norm(res.diag["e"], axis=1)
    r = b.robot
    G = np.abs(r.gravity(res.q[-1]))
    # steady state of (6.7) with D = I: K r = G with r = e_dot + 2 e ~ 2 e, so e ~ G / (2K)
    predicted = np.linalg.norm(G / (2 * np.array([4.0, 3.0])))
    assert e.max() < 0.03  # bounded (0.023 seen)
    # ... at the gravity-induced offset: the estimate neglects e-dot and the motion of G along
    # the path; 0.17 % off is seen
    assert e[-1] == pytest.approx(predicted, rel=0.01)


def test_output_feedback_needs_square_arm():
    with pytest.raises(ValueError, match="non-redundant"):
        OutputFeedbackLaw(get_robot("planar_rrr"))
