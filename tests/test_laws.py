"""Chapter 3 and 4 laws: exact time derivatives, singularity guards, gains, and the thesis's
claims along the scenario runs (convergence, Lyapunov functions, bounded estimates)."""

import numpy as np
import pytest

from controllers import GainError
from controllers import _laws as L
from controllers.extended_jacobian import ExtendedJacobianLaw
from controllers.null_space import NullSpaceLaw
from controllers.subtasks import JointTarget, LaserTracer
from controllers.trajectories import thesis_3_40, thesis_4_27
from robots import get_robot
from robots._kernels import H_CS
from sim import simulate
from teletune.scenario import load

RRR = get_robot("planar_rrr")


def _ra_exact_and_fd(ra_fn, q, qd, traj, t):
    """Complex-step r_a_dot against a Richardson central difference along the motion."""
    ref = traj(t)
    c = ra_fn(q + 1j * H_CS * qd, ref[0] + 1j * H_CS * ref[1], ref[1] + 1j * H_CS * ref[2])
    exact = c.imag / H_CS

    def ra(h):
        rr = traj(t + h)
        return ra_fn(q + h * qd + 0j, rr[0] + 0j, rr[1] + 0j).real

    def d(h):
        return (ra(h) - ra(-h)) / (2 * h)

    fd = (4 * d(1e-4) - d(2e-4)) / 3
    return c.real, exact, fd


@pytest.mark.parametrize("mode", [1, 2])
def test_ch3_ra_dot_exact(mode):
    """dr_a/dt of (3.8) by complex step equals the derivative along (qd, t) to 1e-8 relative."""
    S = np.array([JointTarget(0, 0.5).row(RRR)])
    lim = np.vstack([RRR.limits.q_min, RRR.limits.q_max])
    alpha = np.array([2.0, 2.0])
    rng = np.random.default_rng(0)
    for _ in range(10):
        q = rng.uniform([-1, 0.5, 0.5], [1, 2, 2])
        qd = rng.standard_normal(3)
        fn = lambda qq, xd, xdd: L.ch3_ra(RRR.model_id, RRR.P, qq, xd, xdd, alpha, 2.0, mode, S, lim, 1e-9)[0]  # noqa: E731
        ra, exact, fd = _ra_exact_and_fd(fn, q, qd, thesis_3_40(), 3.0)
        assert np.abs(exact - fd).max() <= 1e-8 * max(1.0, np.abs(exact).max())
        # and the real part is r_a itself
        assert np.allclose(ra, fn(q + 0j, thesis_3_40()(3.0)[0] + 0j, thesis_3_40()(3.0)[1] + 0j).real, atol=1e-15)


def test_ch4_ra_dot_exact():
    S = np.array([LaserTracer().row(RRR)])
    lim = np.vstack([RRR.limits.q_min, RRR.limits.q_max])
    alpha = np.array([3.0, 2.0, 1.0])
    rng = np.random.default_rng(1)
    for _ in range(10):
        q = rng.uniform([-1, 0.5, 0.5], [1, 2, 2])
        qd = rng.standard_normal(3)
        fn = lambda qq, xd, xdd: L.ch4_ra(RRR.model_id, RRR.P, qq, xd, xdd, alpha, S, lim)[0]  # noqa: E731
        _, exact, fd = _ra_exact_and_fd(fn, q, qd, thesis_4_27(), 2.0)
        assert np.abs(exact - fd).max() <= 1e-8 * max(1.0, np.abs(exact).max())


def test_ch3_torque_is_the_thesis_formula():
    """tau = Y phi + K_r r + J^T e - y_s J_s^T (3.9), recomputed from the robot interface."""
    law = NullSpaceLaw(RRR, {"alpha": 2.0, "Kr": 3.0, "ks": 2.0}, [JointTarget(0, 0.5)])
    q, qd = np.array([0.1, 1.4, 1.6]), np.array([0.2, -0.1, 0.05])
    ref = thesis_3_40()(2.0)
    out = law.compute(2.0, q, qd, ref, np.zeros(0))
    J = RRR.jacobian(q)
    Jp = J.T @ np.linalg.inv(J @ J.T)
    N = np.eye(3) - Jp @ J
    e = ref[0] - RRR.fk(q)
    u = ref[1] + 2.0 * e
    Js = np.array([1.0, 0, 0])
    ys = q[0] - 0.5
    w = Js @ N
    h = -N @ Js / (w @ w) * (2.0 * ys + Js @ Jp @ u)  # (3.15)
    ra = Jp @ u + N @ h
    r = ra - qd
    # r_a_dot from the law's own exact derivative is checked elsewhere; here the parts that do not need it
    assert np.allclose(out.diag["r"], r, atol=1e-13)
    assert np.allclose(out.diag["e"], e, atol=1e-15)
    Y_part = out.tau - (3.0 * r + J.T @ e - ys * Js)
    # Y phi = M ra_dot + C ra: M^-1 (Y phi - C ra) is the implied ra_dot, which must be finite and modest
    ra_dot = np.linalg.solve(RRR.mass(q), Y_part - RRR.coriolis(q, qd) @ ra)
    assert np.all(np.isfinite(ra_dot)) and np.abs(ra_dot).max() < 100


def test_ch3_singularity_guard():
    """(3.16) fails at theta3 = 0 for y_s = theta1 - 0.5 (J_s lies in the row space of J)."""
    law = NullSpaceLaw(RRR, {"alpha": 2.0, "Kr": 3.0, "ks": 2.0}, [JointTarget(0, 0.5)])
    out = law.compute(0.0, np.array([0.3, 1.0, 0.0]), np.zeros(3), thesis_3_40()(0.0), np.zeros(0))
    assert out.diag["singular"] == 1.0
    assert out.diag["js_null_sq"] < 1e-20
    assert np.all(np.isfinite(out.tau))
    ok = law.compute(0.0, np.array([0.3, 1.0, 0.5]), np.zeros(3), thesis_3_40()(0.0), np.zeros(0))
    assert ok.diag["singular"] == 0.0


def test_ch4_singular_extended_jacobian_guard():
    """Stretched arm (theta2 = theta3 = 0): J, hence J-bar, is singular."""
    law = ExtendedJacobianLaw(RRR, {}, [LaserTracer()])
    out = law.compute(0.0, np.array([0.2, 0.0, 0.0]), np.array([0.1, 0, 0]), thesis_4_27()(0.0), law.initial_state())
    assert out.diag["singular"] == 1.0
    assert np.all(np.isfinite(out.tau)) and np.all(np.isfinite(out.zdot))


def test_gain_validation_names_gain_value_and_range():
    with pytest.raises(GainError) as err:
        NullSpaceLaw(RRR, {"Kr": -1.0}, null_space="none")
    assert err.value.name == "Kr" and "[0, 1000]" in str(err.value)
    with pytest.raises(GainError, match="not allowed"):
        NullSpaceLaw(RRR, {"alpha": float("nan")}, null_space="none")
    with pytest.raises(GainError, match="valid gains") as err:
        NullSpaceLaw(RRR, {"Kp": 1.0}, null_space="none")
    assert "alpha" in str(err.value) and "Gamma" in str(err.value)
    law = NullSpaceLaw(RRR, {"Kr": [1.0, 2.0, 3.0]}, null_space="none")
    with pytest.raises(GainError):
        law.with_gains({"Kr": [1.0, 2.0]})
    assert np.array_equal(law.gains["Kr"], [1.0, 2.0, 3.0])  # unchanged after the error
    faster = law.with_gains({"Kr": 5.0})
    assert np.array_equal(faster.G[2:5], [5.0, 5.0, 5.0]) and np.array_equal(law.G[2:5], [1.0, 2.0, 3.0])


def test_gain_schema_pydantic_rejects_non_finite():
    import pydantic

    model = NullSpaceLaw(RRR, null_space="none").schema.model
    assert model(Kr=2.0).Kr == 2.0
    for bad in ({"Kr": float("inf")}, {"alpha": -1.0}, {"Kq": 1.0}):
        with pytest.raises(pydantic.ValidationError):
            model(**bad)


def test_compiled_and_python_paths_agree():
    law = NullSpaceLaw(RRR, {"alpha": 2.0, "Kr": 3.0, "ks": 2.0}, [JointTarget(0, 0.5)], adaptive=True,
                       phi_hat0=[20e-3, 2e-3, 40e-3, 20e-3, 1e-3, 10e-3, 1e-3])
    a = simulate(RRR, law, [0, 1.5, 1.5], duration=0.5, reference=thesis_3_40())
    b = simulate(RRR, law, [0, 1.5, 1.5], duration=0.5, reference=thesis_3_40(), fast=False)
    assert a.info["engine"] == "compiled" and b.info["engine"] == "python"
    assert np.allclose(a.q, b.q, atol=1e-13) and np.allclose(a.z, b.z, atol=1e-13)


# -- the thesis's claims along the scenarios ---------------------------------------------------
def _run(sid, *sets):
    sc = load(sid).with_overrides(list(sets)) if sets else load(sid)
    b = sc.build()
    return b, simulate(b["robot"], b["law"], b["q0"], b["qd0"], **b["kwargs"])


def _lyapunov(b, res, phi_true=None, gamma=None, with_ys=True):
    r = res.diag["r"]
    e = np.atleast_2d(res.diag["e"].T).T
    V = 0.5 * np.sum(e * e, axis=1)
    V += 0.5 * np.array([ri @ b["robot"].mass(q) @ ri for ri, q in zip(r, res.q, strict=True)])
    if with_ys:
        ys = np.atleast_2d(res.diag["ys"].T).T
        V += 0.5 * np.sum(ys * ys, axis=1)
    if phi_true is not None:
        pt = phi_true - res.z
        V += 0.5 * np.sum(pt * pt / gamma, axis=1)
    return V


@pytest.mark.parametrize("sid", ["ch3-emk", "ch3-emk-nullspace", "ch3-adaptive", "ch3-adaptive-nullspace"])
def test_ch3_scenarios_reproduce_section_3_4(sid):
    b, res = _run(sid)
    e = np.linalg.norm(res.diag["e"], axis=1)
    assert e[0] > 0.01  # starts off the trajectory
    assert e[-1] < 1e-5  # the task error goes to zero
    if "nullspace" in sid:
        assert abs(res.q[-1, 0] - 0.5) < 1e-4  # theta1 -> 0.5 rad (3.39)
    else:
        assert abs(res.q[-1, 0] - 0.5) > 0.05
    if b["law"].adaptive:
        assert np.abs(res.z).max() < 1.0  # estimates bounded
    # Lyapunov functions non-increasing: (3.19) exact model, (3.32) adaptive
    with_ys = "nullspace" in sid
    if b["law"].adaptive:
        V = _lyapunov(b, res, b["robot"].phi, b["law"].gains["Gamma"], with_ys)
    else:
        V = _lyapunov(b, res, with_ys=with_ys)
    assert np.diff(V).max() <= 1e-9 * V[0]
    assert V[-1] < 1e-3 * V[0] if not b["law"].adaptive else V[-1] < V[0]


def test_ch4_scenario_reproduces_section_4_5():
    _, res = _run("ch4-extended-adaptive")
    e = np.linalg.norm(res.diag["e"], axis=1)
    assert e[-1] < 1e-6 and abs(res.diag["ys"][-1]) < 1e-6  # task error and y_s -> 0
    assert abs(res.diag["ys"][0]) > 0.04
    assert np.abs(res.tau).max() <= 0.3 + 1e-15  # saturated at the arm's limit
    assert np.abs(res.z).max() < 1.0


def test_ch4_lyapunov_unsaturated():
    """(4.19) non-increasing along the thesis gains without saturation (RK4 at 20 us)."""
    b, res = _run("ch4-extended-adaptive", "options.saturate=false", "duration=0.2")
    V = _lyapunov(b, res, b["robot"].phi, b["law"].gains["Gamma"], with_ys=False)
    assert np.diff(V).max() <= 1e-7 * V[0]
    assert V[-1] < 0.5 * V[0]


def test_ch3_drives_manipulability_to_its_target():
    """The null-space controller (3.15) with y_s = w(theta) - w_d raises the RRR arm's
    manipulability by 2 % (a value on the self-motion manifold of the held end-effector
    position) while the end-effector stays put."""
    from controllers.subtasks import Manipulability, evaluate
    from controllers.trajectories import Sines

    q0 = np.array([0.3, 1.2, 0.8])
    w0 = evaluate([Manipulability(0.0)], RRR, q0)[0][0]
    law = NullSpaceLaw(RRR, {"alpha": 2.0, "Kr": 3.0, "ks": 2.0}, [Manipulability(1.02 * w0)])
    res = simulate(RRR, law, q0, duration=10.0, reference=Sines(list(RRR.fk(q0)), []))
    assert abs(res.diag["ys"][0]) == pytest.approx(0.02 * w0, rel=1e-9)
    assert abs(res.diag["ys"][-1]) < 1e-9
    assert np.linalg.norm(res.diag["e"][-1]) < 1e-9
    assert res.diag["singular"].max() == 0.0


@pytest.mark.parametrize("adaptive", [False, True])
def test_ch3_with_regressed_friction(adaptive):
    """A plant with viscous friction F_d: the exact-model law uses the full phi (friction
    included); the adaptive law estimates it with the other parameters."""
    fd = [0.002, 0.001, 0.0005]
    plant = RRR.with_friction(fd)
    law = NullSpaceLaw(plant, {"alpha": 2.0, "Kr": 3.0, "ks": 2.0}, [JointTarget(0, 0.5)], adaptive=adaptive,
                       phi_hat0=np.concatenate([RRR.phi, np.zeros(3)]) if adaptive else None)
    assert law.robot.p == 10
    res = simulate(plant, law, [0, 1.5, 1.5], duration=20.0, reference=thesis_3_40())
    assert np.linalg.norm(res.diag["e"][-1]) < 1e-5
    assert abs(res.q[-1, 0] - 0.5) < 1e-4
    if not adaptive:
        # with the exact model the closed loop is (3.11): V1 of (3.19) decreases monotonically
        r, e, ys = res.diag["r"], res.diag["e"], res.diag["ys"]
        V = 0.5 * np.sum(e * e, 1) + 0.5 * np.array([ri @ plant.mass(q) @ ri for ri, q in zip(r, res.q, strict=True)]) + 0.5 * ys**2
        assert np.diff(V).max() <= 1e-9 * V[0]
