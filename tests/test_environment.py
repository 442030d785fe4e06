"""Virtual walls (8.25)-(8.26): forces, no force step on switching on, passivity flag."""

import numpy as np
import pytest

from controllers import JointPD
from robots import get_robot
from sim import simulate
from sim.environment import Box, Environment, HalfSpace, WallError


def test_half_space_spring_damper_on_penetration_only():
    w = HalfSpace(stiffness=100.0, damping=2.0, point=[0.0, -0.2], normal=[0.0, 1.0])
    assert np.array_equal(w.force(np.array([0.0, -0.1]), np.zeros(2)), [0.0, 0.0])  # outside: arms
    f = w.force(np.array([0.1, -0.21]), np.array([0.0, -0.05]))  # 1 cm in, moving further in
    assert np.allclose(f, [0.0, 100.0 * 0.01 + 2.0 * 0.05])  # (8.25)
    f_out = w.force(np.array([0.1, -0.201]), np.array([0.0, 1.0]))  # leaving fast: never pulls
    assert np.array_equal(f_out, [0.0, 0.0])


def test_box_pushes_out_through_the_nearest_face():
    b = Box(stiffness=50.0, damping=0.0, center=[0.0, 0.0], half=[0.1, 0.05])
    b.force(np.array([1.0, 1.0]), np.zeros(2))  # arm
    f = b.force(np.array([0.02, 0.045]), np.zeros(2))  # 5 mm from the +y face
    assert np.allclose(f, [0.0, 50.0 * 0.005])


def test_no_force_step_when_switched_on_around_the_end_effector():
    r = get_robot("planar_rrr")
    env = Environment(r)
    q = np.array([0.0, 1.5, 1.5])
    x = r.fk(q)
    env.add("floor", HalfSpace(stiffness=100.0, damping=1.0, point=x + np.array([0.0, 0.01]), normal=[0.0, 1.0]))
    assert np.array_equal(env.joint_torque(0.0, q, np.zeros(3)), np.zeros(3))  # inside at switch-on
    q_out = np.array([0.0, 1.3, 1.3])  # end-effector moved above the surface: armed
    assert r.fk(q_out)[1] > x[1] + 0.01
    env.joint_torque(0.0, q_out, np.zeros(3))
    tau = env.joint_torque(0.0, q, np.zeros(3))  # back in: now it pushes, tau = J^T f (8.26)
    assert np.allclose(tau, r.jacobian(q).T @ np.array([0.0, 100.0 * 0.01]))
    env.update("floor", point=x + np.array([0.0, 0.02]))  # moved onto the end-effector: disarmed again
    assert np.array_equal(env.joint_torque(0.0, q, np.zeros(3)), np.zeros(3))


def test_wall_holds_a_pushing_arm():
    """A PD pushes the RRR arm's end-effector down into a floor: it rests where the spring
    balances the push (penetration = f / K_s) and stays near the surface."""
    r = get_robot("planar_rrr")
    q0 = np.array([0.0, 1.5, 1.5])
    x0 = r.fk(q0)
    env = Environment(r)
    env.add("floor", HalfSpace(stiffness=200.0, damping=2.0, point=x0 - [0.0, 0.005], normal=[0.0, 1.0]))
    push = np.array([0.0, -0.5])  # [N] on the end-effector, downwards
    law = JointPD(r, {"Kp": 0.0, "Kd": 0.01}, gravity_compensation=False)
    res = simulate(r, law, q0, duration=3.0, dt=1e-4, tau_ext=lambda t, q, qd: r.jacobian(q).T @ push + env.joint_torque(t, q, qd))
    y = res.x[:, 1]
    assert y.min() > x0[1] - 0.005 - 0.5 / 200.0 - 0.004  # bounded penetration
    assert y[-1] == pytest.approx(x0[1] - 0.005 - 0.5 / 200.0, abs=5e-4)  # static balance


def test_passivity_flag_colgate_schenkel():
    w = HalfSpace(stiffness=1000.0, damping=0.1, point=[0, 0], normal=[0, 1])
    assert w.passivity(1000.0, device_damping=0.7)["passive"] is True  # need 0.5 + 0.1
    assert w.passivity(1000.0, device_damping=0.5)["passive"] is False
    assert w.passivity(100.0, device_damping=0.7)["required_damping"] == pytest.approx(5.1)


def test_bad_walls_are_refused():
    with pytest.raises(WallError, match="stiffness"):
        HalfSpace(stiffness=float("nan"), point=[0, 0], normal=[0, 1])
    with pytest.raises(WallError, match="normal"):
        HalfSpace(point=[0, 0], normal=[0, 0])
    env = Environment(get_robot("planar_rrr"))
    env.add("a", Box(center=[0, 0], half=[0.1, 0.1]))
    with pytest.raises(WallError, match="half"):
        env.update("a", half=[-1.0, 0.1])
    assert np.array_equal(env.walls["a"].half, [0.1, 0.1])  # unchanged after the error
    with pytest.raises(WallError, match="no wall"):
        env.remove("b")
