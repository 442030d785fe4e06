"""Chapter 7 passive decomposition: the decomposition's properties and the closed loop."""

import numpy as np
import pytest

from controllers import LawError
from controllers.passive_decomposition import PassiveDecompositionLaw
from controllers.subtasks import JointEqualisation, JointLimitAvoidance, JointTarget, Manipulability
from robots import get_robot
from robots.pair import PairRobot
from sim import SimulationError, simulate

PAIR = PairRobot(get_robot("omni"), get_robot("omni"))
LAW = PassiveDecompositionLaw(PAIR, {"Kv": 10.0, "Kp": 20.0})


def _states(count, seed):
    rng = np.random.default_rng(seed)
    lo, hi = PAIR.limits.q_min + 0.15, PAIR.limits.q_max - 0.15
    for _ in range(count):
        yield rng.uniform(lo, hi), rng.standard_normal(6)


def test_pair_is_block_diagonal_2_45():
    q, qd = next(_states(1, 0))
    M, C = PAIR.mass(q), PAIR.coriolis(q, qd)
    assert np.array_equal(M[:3, 3:], np.zeros((3, 3))) and np.array_equal(C[3:, :3], np.zeros((3, 3)))
    assert np.allclose(M[:3, :3], PAIR.master.mass(q[:3]))


def test_mbar_block_diagonal_7_7():
    for q, qd in _states(20, 1):
        d = LAW.decomposition(q, qd)
        Mb = d["M_bar"]
        assert np.abs(Mb[:3, 3:]).max() <= 1e-10 * np.abs(Mb).max()
        assert np.allclose(Mb, Mb.T, atol=1e-12 * np.abs(Mb).max())


def test_s_dot_exact():
    """S-dot against a Richardson central difference of S along the motion."""
    for q, qd in _states(10, 2):
        d = LAW.decomposition(q, qd)

        def S(h):
            return LAW.decomposition(q + h * qd, qd)["S"]

        def dS(h):
            return (S(h) - S(-h)) / (2 * h)

        fd = (4 * dS(1e-4) - dS(2e-4)) / 3
        assert np.abs(d["S_dot"] - fd).max() <= 1e-7 * max(1.0, np.abs(fd).max())


def _forces(t):
    """Section 7.4: tau_f1 = 1e-3 [sin, cos, sin](2 pi t), tau_f2 = 1e-3 [cos, sin, cos](2 pi t)."""
    s, c = np.sin(2 * np.pi * t), np.cos(2 * np.pi * t)
    return np.array([s, c, s, c, s, c]) * 1e-3


def test_shape_system_coordinates_and_locked_system_obeys_7_17():
    q0 = np.array([0.0, 0.26, -0.37, 0.15, 0.45, -0.2])  # slave away from the master
    res = simulate(PAIR, LAW, q0, duration=3.0, dt=1e-3, reference=lambda t: _forces(t)[None, :],
                   tau_ext=lambda t, q, qd: _forces(t))
    xE = np.linalg.norm(res.diag["xE"], axis=1)
    assert xE[0] > 0.02
    # x_E = x1 - x2 -> 0 (7.14)-(7.15): (7.14) with K_p/K_v = 2 /s decays like exp(-2 t)
    assert xE[-1] < 5e-3 * xE[0]
    assert xE[1500] < 0.1 * xE[0]
    assert res.diag["Mbar_offdiag"].max() < 1e-10
    # (7.17): M_L xdd_L + C_L xd_L = tau_fL along the run (xdd_L by central differences)
    dt = res.t[1] - res.t[0]
    xdL = res.diag["xdot_L"]
    xddL = (xdL[2:] - xdL[:-2]) / (2 * dt)
    worst = 0.0
    for k in range(200, len(res.t) - 2, 50):
        d = LAW.decomposition(res.q[k + 1], res.qd[k + 1])
        lhs = d["M_bar"][:3, :3] @ xddL[k] + d["C_bar"][:3, :3] @ xdL[k + 1]
        rhs = res.diag["tau_fL"][k + 1]
        worst = max(worst, np.abs(lhs - rhs).max() / max(np.abs(rhs).max(), 1e-6))
    assert worst < 0.02


def test_needs_a_non_redundant_master():
    with pytest.raises(ValueError, match="non-redundant master"):
        PassiveDecompositionLaw(PairRobot(get_robot("planar_rrr"), get_robot("omni_2d")))
    with pytest.raises(TypeError):
        PassiveDecompositionLaw(get_robot("omni"))


# -- Chapter 8: a redundant slave -------------------------------------------------------------
PAIR8 = PairRobot(get_robot("omni_2d"), get_robot("planar_rrr"))


def _slave_near(x_target, guess=(0.0, 1.57, 1.57)):
    from scipy.optimize import least_squares

    s = PAIR8.slave
    return least_squares(lambda q: s.fk(q) - x_target, guess, bounds=(s.limits.q_min, s.limits.q_max)).x


def test_ch8_mbar_block_diagonal_8_8():
    law = PassiveDecompositionLaw(PAIR8, {"Kv": [15.0, 10.0], "Kp": [7.5, 5.0]})
    rng = np.random.default_rng(5)
    for _ in range(10):
        q = np.concatenate([rng.uniform([0.2, 0.1], [1.2, 0.9]), rng.uniform([-1, 0.5, 0.5], [1, 2, 2])])
        Mb = law.decomposition(q, rng.standard_normal(5))["M_bar"]
        assert Mb.shape == (4, 4)
        assert np.abs(Mb[:2, 2:]).max() <= 1e-10 * np.abs(Mb).max()


def test_ch8_null_space_projectors():
    """(8.19)'s Moore-Penrose projector moves the slave's end-effector; the dynamically
    consistent one does not (J_2 M_2^-1 P tau = 0)."""
    rng = np.random.default_rng(6)
    for projector, expect_zero in (("dynamic", True), ("thesis", False)):
        law = PassiveDecompositionLaw(PAIR8, projector=projector)
        worst, scale = 0.0, 0.0
        for _ in range(10):
            q = np.concatenate([rng.uniform([0.2, 0.1], [1.2, 0.9]), rng.uniform([-1, 0.5, 0.5], [1, 2, 2])])
            d = law.decomposition(q, np.zeros(5))
            tau = rng.standard_normal(3)
            acc = d["J2"] @ np.linalg.solve(d["M2"], law.null_space_projector(d) @ tau)
            worst = max(worst, np.abs(acc).max())
            scale = max(scale, np.abs(d["J2"] @ np.linalg.solve(d["M2"], tau)).max())
        if expect_zero:
            assert worst < 1e-10 * scale
        else:
            assert worst > 0.05 * scale


def test_ch8_coordination_and_subtask():
    """Omni 2-DOF master at [0.55, 0.43] (Section 8.4), slave 2 cm away in task space:
    x_E -> 0 while g = (theta_2.2 - theta_2.3)^2 decreases under tau_null."""
    q1 = np.array([0.55, 0.43])
    x1 = PAIR8.master.fk(q1)
    q2 = _slave_near(x1 + np.array([0.02, -0.01]), guess=(0.3, 1.2, 0.4))
    law = PassiveDecompositionLaw(PAIR8, {"Kv": [15.0, 10.0], "Kp": [7.5, 5.0], "K_null": 1.2})
    res = simulate(PAIR8, law, np.concatenate([q1, q2]), duration=4.0, dt=1e-3,
                   reference=lambda t: np.zeros((1, 5)))
    xE = np.linalg.norm(res.diag["xE"], axis=1)
    g = (res.q[:, 3] - res.q[:, 4]) ** 2
    # (8.15) with K_p/K_v = 0.5 /s: x_E decays like exp(-0.5 t), 0.135 after 4 s
    assert xE[0] > 0.02 and xE[-1] < 0.2 * xE[0] and xE[2000] < 0.5 * xE[0]
    assert g[-1] < 0.5 * g[0]


@pytest.mark.parametrize("name", ["omni_2d", "omni"])
def test_force_observer_converges_to_a_constant_force(name):
    """(8.21)-(8.24): a constant force pushing on the arm (held by a PD with gravity
    compensation) is estimated to 1 % within 2 s, with the thesis's gains K_f = 10 diag(5, 4),
    K_l = 0.5 diag(5, 4) (the Omni 3-DOF uses 50 on its first joint)."""
    from controllers import JointPD
    from controllers.force_observer import ObservedLaw

    r = get_robot(name)
    kf = [50.0, 40.0] if r.n == 2 else [50.0, 50.0, 40.0]
    kl = [2.5, 2.0] if r.n == 2 else [2.5, 2.5, 2.0]
    law = ObservedLaw(JointPD(r, {"Kp": 0.5, "Kd": 0.02}), {"Kf": kf, "Kl": kl})
    f = np.array([0.02, -0.015, 0.01])[: r.n]  # [N m] at the joints
    res = simulate(r, law, r.home, duration=3.0, dt=1e-3, tau_ext=lambda t, q, qd: f)
    est = res.diag["tau_f_hat"]
    k2 = np.searchsorted(res.t, 2.0)
    assert np.abs(est[k2:] - f).max() < 0.01 * np.abs(f).max()
    assert np.abs(est[5] - f).max() > 0.1 * np.abs(f).max()  # it did have to converge


@pytest.mark.parametrize("name", ["omni_2d", "omni_urdf"])
def test_the_force_observer_kernel_is_8_22_to_8_24(name):
    """controllers.force_observer_kernel, the arithmetic the Python observer and the compiled
    tick share: against (8.22)-(8.24) written out in NumPy at a random state, on a closed-form
    arm and on a URDF arm (pinocchio's model terms)."""
    from controllers.force_observer import ForceObserver

    r = get_robot(name)
    n = r.n
    rng = np.random.default_rng(7)
    kf, kl = rng.uniform(1.0, 50.0, n), rng.uniform(0.1, 5.0, n)
    obs = ForceObserver(r, {"Kf": kf, "Kl": kl})
    q, qd, tau = r.home + rng.uniform(-0.2, 0.2, n), rng.uniform(-1.0, 1.0, n), rng.uniform(-0.05, 0.05, n)
    w = rng.uniform(-0.5, 0.5, 3 * n)
    ef = qd - w[:n]  # (8.23)
    th = (kf + 1.0) * (ef + w[n : 2 * n]) + kl * w[2 * n :]  # (8.24)
    model = np.linalg.solve(r.mass(q), tau - r.coriolis(q, qd) @ qd - r.gravity(q) - r.friction(qd))
    want = np.concatenate([model + th, ef, np.tanh(ef)])  # (8.22) and the integrands
    np.testing.assert_allclose(obs.derivative(q, qd, tau, w), want, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(obs.estimate(q, qd, w), r.mass(q) @ th, rtol=1e-12, atol=1e-15)


def test_damped_null_space_with_the_dynamic_projector():
    """With the dynamically consistent projector and no null-space damping the slave's
    self-motion runs away (the finding reported on (8.20)); D_null > 0 (not in the thesis)
    keeps it bounded, g still decreases, and the end-effector acceleration from tau_null is
    zero to rounding."""
    q1 = np.array([0.55, 0.43])
    q0 = np.concatenate([q1, _slave_near(PAIR8.master.fk(q1), guess=(0.3, 1.2, 0.4))])
    peak = {}
    for D in (0.0, 0.2):
        law = PassiveDecompositionLaw(PAIR8, {"Kv": [15.0, 10.0], "Kp": [7.5, 5.0], "K_null": 1.2, "D_null": D},
                                      projector="dynamic")
        try:
            res = simulate(PAIR8, law, q0, duration=6.0, dt=1e-3, reference=lambda t: np.zeros((1, 5)))
        except SimulationError as exc:  # the undamped run may blow up
            res = exc.result
        peak[D] = np.abs(res.qd[:, 2:]).max()
        if D > 0:
            g = (res.q[:, 3] - res.q[:, 4]) ** 2
            assert g[-1] < 0.2 * g[0]
            q, qd = res.q[-1], res.qd[-1]
            d = law.decomposition(q, qd)
            out = law.compute(0.0, q, qd, np.zeros((1, 5)), np.zeros(0))
            acc = d["J2"] @ np.linalg.solve(d["M2"], out.diag["tau_null"])
            assert np.abs(acc).max() < 1e-9 * max(1e-12, np.abs(d["J2"] @ np.linalg.solve(d["M2"], np.ones(3))).max())
    assert peak[0.0] > 10.0 and peak[0.2] < 0.5


@pytest.mark.parametrize("sub", [JointTarget(2, 0.0), Manipulability(0.1)])
def test_the_chapter_8_null_space_control_refuses_a_sub_task_that_is_not_a_cost(sub):
    """(8.20) descends grad g, so g must have a minimum: a residual (joint_target: a constant
    gradient, which would drive the joint without end) or a measure to raise (manipulability)
    is refused, naming the sub-task and what is allowed; the squared costs are taken."""
    with pytest.raises(LawError, match=rf"subtask = '{sub.key}'.*allowed: joint_equalisation, joint_limits"):
        PassiveDecompositionLaw(PAIR8, subtask=sub)
    for ok in (JointEqualisation(1, 2), JointLimitAvoidance()):
        assert PassiveDecompositionLaw(PAIR8, subtask=ok).subtask is ok
