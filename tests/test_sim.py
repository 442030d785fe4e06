"""The closed-loop simulator: integrator orders, energy, sampled mode, options and bad input."""

import numpy as np
import pytest
from scipy.integrate import solve_ivp

from controllers import JointPD, Law, LawOutput, ZeroTorque
from robots import JointLimitError, get_robot
from sim import HardStops, Plant, SimOptions, SimulationError, integrate, simulate


# -- integrators ---------------------------------------------------------------------------
@pytest.mark.parametrize("method,order", [("ode3", 3), ("rk4", 4)])
def test_order_of_convergence_known_solution(method, order):
    """y'' = -y with y(0) = 1, y'(0) = 0: y = cos t. Error ratio when halving h ~ 2^order."""
    f = lambda t, y: np.array([y[1], -y[0]])  # noqa: E731
    errs = []
    for h in (0.1, 0.05, 0.025):
        _, ys = integrate(f, 0.0, np.array([1.0, 0.0]), h, round(2.0 / h), method)
        errs.append(abs(ys[-1, 0] - np.cos(2.0)))
    rates = np.log2(np.array(errs[:-1]) / np.array(errs[1:]))
    assert np.all(np.abs(rates - order) < 0.2), rates


@pytest.mark.parametrize("method,order", [("ode3", 3), ("rk4", 4)])
def test_compiled_plant_order_against_solve_ivp(method, order):
    """A 2-link arm under gravity (planar_nlink) integrated by the compiled plant; reference:
    scipy's adaptive solve_ivp at rtol 1e-12."""
    r = get_robot("planar_nlink", n=2, gravity=9.81)
    p = Plant(r, HardStops(enabled=False))
    y0 = np.array([0.3, -0.4, 0.5, 0.2])
    ref = solve_ivp(lambda t, y: np.concatenate([y[2:], p.accel(y[:2], y[2:], np.zeros(2))]),
                    (0, 0.5), y0, rtol=1e-12, atol=1e-12, method="DOP853").y[:, -1]
    errs = []
    for h in (4e-3, 2e-3, 1e-3):
        y = y0.copy()
        assert p.steps(y, np.zeros(2), h, round(0.5 / h), method) == (0, -1)
        errs.append(np.abs(y - ref).max())
    rates = np.log2(np.array(errs[:-1]) / np.array(errs[1:]))
    assert np.all(np.abs(rates - order) < 0.35), rates


# -- energy ----------------------------------------------------------------------------------
# An unforced, frictionless arm integrated with RK4 at h = 0.1 ms for 10 s conserves its energy
# up to RK4's truncation error and the roundoff of N = 1e5 steps. The bound is derived from
# both, in the test itself: the truncation error at h is estimated by Richardson from a second
# run at 2h (|E(2h) - E(h)| / (2^4 - 1), RK4 being of order 4), the roundoff as a random walk
# of sqrt(N) eps; with a factor 10 of margin. For these smooth motions both terms are at
# rounding level (drifts of 5e-15 to 1.3e-14 seen, bounds about 7e-13).
def _drift(robot, q0, qd0, stops, seconds=10.0, h=1e-4):
    p = Plant(robot, stops)
    e0 = p.energy(q0, qd0)
    n = robot.n
    out = []
    for step in (h, 2 * h):
        y = np.concatenate([q0, qd0])
        status = p.steps(y, np.zeros(n), step, round(seconds / step), "rk4")
        assert status == (0, -1)
        out.append((p.energy(y[:n], y[n:]) - e0) / abs(e0))
        if step == h:
            y_h = y
    drift, drift_2h = out
    bound = 10 * (abs(drift_2h - drift) / 15 + np.sqrt(seconds / h) * np.finfo(float).eps)
    return abs(drift), bound, y_h


@pytest.mark.parametrize("name", ["planar_rrr", "planar_nlink"])
def test_energy_conserved_planar(name):
    """Unforced, frictionless, no stops needed (horizontal plane), RK4 at 0.1 ms over 10 s (the
    N-link arm over 2.5 s: its generic compiled forms take ~80 us a step, 10 s cost 10 s)."""
    r = get_robot(name, n=3) if name == "planar_nlink" else get_robot(name)
    drift, bound, y = _drift(r, r.home, np.array([0.3, -0.2, 0.25]), HardStops(enabled=False),
                             seconds=2.5 if name == "planar_nlink" else 10.0)
    assert drift < bound < 1e-12, (drift, bound)
    assert np.abs(y[r.n:]).max() > 0.05  # it really moved


def test_energy_conserved_nlink_under_gravity():
    """A 3-link pendulum chain swinging freely in a vertical plane (the stops are never reached),
    over 2.5 s (several swings)."""
    r = get_robot("planar_nlink", n=3, gravity=9.81, limits=None)
    r = r.replace(limits=type(r.limits)(q_min=np.full(3, -50.0), q_max=np.full(3, 50.0), tau_max=np.ones(3)))
    drift, bound, y = _drift(r, np.array([-1.2, 0.3, 0.2]), np.zeros(3), HardStops(enabled=False), seconds=2.5)
    assert np.abs(y[3:]).max() > 1.0  # it swings
    assert drift < bound < 1e-12, (drift, bound)


@pytest.mark.parametrize("name", ["omni", "omni_2d"])
def test_energy_conserved_omni_without_gravity(name):
    """The Omni's inertia and Christoffel C alone (k8 = k9 = k10 = 0): it drifts slowly and
    stays inside its limits, so no stop is touched."""
    r = get_robot(name)
    phi = r.phi_dyn.copy()
    phi[-3:] = 0.0  # gravity constants are the last three in both models
    r = r.replace(phi_dyn=phi)
    qd0 = np.array([0.04, -0.03, 0.02])[: r.n]
    drift, bound, y = _drift(r, r.home, qd0, HardStops(enabled=False))
    assert drift < bound < 1e-12, (drift, bound)
    assert np.all(y[: r.n] > r.limits.q_min) and np.all(y[: r.n] < r.limits.q_max)


@pytest.mark.parametrize("name", ["omni", "omni_2d"])
def test_energy_conserved_omni_with_gravity_and_elastic_stops(name):
    """With gravity the unforced Omni falls onto its stops (M is indefinite beyond them). With
    undamped stops the energy (including the stop springs) is conserved; the impacts limit RK4
    at 0.1 ms to about 5e-6 here (the stop forces are not smooth, so RK4 is not of order 4
    through them and Richardson's estimate does not apply): the bound stays 1e-5 (see docs/testing.md)."""
    r = get_robot(name)
    drift, _, _ = _drift(r, r.home, np.array([0.3, -0.2, 0.1])[: r.n], HardStops(damping=0.0))
    assert drift < 1e-5


# -- sampled mode ------------------------------------------------------------------------------
def test_sampled_pd_matches_discrete_closed_form():
    """1-DOF: I qdd = tau, PD at T with zero-order hold. Exact discretization:
    x_{k+1} = (A - B K) x_k with A = [[1, T], [0, 1]], B = [T^2/(2 I), T/I], K = [Kp, Kd]."""
    r = get_robot("planar_nlink", n=1, masses=[0.5], com=[0.1], inertias=[0.002], lengths=[0.2])
    I = r.mass(np.zeros(1))[0, 0]
    Kp, Kd, T = 0.8, 0.01, 1e-2
    law = JointPD(r, {"Kp": Kp, "Kd": Kd}, gravity_compensation=False)
    ref = np.zeros((2, 1))
    res = simulate(r, law, [0.5], [0.0], duration=1.0, dt=T / 10, mode="sampled", rate=1 / T,
                   reference=lambda t: ref, options=SimOptions(method="rk4", stops=HardStops(enabled=False)))
    A = np.array([[1.0, T], [0.0, 1.0]])
    B = np.array([[T * T / (2 * I)], [T / I]])
    Acl = A - B @ np.array([[Kp, Kd]])
    x = np.array([0.5, 0.0])
    expected = [x]
    for _ in range(len(res.t) - 1):
        x = Acl @ x
        expected.append(x)
    expected = np.array(expected)
    assert np.allclose(res.q[:, 0], expected[:, 0], atol=1e-12)
    assert np.allclose(res.qd[:, 0], expected[:, 1], atol=1e-10)
    assert abs(res.q[-1, 0]) > 1e-4  # not trivially at rest


def test_continuous_mode_against_solve_ivp():
    """PD with gravity compensation on the Omni: ODE3 at 1 ms vs solve_ivp at rtol 1e-11."""
    r = get_robot("omni")
    law = JointPD(r, {"Kp": 0.5, "Kd": 0.02})
    q0 = np.array([0.1, 0.5, 0.2])
    ref = np.zeros((2, 3))
    ref[0] = [0.3, 0.8, 0.0]
    res = simulate(r, law, q0, duration=1.0, dt=1e-3, reference=lambda t: ref)
    p = Plant(r)

    def f(t, y):
        tau = law.compute(t, y[:3], y[3:], ref, np.zeros(0)).tau
        return np.concatenate([y[3:], p.accel(y[:3], y[3:], tau)])

    sol = solve_ivp(f, (0, 1.0), np.concatenate([q0, np.zeros(3)]), rtol=1e-11, atol=1e-12, method="DOP853")
    assert np.abs(res.q[-1] - sol.y[:3, -1]).max() < 1e-6
    assert np.abs(res.q[-1] - q0).max() > 0.05


def test_continuous_law_state_is_integrated():
    """A law with internal state zdot = e (an integrator) has z(t) = the integral of e."""

    class Integrator(Law):
        name = "integrator-test"
        ref_space = "joint"

        @property
        def n_z(self):
            return self.robot.n

        def compute(self, t, q, qd, ref, z):
            return LawOutput(np.zeros(self.robot.n), np.full(self.robot.n, np.cos(t)), {})

    r = get_robot("planar_rrr")
    res = simulate(r, Integrator(r), r.home, duration=2.0, dt=1e-2)
    assert np.allclose(res.z[-1], np.sin(2.0), atol=1e-7)  # ODE3 error ~ h^3


@pytest.mark.parametrize("fast", [True, False])
def test_sampled_mode_advances_the_law_state_by_forward_euler(fast):
    """Sampled mode: z_{k+1} = z_k + T zdot_k with zdot_k the law's output at sample k (the
    realtime loop does the same). An adaptive Chapter 3 law at 4 kHz, both engines."""
    from controllers.null_space import NullSpaceLaw
    from controllers.subtasks import JointTarget
    from controllers.trajectories import thesis_3_40

    r = get_robot("planar_rrr")
    law = NullSpaceLaw(r, {"alpha": 2.0, "Kr": 0.5, "ks": 2.0, "Gamma": 50.0}, [JointTarget(0, 0.5)], adaptive=True,
                       phi_hat0=0.8 * r.phi)
    T, traj = 2.5e-4, thesis_3_40()
    res = simulate(r, law, [0.0, 1.5, 1.5], duration=0.05, dt=T / 5, mode="sampled", rate=1 / T, reference=traj,
                   options=SimOptions(method="rk4"), fast=fast)
    assert res.info["engine"] == ("compiled" if fast else "python")
    assert len(res.t) == 201 and np.allclose(np.diff(res.t), T, rtol=1e-12)
    zdot = np.array([law.compute(t, q, qd, traj(t), z).zdot for t, q, qd, z in zip(res.t, res.q, res.qd, res.z, strict=True)])
    assert np.abs(res.z[-1] - res.z[0]).max() > 1e-3 * np.abs(res.z[0]).max()  # the estimates did move
    step = res.z[1:] - res.z[:-1]
    assert np.allclose(step, T * zdot[:-1], rtol=1e-9, atol=1e-15)


# -- options -------------------------------------------------------------------------------------
def test_seeded_noise_reproducible_and_distinct():
    r = get_robot("planar_rrr")
    law = JointPD(r, {"Kp": 0.5, "Kd": 0.02})
    opts = lambda s: SimOptions(noise_q=1e-3, noise_qd=1e-2, seed=s)  # noqa: E731
    a = simulate(r, law, r.home, duration=0.2, options=opts(1))
    b = simulate(r, law, r.home, duration=0.2, options=opts(1))
    c = simulate(r, law, r.home, duration=0.2, options=opts(2))
    assert np.array_equal(a.q, b.q) and np.array_equal(a.tau, b.tau)
    assert np.abs(a.tau - c.tau).max() > 1e-5


def test_torque_saturation():
    r = get_robot("planar_rrr")
    law = JointPD(r, {"Kp": 50.0, "Kd": 0.1})
    ref = np.zeros((2, 3))
    ref[0] = r.home + 0.5
    res = simulate(r, law, r.home, duration=0.1, reference=lambda t: ref, options=SimOptions(saturate=True))
    assert np.abs(res.tau_cmd).max() > 1.0
    assert np.abs(res.tau).max() <= r.limits.tau_max.max() + 1e-15


def test_hard_stop_holds_the_joint():
    """A PD pushing joint 2 of the RRR arm 0.5 rad beyond its limit with 0.3 N m: the impact
    overshoots the stop by less than 0.1 rad and the joint comes to rest within 0.03 rad."""
    r = get_robot("planar_rrr")
    law = JointPD(r, {"Kp": 5.0, "Kd": 0.05})
    ref = np.zeros((2, 3))
    ref[0] = [0.0, 3.3, 0.0]
    res = simulate(r, law, [0.0, 2.5, 0.0], duration=3.0, reference=lambda t: ref,
                   options=SimOptions(saturate=True))
    assert res.q[:, 1].max() < 2.8 + 0.1
    assert 2.8 < res.q[-1, 1] < 2.8 + 0.03  # resting in the stop


def test_quantization_seen_by_law():
    class Spy(Law):
        name = "spy"
        ref_space = "joint"

        def compute(self, t, q, qd, ref, z):
            return LawOutput(np.zeros(self.robot.n), np.zeros(0), {"q_meas": q.copy()})

    r = get_robot("planar_rrr")
    res_q = 2 * np.pi / 4096  # AS5045 encoders of Section 2.2.2
    res = simulate(r, Spy(r), [0.1234, 1.5, 1.5], [0.3, 0, 0], duration=0.1, options=SimOptions(quantization=res_q))
    qm = res.diag["q_meas"]
    assert np.allclose(qm / res_q, np.round(qm / res_q), atol=1e-9)
    assert np.abs(qm - res.q).max() <= res_q / 2 + 1e-12


# -- bad input ---------------------------------------------------------------------------------
def test_initial_state_outside_limits():
    r = get_robot("omni")
    with pytest.raises(JointLimitError, match="theta3") as err:
        simulate(r, ZeroTorque(r), [0.0, 0.0, -1.5], duration=0.1)
    assert err.value.value == -1.5 and err.value.lower == r.limits.q_min[2]


def test_step_must_divide_duration():
    r = get_robot("planar_rrr")
    with pytest.raises(ValueError, match="does not divide"):
        simulate(r, ZeroTorque(r), r.home, duration=1.0, dt=0.3)
    with pytest.raises(ValueError, match="does not divide"):
        simulate(r, ZeroTorque(r), r.home, duration=1.0, dt=1e-3, mode="sampled", rate=300.0)


@pytest.mark.parametrize("mode", ["continuous", "sampled"])
def test_nan_torque_stops_with_time_and_joint(mode):
    class Bad(Law):
        name = "bad"
        ref_space = "joint"

        def compute(self, t, q, qd, ref, z):
            tau = np.zeros(self.robot.n)
            if t >= 0.05:
                tau[2] = np.nan
            return LawOutput(tau, np.zeros(0), {})

    r = get_robot("planar_rrr")
    with pytest.raises(SimulationError) as err:
        simulate(r, Bad(r), r.home, duration=0.1, mode=mode, rate=1000.0 if mode == "sampled" else None)
    e = err.value
    assert e.joint == "theta3"
    assert e.t == pytest.approx(0.05, abs=1.5e-3)
    assert "theta3" in str(e) and "0.05" in str(e)
    # the samples before the failure are kept
    assert e.result is not None and e.result.t[-1] == pytest.approx(0.05, abs=1.5e-3)


def test_diverging_state_stops_with_time_and_joint():
    """A huge torque on the Omni's joint 1 blows the state up; the error names when and where."""

    class Kick(Law):
        name = "kick"
        ref_space = "joint"

        def compute(self, t, q, qd, ref, z):
            return LawOutput(np.array([1e200, 0.0, 0.0]), np.zeros(0), {})

    r = get_robot("omni")
    with pytest.raises(SimulationError) as err:
        simulate(r, Kick(r), r.home, duration=0.1, mode="sampled", rate=1000.0)
    assert err.value.joint == "theta1"
    assert 0 < err.value.t <= 0.1
