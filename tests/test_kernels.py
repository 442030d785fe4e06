"""The compiled kernels of the Chapter 5, Chapter 6 and joint-PD laws (controllers.law_kernels)
against their NumPy references, at random states and along closed-loop runs.

(The Chapter 3 and 4 kernels are tested the same way in tests/test_laws.py.)"""

import numpy as np
import pytest

import scenarios
from controllers import law_kernels as L
from controllers.joint_pd import JointPD
from controllers.output_feedback import OutputFeedbackLaw, sdu
from controllers.robust import RobustLaw
from controllers.trajectories import Sines, thesis_5_39, thesis_6_11
from robots import get_robot
from sim import simulate

OMNI = get_robot("omni")
OMNI2 = get_robot("omni_2d")


def _states(robot, count, seed):
    rng = np.random.default_rng(seed)
    lim = robot.limits
    for _ in range(count):
        yield rng.uniform(lim.q_min, lim.q_max), rng.standard_normal(robot.n), rng.uniform(0.0, 20.0), rng


def _compare(law, traj, z_of, seed, count=200):
    """Torque, state derivative and every diagnostic of the kernel against the reference, to
    1e-10 relative to the quantity's size (about 1e-14 is seen; ch5's J-hat solve loses up to
    three digits near singular configurations)."""
    worst = 0.0
    for q, qd, t, rng in _states(law.robot, count, seed):
        ref = traj(t)
        z = z_of(law, q, qd, ref, rng)
        a = law.compute(t, q, qd, ref, z)
        b = law.reference_compute(t, q, qd, ref, z)
        assert set(a.diag) == set(b.diag)
        for x, y in [(a.tau, b.tau), (a.zdot, b.zdot)] + [(a.diag[k], b.diag[k]) for k in b.diag]:
            x, y = np.asarray(x, float), np.asarray(y, float)
            err = np.abs(x - y).max() / max(np.abs(y).max(), 1e-300) if y.size else 0.0
            worst = max(worst, err)
    assert worst <= 1e-10, worst
    return worst


def _robust_z(law, q, qd, ref, rng):
    z = law.initial_state(q, qd, ref)
    n, pk = law.robot.n, law.pk
    z[: 2 * n] = 0.1 * rng.standard_normal(2 * n)  # integral of r, Pi
    z[2 * n : 2 * n + pk] = rng.uniform(law.lo, law.hi)
    # a third of the states with an estimate on a bound: the projection (5.18) acts
    if rng.uniform() < 0.33:
        z[2 * n] = law.lo[0] if rng.uniform() < 0.5 else law.hi[0]
    return z


def test_ch5_kernel_equals_the_numpy_reference():
    law = RobustLaw(OMNI, {"alpha": [40.0, 30.0, 20.0], "K": [0.12, 0.03, 0.02], "Gamma_j": 2.0, "beta": 0.1},
                    phi_j0=[0.1, 0.1], phi_j_min=[0.05, 0.05], phi_j_max=[0.25, 0.25])
    _compare(law, thesis_5_39(), _robust_z, seed=1)
    # the projection is exercised: some updates are blocked at a bound, as (5.18) says
    blocked = 0
    for q, qd, t, rng in _states(OMNI, 200, seed=1):
        ref = thesis_5_39()(t)
        z = _robust_z(law, q, qd, ref, rng)
        mu = 2.0 * OMNI.velocity_regressor(q, qd).T @ (ref[0] - OMNI.fk(q))
        d = law.compute(t, q, qd, ref, z).zdot[6:8]
        on = (z[6:8] <= law.lo) & (mu < 0) | (z[6:8] >= law.hi) & (mu > 0)
        assert np.all(d[on] == 0.0) and np.allclose(d[~on], mu[~on], rtol=1e-12, atol=1e-15)
        blocked += int(on.sum())
    assert blocked >= 10


def _ofb_z(law, q, qd, ref, rng):
    return 0.02 * rng.standard_normal(law.n_z)


@pytest.mark.parametrize("robot", ["omni_2d", "omni"])
def test_ch6_kernel_equals_the_numpy_reference_both_signs_of_d(robot):
    """Over the whole joint range D of (6.3) takes both signs (the kernel's pivots' signs
    against the reference's full SDU decomposition)."""
    r = get_robot(robot)
    law = OutputFeedbackLaw(r, {"K": 4.0, "alpha1": 10.0, "alpha2": 10.0, "epsilon": 0.01, "tau_sat": 0.4})
    traj = thesis_6_11() if r.m == 2 else thesis_5_39()
    _compare(law, traj, _ofb_z, seed=2)
    signs = {tuple(law.compute(0.0, q, qd, traj(t), np.zeros(law.n_z)).diag["D"]) for q, qd, t, _ in _states(r, 200, 3)}
    assert len(signs) >= 2, signs


def test_ch6_kernel_signs_are_the_sdu_decomposition():
    rng = np.random.default_rng(4)
    for _ in range(50):
        A = rng.standard_normal((3, 3))
        assert np.array_equal(L.sdu_signs(A), np.diag(sdu(A)[1]))
    assert np.all(np.isnan(L.sdu_signs(np.array([[0.0, 1.0], [1.0, 0.0]]))))  # no SDU: a fault in the loop


@pytest.mark.parametrize("gravity", [True, False])
def test_joint_pd_kernel_equals_the_numpy_reference(gravity):
    law = JointPD(OMNI, {"Kp": [1.0, 2.0, 3.0], "Kd": [0.05, 0.04, 0.03]}, gravity_compensation=gravity)
    traj = Sines([0.0, 0.5, 0.4], [[0, 0.2, 2.0, 0.0, 0.0], [2, 0.1, 3.0, 0.5, 1.0]])
    _compare(law, traj, lambda *a: np.zeros(0), seed=5)


@pytest.mark.parametrize("compiled", [False, True], ids=["pinocchio", "serial"])
def test_a_law_on_a_urdf_robot_runs_its_numpy_reference_or_its_compiled_chain(compiled):
    """A URDF arm through pinocchio (``compiled = false``): the law runs its NumPy reference; on
    its compiled chain (robots.serial), the kernel. Both give PD plus pinocchio's gravity."""
    urdf = get_robot("omni_urdf", compiled=compiled)
    law = JointPD(urdf, {"Kp": 1.0, "Kd": 0.05})
    assert law.compiled == compiled and law.kernel_ready == compiled
    q = np.array([0.1, 0.5, 0.3])
    out = law.compute(0.0, q, np.zeros(3), np.array([[0.0, 0.5, 0.4], [0.0] * 3]), np.zeros(0))
    ref = get_robot("omni_urdf", compiled=False).gravity(q)
    assert out.tau == pytest.approx(ref + np.array([-0.1, 0.0, 0.1]), abs=1e-12)


@pytest.mark.parametrize("sid", ["ch5-robust", "ch6-ofb", "ch6-ofb-gravity"])
def test_the_compiled_simulator_runs_ch5_and_ch6_as_the_python_loop_with_the_numpy_law(sid):
    """sim._fast with the kernel against the Python loop with reference_compute, 2 s of the
    scenario (ODE3 at 1 ms): the loop and the law together."""
    b = scenarios.build(scenarios.load(sid))
    kw = dict(b.sim_kwargs(), duration=2.0)
    numpy_law = b.law.with_gains({})
    numpy_law.compiled = False
    a = simulate(b.robot, b.law, b.q0, b.qd0, **kw)
    c = simulate(b.robot, numpy_law, b.q0, b.qd0, fast=False, **kw)
    assert a.info["engine"] == "compiled" and c.info["engine"] == "python"
    assert np.abs(a.q - c.q).max() <= 1e-9
    assert np.abs(a.tau - c.tau).max() <= 1e-8 * np.abs(c.tau).max()
    assert np.abs(a.z - c.z).max() <= 1e-8 * np.abs(c.z).max()
