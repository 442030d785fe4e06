"""Chapter 3 and 4 laws: exact time derivatives, singularity guards, gains, and the thesis's
claims along the scenario runs (convergence, Lyapunov functions, bounded estimates)."""

import numpy as np
import pytest

import scenarios
from controllers import GainError
from controllers import law_kernels as L
from controllers.extended_jacobian import ExtendedJacobianLaw
from controllers.null_space import NullSpaceLaw
from controllers.subtasks import (
    JointEqualisation,
    JointLimitAvoidance,
    JointTarget,
    LaserTracer,
    Manipulability,
    evaluate,
    evaluate_reference,
)
from controllers.trajectories import thesis_3_40, thesis_4_27
from robots import H_CS, get_robot
from sim import simulate

RRR = get_robot("planar_rrr")


def _states(count, seed, margin=0.3):
    """Configurations inside the RRR arm's limits, random rates and times, seeded."""
    rng = np.random.default_rng(seed)
    for _ in range(count):
        yield (rng.uniform(RRR.limits.q_min + margin, RRR.limits.q_max - margin), rng.standard_normal(3),
               rng.uniform(0.0, 10.0), rng)


SUBTASKS = [JointTarget(0, 0.5), JointEqualisation(1, 2, 0.1), JointLimitAvoidance(), Manipulability(0.01), LaserTracer()]


@pytest.mark.parametrize("sub", SUBTASKS, ids=lambda s: type(s).__name__)
def test_subtask_kernel_equals_its_numpy_reference_and_js_is_dys_dtheta(sub):
    """subtask_eval (compiled) against Subtask.reference (NumPy), and J_s of the reference
    against central differences of its y_s (3.13)."""
    for q, *_ in _states(20, seed=2):
        y, Js = evaluate([sub], RRR, q)
        y_ref, Js_ref = evaluate_reference([sub], RRR, q)
        assert y[0] == pytest.approx(y_ref[0], rel=1e-12, abs=1e-15)
        assert np.allclose(Js, Js_ref, rtol=1e-11, atol=1e-14)
        h = 1e-6
        fd = [(sub.reference(RRR, q + h * e)[0] - sub.reference(RRR, q - h * e)[0]) / (2 * h) for e in np.eye(3)]
        assert np.allclose(Js_ref[0], fd, rtol=1e-7, atol=1e-9)


def _compare(law, traj, seed, count=12):
    """The compiled law against its NumPy reference at random states: torque, state derivative
    and every diagnostic, to 1e-10 relative (about 1e-11 is seen)."""
    for q, qd, t, rng in _states(count, seed):
        ref = traj(t)
        z = law.initial_state() * (1.0 + 0.2 * rng.standard_normal(law.n_z)) if law.n_z else np.zeros(0)
        a = law.compute(t, q, qd, ref, z)
        b = law.reference_compute(t, q, qd, ref, z)
        assert np.abs(a.tau - b.tau).max() <= 1e-10 * np.abs(b.tau).max()
        if law.n_z:
            assert np.abs(a.zdot - b.zdot).max() <= 1e-9 * np.abs(b.zdot).max()
        assert set(a.diag) == set(b.diag)
        for key in b.diag:
            assert np.allclose(a.diag[key], b.diag[key], rtol=1e-10, atol=1e-13), key


@pytest.mark.parametrize("null_space,torque", [("3.15", "3.9"), ("3.15", "3.10"), ("3.17", "3.9"), ("none", "3.9")])
@pytest.mark.parametrize("adaptive", [False, True])
def test_ch3_kernel_equals_the_numpy_reference(null_space, torque, adaptive):
    """ch3_eval against NullSpaceLaw.reference_compute, written from (3.1)-(3.9), (3.15)/(3.17)
    and (3.27)-(3.28) with r_a-dot by finite differences, for every sub-task kind."""
    for i, sub in enumerate(SUBTASKS):
        law = NullSpaceLaw(RRR, {"alpha": [2.0, 3.0], "Kr": [3.0, 2.0, 1.0], "ks": 2.0}, [sub],
                           adaptive=adaptive, null_space=null_space, torque=torque)
        _compare(law, thesis_3_40(), seed=10 + i)


@pytest.mark.parametrize("adaptive", [False, True])
def test_ch4_kernel_equals_the_numpy_reference(adaptive):
    """ch4_eval against ExtendedJacobianLaw.reference_compute ((4.4)-(4.15)), with the thesis's
    experiment gains, for every sub-task kind."""
    for i, sub in enumerate(SUBTASKS):
        law = ExtendedJacobianLaw(RRR, {"alpha": [108.0, 99.0, 90.0], "Kr": [54.0, 49.5, 45.0]}, [sub], adaptive=adaptive)
        _compare(law, thesis_4_27(), seed=20 + i)


def _kernel_ra_dot(fn, q, qd, ref):
    """The kernel's r_a and exact r_a-dot: one complex-step evaluation, as ch3_eval/ch4_eval do."""
    c = fn(q + 1j * H_CS * qd, ref[0] + 1j * H_CS * ref[1], ref[1] + 1j * H_CS * ref[2])
    return c.real, c.imag / H_CS


def test_ch3_and_ch4_ra_dot_equal_finite_differences_of_the_numpy_r_a():
    """The kernels' complex-step r_a-dot of (3.8) and d/dt J-bar^-1(...) of (4.13) against
    sixth-order differences of the independently written NumPy r_a (1e-9 relative)."""
    ch3 = NullSpaceLaw(RRR, {"alpha": 2.0, "ks": 2.0}, [JointTarget(0, 0.5)])
    ch4 = ExtendedJacobianLaw(RRR, {"alpha": [3.0, 2.0, 1.0]}, [LaserTracer()])
    for q, qd, t, _ in _states(10, seed=1):
        for law, traj, fn in (
            (ch3, thesis_3_40(), lambda qq, a, b: L.ch3_ra(RRR.model_id, RRR.P, qq, a, b, ch3.gains["alpha"], 2.0, 1,
                                                           ch3.S, ch3.lim, 1e-6)[0]),
            (ch4, thesis_4_27(), lambda qq, a, b: L.ch4_ra(RRR.model_id, RRR.P, qq, a, b, ch4.gains["alpha"],
                                                           ch4.S, ch4.lim)[0]),
        ):
            ref = traj(t)
            ra, ra_dot = _kernel_ra_dot(fn, q, qd, ref)
            terms = law.reference_terms(t, q, qd, ref, law.initial_state())
            assert np.allclose(ra, terms["ra"], rtol=1e-12, atol=1e-14)
            assert np.abs(ra_dot - terms["ra_dot"]).max() <= 1e-9 * max(1.0, np.abs(ra_dot).max())


def test_ch3_closed_loop_is_3_4_3_11_and_3_18():
    """With the kernel's torque on the exact model, the closed loop obeys the thesis's error
    dynamics at random states: e-dot = -alpha e + J r (3.4), y_s-dot = -k_s y_s - J_s r (3.18),
    and M r-dot = -C r - K_r r - J^T e + y_s J_s^T (3.11), where r-dot = r_a-dot - theta-ddot
    (r_a-dot from the NumPy reference, theta-ddot from the plant's forward dynamics)."""
    alpha, Kr, ks = np.array([2.0, 3.0]), np.array([3.0, 2.0, 1.0]), 2.0
    law = NullSpaceLaw(RRR, {"alpha": alpha, "Kr": Kr, "ks": ks}, [JointTarget(0, 0.5)])
    for q, qd, t, _ in _states(10, seed=3):
        ref = thesis_3_40()(t)
        out = law.compute(t, q, qd, ref, np.zeros(0))
        e, r, ys = out.diag["e"], out.diag["r"], out.diag["ys"]
        J, Js = RRR.jacobian(q), np.array([1.0, 0.0, 0.0])
        e_dot = ref[1] - J @ qd  # (3.2)
        assert np.allclose(e_dot, -alpha * e + J @ r, rtol=1e-12, atol=1e-13)  # (3.4)
        assert Js @ qd == pytest.approx(-ks * ys - Js @ r, rel=1e-11, abs=1e-13)  # (3.18)
        M, C = RRR.mass(q), RRR.coriolis(q, qd)
        qdd = RRR.forward_dynamics(q, qd, out.tau)
        r_dot = law.reference_terms(t, q, qd, ref, np.zeros(0))["ra_dot"] - qdd
        residual = M @ r_dot + C @ r + Kr * r + J.T @ e - ys * Js  # (3.11)
        assert np.abs(residual).max() <= 1e-9 * np.abs(out.tau).max()


def test_ch4_closed_loop_is_4_11_and_4_17():
    """Exact model, thesis gains: e-dot = -alpha e + J-bar r (4.11) and, with phi-tilde = 0,
    M r-dot = -C r - K_r r - J-bar^T e (4.17), at random states."""
    alpha, Kr = np.array([108.0, 99.0, 90.0]), np.array([54.0, 49.5, 45.0])
    law = ExtendedJacobianLaw(RRR, {"alpha": alpha, "Kr": Kr}, [LaserTracer()], adaptive=False)
    for q, qd, t, _ in _states(10, seed=4):
        ref = thesis_4_27()(t)
        out = law.compute(t, q, qd, ref, np.zeros(0))
        ys, Js = LaserTracer().reference(RRR, q)
        Jb = np.vstack([RRR.jacobian(q), Js])
        e = np.concatenate([out.diag["e"], -np.atleast_1d(out.diag["ys"])])
        assert out.diag["ys"] == pytest.approx(ys, rel=1e-12)  # the diagnostic is y_s itself
        e_dot = np.concatenate([ref[1], [0.0]]) - Jb @ qd  # (4.9)
        r = out.diag["r"]
        assert np.allclose(e_dot, -alpha * e + Jb @ r, rtol=1e-11, atol=1e-11)  # (4.11)
        qdd = RRR.forward_dynamics(q, qd, out.tau)
        r_dot = law.reference_terms(t, q, qd, ref, np.zeros(0))["ra_dot"] - qdd
        residual = RRR.mass(q) @ r_dot + RRR.coriolis(q, qd) @ r + Kr * r + Jb.T @ e  # (4.17)
        assert np.abs(residual).max() <= 1e-9 * np.abs(out.tau).max()


def test_ch3_torque_is_the_thesis_formula():
    """tau = Y phi + K_r r + J^T e - y_s J_s^T (3.9), every term built by hand here from the
    robot interface, r_a-dot by a Richardson difference of this r_a; to 1e-7 relative."""
    law = NullSpaceLaw(RRR, {"alpha": 2.0, "Kr": 3.0, "ks": 2.0}, [JointTarget(0, 0.5)])
    q, qd = np.array([0.1, 1.4, 1.6]), np.array([0.2, -0.1, 0.05])
    traj = thesis_3_40()

    def r_a(qq, t):
        ref = traj(t)
        J = RRR.jacobian(qq)
        Jp = J.T @ np.linalg.inv(J @ J.T)
        N = np.eye(3) - Jp @ J
        e = ref[0] - RRR.fk(qq)
        u = ref[1] + 2.0 * e
        Js = np.array([1.0, 0, 0])
        ys = qq[0] - 0.5
        w = Js @ N
        h = -N @ Js / (w @ w) * (2.0 * ys + Js @ Jp @ u)  # (3.15)
        return Jp @ u + N @ h, e, ys, Js, J  # (3.5)

    def d(h):
        return (r_a(q + h * qd, 2.0 + h)[0] - r_a(q - h * qd, 2.0 - h)[0]) / (2 * h)

    ra, e, ys, Js, J = r_a(q, 2.0)
    ra_dot = (4 * d(1e-4) - d(2e-4)) / 3
    r = ra - qd  # (3.6)
    Y_phi = RRR.mass(q) @ ra_dot + RRR.coriolis(q, qd) @ ra + RRR.gravity(q)  # (3.8)
    tau = Y_phi + 3.0 * r + J.T @ e - ys * Js  # (3.9)
    out = law.compute(2.0, q, qd, traj(2.0), np.zeros(0))
    assert np.allclose(out.diag["r"], r, atol=1e-13)
    assert np.allclose(out.diag["e"], e, atol=1e-15)
    assert np.abs(out.tau - tau).max() <= 1e-7 * np.abs(tau).max()
    assert np.abs(Y_phi).max() > 1e-3 * np.abs(tau).max()  # the model term is not negligible here


def test_ch3_singularity_guard_drops_h_and_keeps_the_rest_of_3_9():
    """(3.16) fails at theta3 = 0 for y_s = theta1 - 0.5 (J_s lies in the row space of J).
    There the torque is the h = 0 torque: (3.9) with r_a = J+ (xdot_d + alpha e), the
    - y_s J_s^T term kept."""
    law = NullSpaceLaw(RRR, {"alpha": 2.0, "Kr": 3.0, "ks": 2.0}, [JointTarget(0, 0.5)])
    q, qd, ref = np.array([0.3, 1.0, 0.0]), np.array([0.1, -0.2, 0.3]), thesis_3_40()(0.7)
    out = law.compute(0.7, q, qd, ref, np.zeros(0))
    assert out.diag["singular"] == 1.0 and out.diag["js_null_sq"] < 1e-20
    terms = law.reference_terms(0.7, q, qd, ref, np.zeros(0))
    assert np.all(terms["h"] == 0.0)
    J = RRR.jacobian(q)
    Jp = J.T @ np.linalg.inv(J @ J.T)
    assert np.allclose(terms["ra"], Jp @ (ref[1] + 2.0 * out.diag["e"]), rtol=1e-12)  # h = 0 in (3.5)
    assert np.abs(out.tau - terms["tau"]).max() <= 1e-10 * np.abs(terms["tau"]).max()
    h0 = terms["Y_phi"] + 3.0 * terms["r"] + J.T @ terms["e"] - terms["ys"] * terms["Js"]  # (3.9), h = 0
    assert np.allclose(out.tau, h0, rtol=1e-10, atol=1e-14)
    # a little away from it the guard is off and h changes the torque
    q2 = q + np.array([0.0, 0.0, 0.3])
    ok = law.compute(0.7, q2, qd, ref, np.zeros(0))
    assert ok.diag["singular"] == 0.0
    assert np.abs(law.reference_terms(0.7, q2, qd, ref, np.zeros(0))["h"]).max() > 1e-3


def test_ch4_singular_extended_jacobian_falls_back_to_damping():
    """Stretched arm (theta2 = theta3 = 0): J, hence J-bar, is singular. The law reports it and
    uses r_a = 0: r = -theta-dot and tau = Y phi(theta, theta-dot, 0, 0) - K_r theta-dot + J-bar^T e."""
    law = ExtendedJacobianLaw(RRR, {"Kr": [3.0, 2.0, 1.0]}, [LaserTracer()], adaptive=False)
    q, qd = np.array([0.2, 0.0, 0.0]), np.array([0.1, -0.2, 0.3])
    ref = thesis_4_27()(0.0)
    out = law.compute(0.0, q, qd, ref, np.zeros(0))
    assert out.diag["singular"] == 1.0 and out.diag["pivot"] < 1e-12
    assert np.array_equal(out.diag["r"], -qd)
    ys, Js = LaserTracer().reference(RRR, q)
    Jb = np.vstack([RRR.jacobian(q), Js])
    e = np.concatenate([ref[0] - RRR.fk(q), [-ys]])
    want = RRR.coriolis(q, qd) @ np.zeros(3) + RRR.gravity(q) - np.array([3.0, 2.0, 1.0]) * qd + Jb.T @ e
    assert np.allclose(out.tau, want, rtol=1e-12, atol=1e-15)
    adaptive = ExtendedJacobianLaw(RRR, {}, [LaserTracer()])
    out = adaptive.compute(0.0, q, qd, ref, adaptive.initial_state())
    assert np.array_equal(out.diag["r"], -qd) and np.all(np.isfinite(out.zdot))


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


def test_compiled_loop_and_law_equal_the_python_loop_with_the_numpy_law():
    """The compiled closed loop (sim._fast with ch3_eval) against the Python loop running the
    NumPy reference law, adaptive with null-space control, 0.5 s of ODE3: checks the loop and
    the law together."""
    law = NullSpaceLaw(RRR, {"alpha": 2.0, "Kr": 3.0, "ks": 2.0}, [JointTarget(0, 0.5)], adaptive=True,
                       phi_hat0=[20e-3, 2e-3, 40e-3, 20e-3, 1e-3, 10e-3, 1e-3])
    numpy_law = law.with_gains({})
    numpy_law.compiled = False
    a = simulate(RRR, law, [0, 1.5, 1.5], duration=0.5, reference=thesis_3_40())
    b = simulate(RRR, numpy_law, [0, 1.5, 1.5], duration=0.5, reference=thesis_3_40(), fast=False)
    assert a.info["engine"] == "compiled" and b.info["engine"] == "python"
    assert np.abs(a.q - b.q).max() <= 1e-11 and np.abs(a.z - b.z).max() <= 1e-11 * np.abs(a.z).max()
    assert np.abs(a.tau - b.tau).max() <= 1e-9 * np.abs(a.tau).max()


# -- the thesis's claims along the scenarios ---------------------------------------------------
def _run(sid, *sets):
    sc = scenarios.load(sid)
    b = scenarios.build(scenarios.with_overrides(sc, list(sets)) if sets else sc)
    return b, simulate(b.robot, b.law, b.q0, b.qd0, **b.sim_kwargs())


def _lyapunov(b, res, phi_true=None, gamma=None, with_ys=True):
    r = res.diag["r"]
    e = np.atleast_2d(res.diag["e"].T).T
    V = 0.5 * np.sum(e * e, axis=1)
    V += 0.5 * np.array([ri @ b.robot.mass(q) @ ri for ri, q in zip(r, res.q, strict=True)])
    if with_ys:
        ys = np.atleast_2d(res.diag["ys"].T).T
        V += 0.5 * np.sum(ys * ys, axis=1)
    if phi_true is not None:
        pt = phi_true - res.z
        V += 0.5 * np.sum(pt * pt / gamma, axis=1)
    return V


# Bounds on the end of each 60 s Section 3.4 run, from what the code achieves (seen, in the
# comments) with a margin of about 10x: e(60) [m], |theta1 - 0.5| [rad], max |phi_hat - phi|,
# V(60)/V(0) of (3.19)/(3.32).
SECTION_3_4 = {
    "ch3-emk": {"e": 1e-13, "V": 1e-18},  # 6e-15; V 1.2e-19
    "ch3-emk-nullspace": {"e": 1e-13, "theta1": 1e-13, "V": 1e-21},  # 5e-15, 1.4e-15; 1.4e-22
    "ch3-adaptive": {"e": 5e-7, "est": 0.033, "V": 0.15},  # 4.8e-8, 3.3e-3; 0.015
    "ch3-adaptive-nullspace": {"e": 2e-5, "theta1": 7e-5, "est": 0.6, "V": 0.22},  # 1.9e-6, 7.2e-6, 0.059; 0.022
}


@pytest.mark.parametrize("sid", list(SECTION_3_4))
def test_ch3_scenarios_reproduce_section_3_4(sid):
    bound = SECTION_3_4[sid]
    b, res = _run(sid)
    e = np.linalg.norm(res.diag["e"], axis=1)
    assert e[0] == pytest.approx(0.01784, abs=1e-5)  # starts off the trajectory
    assert e[-1] < bound["e"]  # the task error goes to zero
    if "theta1" in bound:
        assert abs(res.q[-1, 0] - 0.5) < bound["theta1"]  # theta1 -> 0.5 rad (3.39)
    else:
        assert abs(res.q[-1, 0] - 0.5) > 0.4  # no null-space control: theta1 goes elsewhere (0.95 away)
    if b.law.adaptive:
        assert np.abs(res.z - b.robot.phi).max() < bound["est"]  # estimates bounded (not convergent)
    # Lyapunov functions non-increasing: (3.19) exact model, (3.32) adaptive
    with_ys = "nullspace" in sid
    if b.law.adaptive:
        V = _lyapunov(b, res, b.robot.phi, b.law.gains["Gamma"], with_ys)
    else:
        V = _lyapunov(b, res, with_ys=with_ys)
    assert np.diff(V).max() <= 1e-10 * V[0]
    assert V[-1] < bound["V"] * V[0]


def test_ch3_3_17_with_3_10_tracks_but_leaves_the_subtask_error():
    """The earlier pairing of Tatlicioglu et al., torque (3.10) with null-space controller
    (3.17): the task error still vanishes ((3.11) without the y_s term), but y_s does not, since
    (3.17) does not cancel J_s J+ (xdot_d + alpha e) in (3.14). (3.15) removes it: compare
    ch3-emk-nullspace, y_s(60) = 1e-15."""
    _, res = _run("ch3-emk-nullspace", 'law.null_space="3.17"', 'law.torque="3.10"')
    e = np.linalg.norm(res.diag["e"], axis=1)
    ys = np.abs(res.diag["ys"])
    assert e[-1] < 1e-13  # 6.7e-15 seen
    assert ys[0] == pytest.approx(0.5, abs=1e-12)
    assert ys[-1] < 0.15  # reduced (0.015 seen) ...
    for a in (30.0, 40.0, 50.0):  # ... but it keeps swinging with the trajectory (rms 0.006-0.018 per 10 s seen)
        window = ys[(res.t >= a) & (res.t < a + 10.0)]
        assert np.sqrt(np.mean(window**2)) > 1e-3
    assert res.diag["singular"].max() == 0.0


def test_ch4_scenario_reproduces_section_4_5():
    b, res = _run("ch4-extended-adaptive")
    e = np.linalg.norm(res.diag["e"], axis=1)
    ys = res.diag["ys"]
    assert ys[0] == pytest.approx(LaserTracer().reference(RRR, b.q0)[0], rel=1e-12)  # y_s itself, -0.0465
    assert abs(ys[0]) > 0.04
    assert e[-1] < 1e-7 and abs(ys[-1]) < 1e-7  # task error and y_s -> 0 (8e-9, 6e-9 seen)
    assert np.abs(res.tau).max() <= 0.3 + 1e-15  # saturated at the arm's limit
    assert np.abs(res.tau).max() >= 0.3 - 1e-15  # ... and the limit is reached
    assert np.abs(res.z - b.law.phi_hat0).max() < 0.85  # estimates bounded (0.085 seen)


def test_ch4_1khz_gains_hold_the_zero_order_hold_and_converge():
    """ch4-extended-adaptive-1khz: what its notes derive. lambda_max(M^-1 K_r) T < 1 over the
    joint range (0.97 claimed), the slowest velocity mode five times faster than alpha, and the
    sampled 1 kHz run's task and sub-task errors below 1e-7 after 10 s, torque saturated."""
    b, res = _run("ch4-extended-adaptive-1khz")
    assert b.scenario.mode == "sampled" and b.scenario.rate == 1000.0
    Kr = np.diag(b.law.gains["Kr"])
    rng = np.random.default_rng(7)
    lam = np.array([np.linalg.eigvals(np.linalg.solve(RRR.mass(q), Kr)).real
                    for q in rng.uniform(RRR.limits.q_min, RRR.limits.q_max, (3000, 3))])
    assert 0.9 < lam.max() * 1e-3 < 1.0  # the stated margin of 2 to the bound lambda_max T < 2
    assert lam.min() > 5 * b.law.gains["alpha"].max()  # the velocity loop faster than the task loop
    e = np.linalg.norm(res.diag["e"], axis=1)
    assert abs(res.diag["ys"][0]) > 0.04  # the sub-task starts 0.047 away (the task on its path)
    assert e[-1] < 1e-7 and abs(res.diag["ys"][-1]) < 1e-7  # 4e-8, 4e-8 seen
    assert np.abs(res.tau).max() == pytest.approx(0.3, abs=1e-15)  # saturated at the arm's limit


def test_ch4_lyapunov_unsaturated():
    """(4.19) non-increasing along the thesis gains without saturation (RK4 at 20 us)."""
    b, res = _run("ch4-extended-adaptive", "options.saturate=false", "duration=0.2")
    V = _lyapunov(b, res, b.robot.phi, b.law.gains["Gamma"], with_ys=False)
    assert np.diff(V).max() <= 1e-12 * V[0]  # 2.9e-17 seen
    assert V[-1] < 0.15 * V[0]  # 0.084 seen: the adaptation term decays slowly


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
    assert abs(res.diag["ys"][-1]) < 2e-11  # 1.7e-12 seen
    assert np.linalg.norm(res.diag["e"][-1]) < 2e-12  # 1.4e-13 seen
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
    # seen: exact model e = 1.4e-15, theta1 2.7e-14; adaptive e = 4.7e-6, theta1 1.7e-5
    assert np.linalg.norm(res.diag["e"][-1]) < (5e-5 if adaptive else 1e-13)
    assert abs(res.q[-1, 0] - 0.5) < (2e-4 if adaptive else 3e-13)
    if not adaptive:
        # with the exact model the closed loop is (3.11): V1 of (3.19) decreases monotonically
        r, e, ys = res.diag["r"], res.diag["e"], res.diag["ys"]
        V = 0.5 * np.sum(e * e, 1) + 0.5 * np.array([ri @ plant.mass(q) @ ri for ri, q in zip(r, res.q, strict=True)]) + 0.5 * ys**2
        assert np.diff(V).max() <= 1e-9 * V[0]


def test_the_sampled_loop_bound_lives_on_the_law():
    """Law.zoh_number: lambda_max(M(q)^-1 K) T of the law's joint damping gain (K_r of the
    Chapter 3 law, K_d of joint PD), from live gains where given; none for a law without one.
    The command line's warning is the worst of it over the joint range."""
    from controllers import JointPD, ZeroTorque
    from teletune.run_command import sampled_gain_warning

    rrr = get_robot("planar_rrr")
    q = np.array([0.3, 1.1, -0.4])
    law = NullSpaceLaw(rrr, {"Kr": 3.0}, [JointTarget(0, 0.5)])
    direct = np.max(np.linalg.eigvals(np.linalg.solve(rrr.mass(q), 3.0 * np.eye(3))).real) / 1000.0
    assert law.zoh_gain() == "Kr" and law.zoh_number(q, 1000.0) == pytest.approx(direct, rel=1e-12)
    assert law.zoh_number(q, 1000.0, {"Kr": 1.5}) == pytest.approx(direct / 2, rel=1e-12)  # linear in K
    assert law.zoh_number(q, 2000.0) == pytest.approx(direct / 2, rel=1e-12)  # and in T
    pd = JointPD(rrr, {"Kd": 2.0})
    assert pd.zoh_gain() == "Kd"
    assert pd.zoh_number(q, 1000.0) == pytest.approx(
        np.max(np.linalg.eigvals(np.linalg.solve(rrr.mass(q), 2.0 * np.eye(3))).real) / 1000.0, rel=1e-12)
    assert ZeroTorque(rrr).zoh_gain() is None and ZeroTorque(rrr).zoh_number(q, 1000.0) is None
    warn = sampled_gain_warning(rrr, law, q, 1000.0)
    worst = float(warn.split("T = ")[1].split()[0])
    assert worst >= law.zoh_number(q, 1000.0) * (1 - 1e-3) and worst > 2.0
    assert sampled_gain_warning(rrr, NullSpaceLaw(rrr, {"Kr": 0.1}, [JointTarget(0, 0.5)]), q, 1000.0) is None


# -- the Chapter 3-4 laws on a URDF arm (pinocchio) ------------------------------------------
URDF_LAWS = [
    ("ch3-emk", lambda rob: NullSpaceLaw(rob, {"alpha": 2.0, "Kr": 3.0, "ks": 2.0}, [JointTarget(0, 0.5)])),
    ("ch3-emk-3.17", lambda rob: NullSpaceLaw(rob, {"alpha": 2.0, "Kr": 3.0, "ks": 2.0},
                                              [JointEqualisation(1, 2, 0.1)], null_space="3.17")),
    ("ch3-manipulability", lambda rob: NullSpaceLaw(rob, {"alpha": 2.0, "Kr": 3.0, "ks": 2.0},
                                                    [Manipulability(0.01)])),
    ("ch3-adaptive", lambda rob: NullSpaceLaw(rob, {"alpha": 2.0, "Kr": 3.0, "ks": 2.0}, [JointTarget(0, 0.5)],
                                              adaptive=True)),
    # (the laser tracer (4.28) needs the closed form's link lengths, which a URDF arm has not)
    ("ch4", lambda rob: ExtendedJacobianLaw(rob, {"alpha": [3.0, 2.0, 1.0]}, [JointTarget(0, 0.5)])),
    ("ch4-adaptive", lambda rob: ExtendedJacobianLaw(rob, {"alpha": [3.0, 2.0, 1.0]}, [JointLimitAvoidance()],
                                                     adaptive=True)),
]


def _rrr_as_built():
    """The closed-form RRR arm with the lumped parameters the URDF's physical ones imply (the
    thesis's lumped values differ from them by a few percent, see tests/test_robots.py)."""
    from robots.planar_rrr import PlanarRRR, lumped_from_physical, physical_parameters

    ph = physical_parameters()
    return PlanarRRR(phi_dyn=lumped_from_physical(ph["m"], ph["lc"], ph["I"]))


@pytest.mark.parametrize("compiled", [True, False], ids=["serial", "pinocchio"])
@pytest.mark.parametrize("name,make", URDF_LAWS, ids=[n for n, _ in URDF_LAWS])
def test_a_chapter_3_4_law_on_the_urdf_arm_is_the_law_on_the_closed_form_arm(name, make, compiled):
    """The planar RRR arm as a URDF (planar_rrr_urdf) against the same arm in closed form (the
    compiled kernel), at random states: the same torque and diagnostics, to the URDF's 9 printed
    digits. The URDF arm runs either the compiled kernel on its compiled chain (robots.serial,
    ``serial``) or the law's NumPy reference with M, C, G, J and dJ/dt from pinocchio
    (``compiled = false``). An adaptive law's parameter vectors differ (pinocchio's 10 per body,
    the closed form's 7); each starts from its arm's true parameters, where
    Y phi-hat = M r_a-dot + C r_a + G."""
    rrr, u = _rrr_as_built(), get_robot("planar_rrr_urdf", compiled=compiled)
    a, b = make(rrr), make(u)
    assert a.compiled and b.compiled == compiled  # the kernel; on the URDF the kernel or the NumPy reference
    traj = thesis_3_40() if name.startswith("ch3") else thesis_4_27()
    for q, qd, t, _ in _states(8, seed=11):
        ref = traj(t)
        oa = a.compute(t, q, qd, ref, a.initial_state())
        ob = b.compute(t, q, qd, ref, b.initial_state())
        scale = max(1.0, np.abs(oa.tau).max())
        assert np.abs(oa.tau - ob.tau).max() <= 1e-6 * scale, (name, oa.tau, ob.tau)
        for key in ("e", "r", "ys"):
            if key in oa.diag:
                np.testing.assert_allclose(ob.diag[key], oa.diag[key], rtol=1e-7, atol=1e-10, err_msg=key)


def test_ch3_runs_on_the_urdf_arm_as_on_the_closed_form_arm():
    """0.5 s of the Chapter 3 exact-model law closed around each arm: the closed-form arm and the
    URDF arm's compiled chain in the compiled simulator, and the URDF arm through pinocchio
    (plant and law) in the Python loop: the same joint trajectories, to the URDF's printed
    digits, and the two URDF runs to rounding."""
    arms = (_rrr_as_built(), get_robot("planar_rrr_urdf"), get_robot("planar_rrr_urdf", compiled=False))
    runs = [simulate(rob, NullSpaceLaw(rob, {"alpha": 2.0, "Kr": 3.0, "ks": 2.0}, [JointTarget(0, 0.5)]),
                     [0, 1.5, 1.5], duration=0.5, reference=thesis_3_40()) for rob in arms]
    assert [r.info["engine"] for r in runs] == ["compiled", "compiled", "python"]
    assert len(runs[2].t) == len(runs[1].t) == len(runs[0].t) > 100
    for res in runs[1:]:
        assert np.abs(runs[0].q - res.q).max() <= 1e-7
        assert np.abs(runs[0].diag["e"] - res.diag["e"]).max() <= 1e-7
    assert np.abs(runs[1].q - runs[2].q).max() <= 1e-11


def test_ch4_tracks_a_3d_path_on_the_panda():
    """examples/scenarios/ch4-panda-position.toml: the extended-Jacobian law (4.13) on the
    7-DOF Panda (example-robot-data, through pinocchio), position in 3D with four joint-target
    sub-tasks, sampled at 1 kHz: after 2 s the task error is below 1e-4 m, it never exceeds
    5 mm, the sub-tasks hold (within 10 mrad, 1e-4 rad at the end), the torques stay inside the arm's limits, and the sampled loop
    is well inside the zero-order-hold bound."""
    from pathlib import Path

    path = Path(__file__).resolve().parents[1] / "examples" / "scenarios" / "ch4-panda-position.toml"
    sc = scenarios.with_overrides(scenarios.load(str(path)), ["duration=2.0"])
    b = scenarios.build(sc)
    assert b.robot.name == "panda" and (b.robot.n, b.robot.m) == (7, 3)
    assert b.law.zoh_number(b.q0, 1000.0) < 0.5
    res = simulate(b.robot, b.law, b.q0, b.qd0, **b.sim_kwargs())
    e = np.linalg.norm(res.diag["e"], axis=1)
    assert e[-1] < 1e-4 and e.max() < 5e-3, (e[-1], e.max())
    ys = np.abs(res.diag["ys"])
    assert ys.max() < 1e-2 and ys[-1].max() < 1e-4, (ys.max(), ys[-1])  # [rad]: 4 mrad at most, seen
    assert np.all(np.abs(res.tau) <= b.robot.limits.tau_max)
    assert np.abs(res.x[-1] - b.robot.fk(b.q0)).max() > 1e-3  # it moved along the path


@pytest.mark.parametrize("name,n,zoh,e_end,ys_end", [("xarm7", 7, 0.5, 5e-5, 5e-5), ("so101", 5, 0.6, 1e-5, 2e-5)])
def test_ch4_tracks_a_3d_path_on_the_xarm7_and_the_so101(name, n, zoh, e_end, ys_end):
    """examples/scenarios/ch4-xarm7-position.toml and ch4-so101-position.toml: the
    extended-Jacobian law (4.13) on the 7-DOF xArm7 (its light wrist joints with the study's
    damping, robot_options fd) and on the 5-DOF SO-101 (example-robot-data), position in 3D with
    n - 3 joint-target sub-tasks, sampled at 1 kHz: after 2 s the task error is below
    ``e_end`` [m], it never exceeds 1 cm, the sub-tasks hold (within 10 mrad, ``ys_end`` [rad]
    at the end), the torques stay inside the arm's limits, and the sampled loop is inside the
    zero-order-hold bound (``zoh`` of the 2 allowed, at the start)."""
    from pathlib import Path

    path = Path(__file__).resolve().parents[1] / "examples" / "scenarios" / f"ch4-{name}-position.toml"
    sc = scenarios.with_overrides(scenarios.load(str(path)), ["duration=2.0"])
    b = scenarios.build(sc)
    assert b.robot.name == name and (b.robot.n, b.robot.m) == (n, 3) and len(b.law.subtasks) == n - 3
    if name == "xarm7":
        np.testing.assert_allclose(b.robot.fd, [10.0, 10.0, 5.0, 5.0, 0.2, 0.5, 0.007])
    assert b.law.zoh_number(b.q0, 1000.0) < zoh
    res = simulate(b.robot, b.law, b.q0, b.qd0, **b.sim_kwargs())
    e = np.linalg.norm(res.diag["e"], axis=1)
    assert e[-1] < e_end and e.max() < 1e-2, (e[-1], e.max())
    ys = np.abs(res.diag["ys"])
    assert ys.max() < 1e-2 and ys[-1].max() < ys_end, (ys.max(), ys[-1])
    assert np.all(np.abs(res.tau) <= b.robot.limits.tau_max)
    assert np.abs(res.x[-1] - b.robot.fk(b.q0)).max() > 1e-3  # it moved along the path


def _panda_pose_run(name: str, duration: float):
    from pathlib import Path

    path = Path(__file__).resolve().parents[1] / "examples" / "scenarios" / f"{name}.toml"
    sc = scenarios.with_overrides(scenarios.load(str(path)), [f"duration={duration}"])
    b = scenarios.build(sc)
    return b, simulate(b.plant, b.law, b.q0, b.qd0, **b.sim_kwargs())


@pytest.mark.parametrize("name", ["ch3-panda-pose", "ch3-panda-pose-adaptive"])
def test_ch3_on_the_panda_converges_to_the_pose(name):
    """The same studies for 10 s (the path ends at 3 s, back at the home pose): the pose error
    is below 1e-6 (m and rad together) at the end, and the sub-task's joint is back at its
    target, on the compiled chain (about a second of wall time each here)."""
    _, res = _panda_pose_run(name, 10.0)
    assert res.info["engine"] == "compiled"
    e = np.linalg.norm(res.diag["e"], axis=1)
    assert e[-1] < 1e-6 and e[:3000].max() > 1e-3, (e[-1], e.max())  # it moved, then converged
    assert abs(res.diag["ys"][-1]) < 1e-6, res.diag["ys"][-1]


def test_ch3_tracks_the_full_pose_of_the_panda_exact_model_and_adaptive():
    """examples/scenarios/ch3-panda-pose.toml and ch3-panda-pose-adaptive.toml, 1.5 s (out to
    the far waypoint): the Chapter 3 law (3.9), (3.15) on the 7-DOF Panda with the hand's pose as
    its 6-D task (one redundant DOF) and joint 3 held by the sub-task, on a plant with friction
    the exact-model law does not know of. Both follow the path (the hand moved 10 cm and turned
    0.36 rad, the error stays below 6 cm / 60 mrad in norm, so every coordinate moved with the
    reference), the pose reached is the desired pose (R = R_d to the rotation error), the
    sub-task holds, the torques stay in the limits; the adaptive law's estimate of the wrist's
    friction rises from the URDF's 0.003 towards the plant's 0.5, and its final error is below a
    third of the exact-model law's."""
    import pinocchio as pin

    runs = {name: _panda_pose_run(name, 1.5) for name in ("ch3-panda-pose", "ch3-panda-pose-adaptive")}
    errors = {}
    for name, (b, res) in runs.items():
        assert b.robot.name == "panda" and (b.robot.n, b.robot.m) == (7, 6), name
        assert res.info["engine"] == "compiled"  # the law's kernel on the Panda's compiled chain
        e = np.linalg.norm(res.diag["e"], axis=1)
        errors[name] = e
        assert e.max() < 0.06, (name, e.max())
        x = res.x[-1]
        assert np.linalg.norm(x[:3] - res.x[0, :3]) > 0.08 and np.linalg.norm(x[3:]) > 0.3, (name, x)
        # the orientation error as a rotation: the angle of R_d^T R equals |phi_d - phi| to first order
        R, Rd = pin.exp3(x[3:]), pin.exp3(res.ref[-1, 3:6])
        angle = np.linalg.norm(pin.log3(Rd.T @ R))
        assert angle <= 1.05 * np.linalg.norm(res.diag["e"][-1, 3:]) + 1e-9, (name, angle)
        assert np.abs(res.diag["ys"]).max() < 0.05, name  # joint 3 within 50 mrad of 0
        assert np.all(np.abs(res.tau) <= b.robot.limits.tau_max), name
    b, res = runs["ch3-panda-pose-adaptive"]
    assert all(n.startswith("fd_panda_joint") for n in res.state_names[-7:]), res.state_names[-7:]
    assert np.all(res.z[0, -7:] == pytest.approx(0.003)), res.z[0, -7:]
    # the path is not persistently exciting, so the estimates need not reach the plant's values:
    # the wrist joint's friction, which the hand's turn drives hardest, rises most (0.2 by 1.5 s)
    assert res.z[-1, -1] > 0.1, res.z[-1, -7:]
    assert errors["ch3-panda-pose-adaptive"][-1] < errors["ch3-panda-pose"][-1] / 3, \
        (errors["ch3-panda-pose-adaptive"][-1], errors["ch3-panda-pose"][-1])


def test_ch5_tracks_the_full_pose_of_a_ur5_with_its_link_lengths_estimated():
    """examples/scenarios/ch5-ur5-robust.toml: the continuous robust law (5.14)-(5.18) on the
    UR5's tool pose (m = 6 = n), its six link lengths (robots/urdf.py) estimated from 80 % of
    the true ones, sampled at 1 kHz. The pose error stays under 5 mm and 15 mrad and ends under
    10 um and 50 urad; the estimates move under (5.17) and stay in the projection box (5.18);
    the torques stay inside the arm's limits; (5.22)-(5.23) hold for these gains."""
    from pathlib import Path

    path = Path(__file__).resolve().parents[1] / "examples" / "scenarios" / "ch5-ur5-robust.toml"
    b = scenarios.build(scenarios.load(str(path)))
    r = b.robot
    assert r.name == "ur5" and (r.n, r.m) == (6, 6) and len(r.kin_names) == 6
    np.testing.assert_allclose(b.law.phi_j0, 0.8 * r.phi_kin, rtol=1e-4)
    res = simulate(b.plant, b.law, b.q0, b.qd0, **b.sim_kwargs())
    e = res.diag["e"]
    pos, ori = np.linalg.norm(e[:, :3], axis=1), np.linalg.norm(e[:, 3:], axis=1)
    assert pos.max() < 5e-3 and ori.max() < 15e-3, (pos.max(), ori.max())
    assert pos[-1] < 1e-5 and ori[-1] < 5e-5, (pos[-1], ori[-1])
    phi = res.diag["phi_j_hat"]
    assert np.abs(phi[-1] - phi[0]).max() > 1e-3  # (5.17) moved them
    assert np.all(phi >= b.law.lo - 1e-12) and np.all(phi <= b.law.hi + 1e-12)
    assert np.all(np.abs(res.tau) <= r.limits.tau_max)
    assert np.abs(res.x[:, :3] - res.x[0, :3]).max() > 0.04  # it moved along the path
    cond = b.law.gain_conditions()
    assert cond["5.22"]["holds"] and cond["5.23"]["holds"], cond


def test_ch6_tracks_the_full_pose_of_a_gravity_compensated_ur5_from_its_positions_only():
    """examples/scenarios/ch6-ur5-ofb.toml: the output-feedback law (6.7) with its high-gain
    observer (6.8)-(6.9) on the UR5's tool pose (m = 6 = n), sampled at 1 kHz, the arm's weight
    compensated (robot_options gravity = [0, 0, 0]: pinocchio's model and the compiled chain
    both). The sign matrix D of (6.3) stays the same all along the run; the pose error stays
    under 3 mm and 2 mrad and ends under 1 mm and 0.1 mrad (ultimately bounded, Theorem 6.2.1);
    the observer's e_hat tracks e; the torques stay within Sat and the arm moved along the
    path."""
    from pathlib import Path

    from controllers.output_feedback import sdu

    path = Path(__file__).resolve().parents[1] / "examples" / "scenarios" / "ch6-ur5-ofb.toml"
    b = scenarios.build(scenarios.load(str(path)))
    r = b.robot
    assert r.name == "ur5" and (r.n, r.m) == (6, 6)
    np.testing.assert_allclose(r.gravity(b.q0), 0.0, atol=1e-12)
    np.testing.assert_allclose(b.plant.gravity(b.q0), 0.0, atol=1e-12)  # the plant's weight compensated too
    assert np.abs(get_robot("ur5", pose=True).gravity(b.q0)).max() > 1.0  # by default the arm has its weight
    with pytest.raises(ValueError, match=r"ur5: gravity\[2\] = nan is not finite"):
        get_robot("ur5", gravity=[0.0, 0.0, float("nan")])
    res = simulate(b.plant, b.law, b.q0, b.qd0, **b.sim_kwargs())
    e = res.diag["e"]
    pos, ori = np.linalg.norm(e[:, :3], axis=1), np.linalg.norm(e[:, 3:], axis=1)
    print(f"pose error: max {pos.max():.2e} m, {ori.max():.2e} rad; end {pos[-1]:.2e} m, {ori[-1]:.2e} rad")
    assert pos.max() < 3e-3 and ori.max() < 2e-3, (pos.max(), ori.max())
    assert pos[-1] < 1e-3 and ori[-1] < 1e-4, (pos[-1], ori[-1])
    d0 = np.diag(sdu(r.jacobian(b.q0) @ np.linalg.inv(r.mass(b.q0)))[1])
    for q in res.q[:: len(res.q) // 40]:
        np.testing.assert_array_equal(np.diag(sdu(r.jacobian(q) @ np.linalg.inv(r.mass(q)))[1]), d0)
    e_hat = res.z[:, :6]
    late = res.t >= 0.5  # after the observer's transient
    assert np.abs(e_hat[late] - e[late]).max() < 0.2 * np.abs(e[late]).max() + 1e-5
    assert np.all(np.abs(res.tau) <= b.law.gains["tau_sat"] + 1e-12)
    assert np.abs(res.x[:, :3] - res.x[0, :3]).max() > 0.04  # it moved along the path
