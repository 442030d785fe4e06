"""The compiled serial chain (robots/serial.py) against pinocchio, on every shipped arm.

pinocchio's methods of robots.urdf.UrdfRobot are the reference: kinematics, the pose task's
log and Jlog, M, the Christoffel C, G, U, the regressor, forward dynamics and the link-length
regressor W_j, at seeded random states inside the joint limits; and the complex steps that the
compiled laws take through the chain give the Jacobian and dJ/dtheta_k exactly.
"""

from pathlib import Path

import numpy as np
import pytest

from robots import get_robot
from robots import serial as S
from robots.dispatch import SERIAL

from .conftest import random_states

ARMS = [("planar_rrr_urdf", {}), ("panda", {}), ("panda", {"pose": True}), ("xarm7", {}), ("xarm7", {"pose": True}),
        ("ur5", {}), ("ur5", {"pose": True}), ("so101", {})]


def rel(a, b):
    return float(np.abs(np.asarray(a) - np.asarray(b)).max() / max(1.0, np.abs(np.asarray(b)).max()))


@pytest.mark.parametrize("name,options", ARMS)
def test_the_compiled_chain_is_pinocchios_model(name, options):
    r = get_robot(name, **options)
    assert r.model_id == SERIAL
    P = r.P
    for q, qd, v, a in random_states(r, 12, seed=5):
        # log's conditioning grows as 1 / (pi - theta): random states reach 3.1 rad, beyond the
        # 2.5 rad the pose task is meant for (robots.urdf), and lose up to two digits there
        near_pi = r.pose and np.linalg.norm(r.fk(q)[3:]) > 2.5
        assert rel(S.fk(q, P), r.fk(q)) < (1e-11 if near_pi else 1e-13)
        assert rel(S.jac(q, P), r.jacobian(q)) < (1e-11 if near_pi else 1e-13)
        assert rel(S.mass(q, P), r.mass(q)) < 1e-13
        assert rel(S.coriolis(q, qd, P), r.coriolis(q, qd)) < 1e-13
        assert rel(S.gravity(q, P), r.gravity(q)) < 1e-13
        assert abs(S.potential(q, P) - r.potential(q)) < 1e-12 * max(1.0, abs(r.potential(q)))
        p = 10 * r.n + (r.n if r.regress_friction else 0)
        assert rel(S.regressor(q, qd, v, a, P)[:, :p], r.regressor(q, qd, v, a)) < 1e-13
        assert rel(S.forward_dynamics(q, qd, a, P, r.fd), r.forward_dynamics(q, qd, a)) < 1e-12
        assert rel(S.vel_regressor(q, qd, P), r.velocity_regressor(q, qd)) < 1e-13
        # dJ/dt: pinocchio's for the position task; for the pose, robots.urdf's fourth-order
        # difference (about 1e-10 relative), which the compiled complex step is more exact than
        assert rel(S.jdot(q, qd, P), r.jacobian_dot(q, qd)) < (1e-13 if not r.pose else 1e-8)


@pytest.mark.parametrize("name,options", [("panda", {}), ("panda", {"pose": True}), ("ur5", {"pose": True})])
def test_complex_steps_through_the_chain_are_its_derivatives(name, options):
    """Im f(q + i h e_k) / h is column k of J, and Im J(q + i h e_k) / h is dJ/dtheta_k (its
    position rows), at random states and at the home pose (where the pose task's rotation is
    zero: the series forms of log and Jlog), against central differences of pinocchio's."""
    r = get_robot(name, **options)
    P = r.P
    states = [q for q, *_ in random_states(r, 4, seed=8, margin=0.3)] + [r.home]
    for q in states:
        J = r.jacobian(q)
        h = 1e-6
        for k in range(r.n):
            qc = q.astype(complex)
            qc[k] += 1e-30j
            assert rel(S.fk_any(qc, P).imag / 1e-30, J[:, k]) < 1e-12
            e = np.zeros(r.n)
            e[k] = h
            dJ = (r.jacobian(q + e) - r.jacobian(q - e)) / (2 * h)
            H = S.djac_any(q, P)[k]
            rows = slice(0, 3) if r.pose else slice(None)
            assert rel(S.jac_any(qc, P).imag[rows] / 1e-30, dJ[rows]) < 1e-8
            assert rel(H[rows], dJ[rows]) < 1e-8
            if r.pose:
                assert np.isnan(H[3:]).all()  # not defined for the orientation (the one caller refuses m > 3)


def test_log_and_jlog_are_pinocchios_near_and_away_from_zero():
    """log3 and Jlog3 of rotations of angle 1e-9 to 2.5 rad about random axes, on both sides of
    the series threshold, equal pinocchio's (log3, Jlog3)."""
    import pinocchio as pin

    rng = np.random.default_rng(3)
    for theta in (1e-9, 1e-5, 0.01, 0.0141, 0.0142, 0.02, 0.5, 1.5, 2.5):
        for _ in range(3):
            axis = rng.normal(size=3)
            axis /= np.linalg.norm(axis)
            R = pin.exp3(theta * axis)
            assert rel(S.log3(R), pin.log3(R)) < 1e-13
            assert rel(S.jlog3(R), pin.Jlog3(R)) < 1e-12


PRISMATIC = """<?xml version="1.0"?>
<robot name="rp">
  <link name="base"/>
  <link name="a"><inertial><origin xyz="0.1 0 0"/><mass value="1"/>
    <inertia ixx="0.01" ixy="0" ixz="0" iyy="0.01" iyz="0" izz="0.01"/></inertial></link>
  <link name="b"><inertial><origin xyz="0 0 0"/><mass value="0.5"/>
    <inertia ixx="0.01" ixy="0" ixz="0" iyy="0.01" iyz="0" izz="0.01"/></inertial></link>
  <joint name="j1" type="revolute"><parent link="base"/><child link="a"/><axis xyz="0 0 1"/>
    <limit lower="-2" upper="2" effort="10" velocity="2"/></joint>
  <joint name="j2" type="prismatic"><parent link="a"/><child link="b"/><origin xyz="0.2 0 0"/><axis xyz="1 0 0"/>
    <limit lower="0" upper="0.3" effort="10" velocity="1"/></joint>
</robot>
"""


def test_an_arm_that_is_not_a_revolute_chain_runs_through_pinocchio(tmp_path):
    """A prismatic joint: no compiled chain (model id -1), the laws run their NumPy reference."""
    path = tmp_path / "rp.urdf"
    path.write_text(PRISMATIC)
    r = get_robot(f"urdf:{path}", axes="xy")
    assert r.model_id == -1 and r.P.shape == (10 * r.n + len(r.kin_names),)


def _psi_plain(r, q):
    """The swivel angle from pinocchio's joint placements, written plainly (normalised vectors,
    numpy's arctan2): the elbow sub-task's independent reference."""
    import pinocchio as pin

    pin.forwardKinematics(r.model, r.data, q)
    ps, pe, pw = (np.array(r.data.oMi[j + 1].translation) for j in (1, 3, 5))
    a = (pw - ps) / np.linalg.norm(pw - ps)
    d = (pe - ps) - ((pe - ps) @ a) * a
    up = np.array([0.0, 0.0, 1.0])
    v = up - (up @ a) * a
    d, v = d / np.linalg.norm(d), v / np.linalg.norm(v)
    return float(np.arctan2(np.cross(v, d) @ a, v @ d))


@pytest.mark.parametrize("name", ["panda", "xarm7"])
def test_the_elbow_angle_is_the_elbows_swivel_about_the_shoulder_wrist_line(name):
    """The elbow sub-task (controllers.subtasks.ElbowAngle, compiled row 6): y_s and J_s from the
    compiled chain and from the NumPy reference on pinocchio equal the swivel angle computed
    plainly from pinocchio's joint placements, and J_s its central differences, at random states;
    turning the arm about the shoulder-wrist line by its self-motion changes psi by that angle."""
    from controllers.subtasks import ElbowAngle, evaluate, evaluate_reference

    r = get_robot(name)
    st = [ElbowAngle(target=0.1)]
    for q, *_ in random_states(r, 8, seed=17, margin=0.3):
        psi = _psi_plain(r, q)
        y, J = evaluate(st, r, q)
        yr, Jr = evaluate_reference(st, get_robot(name, compiled=False), q)
        assert abs(y[0] - (psi - 0.1)) < 1e-12 and abs(yr[0] - (psi - 0.1)) < 1e-12, (y, yr, psi)
        h = 1e-6
        fd = np.array([(_psi_plain(r, q + h * e) - _psi_plain(r, q - h * e)) / (2 * h) for e in np.eye(r.n)])
        assert rel(J[0], fd) < 1e-7 and rel(Jr[0], fd) < 1e-7, (J[0], fd)
        assert rel(J[0], Jr[0]) < 1e-12


def test_the_elbow_sub_task_needs_a_urdf_arm():
    from controllers import NullSpaceLaw
    from controllers.subtasks import ElbowAngle, SubtaskError

    with pytest.raises(SubtaskError, match="needs a URDF arm"):
        NullSpaceLaw(get_robot("planar_rrr"), {}, [ElbowAngle()])
    with pytest.raises(SubtaskError, match="shoulder < elbow < wrist"):
        NullSpaceLaw(get_robot("panda"), {}, [ElbowAngle(shoulder=3, elbow=1)])


def test_chapter_3_swings_the_pandas_elbow_while_the_hand_holds_its_pose():
    """Chapter 3 (3.9), (3.15) on the Panda's 6-D pose with the elbow sub-task: the reference
    holds the hand at its home pose and the sub-task asks the elbow 0.3 rad round the
    shoulder-wrist line (a step: y_s(0) = 0.3 rad). The one redundant DOF turns the elbow there
    (y_s below 1 mrad at 3 s; psi computed plainly moved 0.3 rad) while the hand stays put (the
    step's transient moves it 2 mm/mrad at most, 5e-6 at the end, seen); the compiled law equals its
    NumPy reference (rate estimates by differences instead of the complex step) at states of the run."""
    import scenarios
    from sim import simulate

    base = scenarios.load(str(Path(__file__).resolve().parents[1] / "examples" / "scenarios" / "ch3-panda-pose.toml"))
    r = get_robot("panda", pose=True)
    psi0 = _psi_plain(r, np.asarray(base.q0))
    home = list(r.fk(np.asarray(base.q0)))
    sc = scenarios.with_overrides(base, {
        "duration": 3.0, "plant": {}, "subtasks": [{"type": "elbow", "target": psi0 + 0.3}],
        "trajectory": {"type": "min_jerk", "waypoints": [home, home], "times": [0.0, 3.0]}})
    b = scenarios.build(sc)
    res = simulate(b.plant, b.law, b.q0, b.qd0, **b.sim_kwargs())
    assert res.info["engine"] == "compiled"
    ys = np.abs(res.diag["ys"])
    e = np.linalg.norm(res.diag["e"], axis=1)
    assert ys[0] == pytest.approx(0.3, abs=1e-9) and ys[-1] < 1e-3, (ys[0], ys[-1])
    assert _psi_plain(r, res.q[-1]) - psi0 == pytest.approx(0.3, abs=1e-3)
    assert e.max() < 5e-3 and e[-1] < 2e-5, (e.max(), e[-1])
    ref = b.sim_kwargs()["reference"]
    for i in (0, 500, 1500):
        q, qd, t = res.q[i], res.qd[i], res.t[i]
        a = b.law.compute(t, q, qd, ref(t), np.zeros(0))
        c = b.law.reference_compute(t, q, qd, ref(t), np.zeros(0))
        assert rel(a.tau, c.tau) < 1e-9, (i, a.tau, c.tau)
