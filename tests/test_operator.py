"""Operator models and the master-to-slave mapping."""

import numpy as np
import pytest

from controllers import ZeroTorque
from robots import get_robot
from sim import HardStops, SimOptions, simulate
from sim.operator import (
    OperatorError,
    RecordedForce,
    SinusoidalForces,
    TaskMapping,
    VirtualCoupling,
)


def test_section_7_4_forces():
    m, s = SinusoidalForces.section_7_4_master(), SinusoidalForces.section_7_4_slave()
    t = 0.3
    w = 2 * np.pi * t
    assert np.allclose(m(t, None, None), 1e-3 * np.array([np.sin(w), np.cos(w), np.sin(w)]), atol=1e-15)
    assert np.allclose(s(t, None, None), 1e-3 * np.array([np.cos(w), np.sin(w), np.cos(w)]), atol=1e-15)


def test_virtual_coupling_drags_the_end_effector_to_its_target():
    r = get_robot("planar_rrr")
    q0 = np.array([0.0, 1.5, 1.5])
    target = r.fk(q0) + np.array([0.02, -0.01])
    op = VirtualCoupling(r, target, stiffness=20.0, damping=5.0)  # well damped in task space
    res = simulate(r, ZeroTorque(r), q0, duration=3.0, dt=5e-4, tau_ext=op,
                   options=SimOptions(stops=HardStops(enabled=False)))
    assert np.linalg.norm(res.x[0] - target) > 0.02
    assert np.linalg.norm(res.x[-1] - target) < 1e-3
    op.move(r.fk(q0))
    assert np.allclose(op.force(q0, np.zeros(3)), 0.0)


def test_recorded_force(tmp_path):
    r = get_robot("omni_2d")
    p = tmp_path / "f.csv"
    p.write_text("t,fY,fZ\n0,0,0\n1,1.0,-2.0\n2,1.0,-2.0\n")
    op = RecordedForce(r, p)
    assert np.allclose(op.force(0.5), [0.5, -1.0]) and np.allclose(op.force(9.0), [1.0, -2.0])
    q = r.home
    assert np.allclose(op(0.5, q, np.zeros(2)), r.jacobian(q).T @ [0.5, -1.0])
    bad = tmp_path / "bad.csv"
    bad.write_text("t,fY\n0,0\n1,1\n")
    with pytest.raises(OperatorError, match="2 force columns"):
        RecordedForce(r, bad)


def test_mapping_puts_the_section_8_4_start_poses_into_coordination():
    """docs/model-notes.md: the master starts near (-0.029, 0.001) m, the slave near (0.000, 0.127) m."""
    master, slave = get_robot("omni_2d"), get_robot("planar_rrr")
    xm0, xs0 = master.fk(np.array([0.55, 0.43])), slave.fk(np.array([0.0, 1.57, 1.57]))
    assert np.allclose(xm0, [-0.029, 0.001], atol=1e-3) and np.allclose(xs0, [0.000, 0.127], atol=1e-3)
    th = 0.3
    R = np.array([[np.cos(th), -np.sin(th)], [np.sin(th), np.cos(th)]])
    for mp in (TaskMapping.coordinating(xm0, xs0), TaskMapping.coordinating(xm0, xs0, R, 2.0)):
        assert np.allclose(mp.to_slave(xm0), xs0, atol=1e-15)
        x = np.array([0.01, -0.02])
        assert np.allclose(mp.to_master(mp.to_slave(x)), x, atol=1e-15)
        v, f = np.array([0.3, -0.1]), np.array([1.5, 0.7])
        assert mp.force_to_master(f) @ v == pytest.approx(f @ mp.velocity_to_slave(v))  # power kept


def test_bad_mapping_refused():
    with pytest.raises(OperatorError, match="rotation"):
        TaskMapping([0, 0], [[1, 0], [0, -1]])  # a reflection
    with pytest.raises(OperatorError, match="scale"):
        TaskMapping([0, 0], scale=0.0)
