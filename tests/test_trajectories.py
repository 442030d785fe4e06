"""Trajectories and sub-tasks: derivatives and Jacobians against finite differences."""

import numpy as np
import pytest

from controllers import subtasks as ST
from controllers.trajectories import (
    Sines,
    TrajectoryError,
    from_csv,
    in_plane,
    min_jerk,
    thesis_3_40,
    thesis_4_27,
    thesis_6_11,
)
from robots import get_robot


def _check_derivatives(traj, times, tol=1e-7):
    h = 1e-5
    for t in times:
        v = traj(t)
        for d in range(3):
            fd = (traj(t + h)[d] - traj(t - h)[d]) / (2 * h)
            assert np.allclose(v[d + 1], fd, atol=tol * max(1.0, np.abs(v[d + 1]).max())), (t, d)


def test_thesis_trajectories_values():
    t = 3.7
    assert np.allclose(thesis_3_40()(t)[0], [0.02 * np.sin(0.1 * t), 0.15 - 0.02 * np.cos(0.1 * t)], atol=1e-15)
    g = 1 - np.exp(-0.1 * t)
    assert np.allclose(thesis_4_27()(t)[0], [0.017 + 0.02 * np.sin(0.1 * t) * g, 0.1905 - 0.02 * np.cos(0.1 * t) * g], atol=1e-15)
    assert np.allclose(thesis_6_11()(t)[0], [-0.08 - 0.02 * np.cos(0.1 * t), -0.04 + 0.02 * np.sin(0.1 * t)], atol=1e-15)


@pytest.mark.parametrize("make", [thesis_3_40, thesis_4_27, thesis_6_11])
def test_thesis_trajectory_derivatives(make):
    _check_derivatives(make(), [0.0 + 1e-4, 1.3, 17.0, 42.5])


def test_sines_with_fast_ramp_derivatives():
    tr = Sines([0.1, -0.2], [(0, 0.05, 2.0, 0.3, 1.5), (1, 0.02, 5.0, -1.0, 0.0), (0, 0.01, 7.0, 0.0, 3.0)])
    _check_derivatives(tr, [0.05, 0.7, 2.2], tol=1e-6)


@pytest.mark.parametrize("make", [thesis_3_40, thesis_4_27])
def test_a_planar_thesis_trajectory_in_a_plane_of_the_workspace(make):
    """(3.40) and (4.27) carried into a tilted plane: x_d = origin + X u + Y v with its three
    derivatives (each the planar one's along u and v), still a sum of ramped sines; for a pose
    task three zeros follow."""
    planar = make()
    o = np.array([0.3, -0.1, 0.45])
    c, s_ = np.cos(0.4), np.sin(0.4)
    u, v = np.array([c, s_, 0.0]), np.array([-s_ * 0.6, c * 0.6, 0.8])
    lifted = in_plane(planar, o, u, v)
    assert lifted.m == 3 and isinstance(lifted, Sines)
    for t in (0.0, 2.3, 17.0, 61.0):
        p, q = lifted(t), planar(t)
        np.testing.assert_allclose(p[0], o + q[0, 0] * u + q[0, 1] * v, atol=1e-15)
        for d in (1, 2, 3):
            np.testing.assert_allclose(p[d], q[d, 0] * u + q[d, 1] * v, atol=1e-15)
    _check_derivatives(lifted, [0.0 + 1e-4, 1.3, 17.0])
    pose = in_plane(planar, o, u, v, m=6)
    assert pose.m == 6
    np.testing.assert_allclose(pose(5.0)[:, :3], lifted(5.0), atol=0)
    assert not pose(5.0)[:, 3:].any()


def test_a_plane_that_is_not_orthonormal_is_refused_by_name():
    with pytest.raises(TrajectoryError, match="orthonormal"):
        in_plane(thesis_3_40(), [0, 0, 0], [1, 0, 0], [1, 1, 0])
    with pytest.raises(TrajectoryError, match="origin"):
        in_plane(thesis_3_40(), [0, np.nan, 0], [1, 0, 0], [0, 1, 0])
    import scenarios

    base = scenarios.load("ch5-robust")  # (5.39) is 3D already
    with pytest.raises(scenarios.ScenarioError, match=r"trajectory\.plane: only a planar trajectory"):
        scenarios.build(scenarios.with_overrides(base, {"trajectory.plane": {"origin": [0, 0, 0], "u": [1, 0, 0],
                                                                             "v": [0, 1, 0]}}))


def test_a_urdf_arm_follows_the_thesis_path_in_a_plane():
    """ch4-panda-position with (3.40) carried into the vertical plane through the hand's home
    position (X along the world's Y, Y along Z): a 3-coordinate task the scenario builds, whose
    path starts there."""
    from pathlib import Path

    import scenarios

    path = Path(__file__).resolve().parents[1] / "examples" / "scenarios" / "ch4-panda-position.toml"
    base = scenarios.load(str(path))
    b0 = scenarios.build(base)
    home = b0.robot.fk(b0.q0)
    origin = (home - np.array([0.0, 0.0, 0.13])).tolist()  # (3.40) starts at (0, 0.13)
    sc = scenarios.with_overrides(base, {"trajectory": {"type": "thesis", "equation": "3.40",
                                                        "plane": {"origin": origin, "u": [0, 1, 0], "v": [0, 0, 1]}}})
    b = scenarios.build(sc)
    assert b.trajectory.m == 3
    np.testing.assert_allclose(b.trajectory(0.0)[0], home, atol=1e-12)
    np.testing.assert_allclose(b.trajectory(31.4159)[0], home + np.array([0, 0.02 * np.sin(3.14159), 0.02 * (1 - np.cos(3.14159))]),
                               atol=1e-9)


def test_min_jerk_through_waypoints():
    W = [[0.0, 0.1], [0.05, 0.12], [0.02, 0.2]]
    tr = min_jerk(W, [0.0, 1.0, 2.5])
    for w, t in zip(W, [0.0, 1.0, 2.5], strict=True):
        v = tr(t)
        assert np.allclose(v[0], w, atol=1e-14)
        assert np.allclose(v[1:3], 0.0, atol=1e-12)  # at rest at each waypoint
    _check_derivatives(tr, [0.3, 0.77, 1.6, 2.1], tol=1e-6)
    assert np.allclose(tr(10.0)[0], W[-1]) and np.allclose(tr(10.0)[1:], 0.0)  # held after


def test_csv_trajectory(tmp_path):
    t = np.linspace(0, 2, 41)
    path = tmp_path / "ref.csv"
    path.write_text("t,X,Y\n" + "\n".join(f"{a},{np.sin(a)},{np.cos(a)}" for a in t))
    tr = from_csv(path)
    assert tr.m == 2
    assert np.allclose(tr(0.5)[0], [np.sin(0.5), np.cos(0.5)], atol=1e-5)
    assert np.allclose(tr(0.5)[1], [np.cos(0.5), -np.sin(0.5)], atol=1e-3)
    bad = tmp_path / "bad.csv"
    bad.write_text("t,X\n0,1\n1,nan\n2,3\n3,4\n")
    with pytest.raises(TrajectoryError, match="non-finite"):
        from_csv(bad)


def test_bad_trajectory_input():
    with pytest.raises(TrajectoryError, match="axis"):
        Sines([0.0], [(3, 1.0, 1.0, 0.0, 0.0)])
    with pytest.raises(TrajectoryError, match="increase"):
        min_jerk([[0.0], [1.0]], [1.0, 1.0])


SUBTASKS = {
    "planar_rrr": [ST.JointTarget(0, 0.5), ST.LaserTracer(), ST.JointEqualisation(1, 2), ST.JointLimitAvoidance(), ST.Manipulability(0.01)],
    "omni": [ST.JointTarget(2, 0.1), ST.JointEqualisation(1, 2), ST.JointLimitAvoidance(1, 2), ST.Manipulability()],
    "omni_2d": [ST.Manipulability(0.005)],
    "planar_nlink": [ST.JointEqualisation(0, 3), ST.JointLimitAvoidance(), ST.Manipulability()],
}


@pytest.mark.parametrize("name", list(SUBTASKS))
def test_subtask_jacobians_against_finite_differences(name):
    r = get_robot(name)
    rng = np.random.default_rng(3)
    for _ in range(10):
        q = rng.uniform(r.limits.q_min + 0.1, r.limits.q_max - 0.1)
        _, Js = ST.evaluate(SUBTASKS[name], r, q)
        h = 1e-6
        fd = np.column_stack([(ST.evaluate(SUBTASKS[name], r, q + h * e)[0] - ST.evaluate(SUBTASKS[name], r, q - h * e)[0]) / (2 * h) for e in np.eye(r.n)])
        assert np.allclose(Js, fd, atol=1e-8)


def test_subtask_values():
    r = get_robot("planar_rrr")
    q = np.array([0.2, 0.7, -0.4])
    ys, _ = ST.evaluate([ST.JointTarget(0, 0.5), ST.LaserTracer(), ST.JointEqualisation(1, 2)], r, q)
    l1 = l2 = l3 = 0.127
    assert ys[0] == pytest.approx(-0.3)  # (3.39)
    assert ys[1] == pytest.approx(l1 / 2 + l2 * np.cos(0.7) + l3 * np.cos(0.3))  # (4.28)
    assert ys[2] == pytest.approx(1.1**2)


def test_subtask_errors_name_the_field():
    r = get_robot("omni_2d")
    with pytest.raises(ST.SubtaskError, match="joint = 5"):
        ST.evaluate([ST.JointTarget(5, 0.0)], r, r.home)
    with pytest.raises(ST.SubtaskError, match="planar 3-link"):
        ST.evaluate([ST.LaserTracer()], r, r.home)


@pytest.mark.parametrize("name", ["omni", "omni_2d", "planar_rrr", "planar_nlink"])
def test_jacobian_derivative_against_finite_differences(name):
    from robots import dispatch as D

    r = get_robot(name)
    rng = np.random.default_rng(4)
    for _ in range(10):
        q = rng.uniform(r.limits.q_min + 0.1, r.limits.q_max - 0.1)
        H = D.djac_any(r.model_id, q, r.P)
        h = 1e-6
        for k, e in enumerate(np.eye(r.n)):
            fd = (r.jacobian(q + h * e) - r.jacobian(q - h * e)) / (2 * h)
            assert np.allclose(H[k], fd, atol=1e-8), k


def test_manipulability_value():
    r = get_robot("planar_rrr")
    q = np.array([0.2, 0.9, -0.6])
    ys, _ = ST.evaluate([ST.Manipulability(0.0)], r, q)
    J = r.jacobian(q)
    assert ys[0] == pytest.approx(np.sqrt(np.linalg.det(J @ J.T)), rel=1e-12)
    # on the URDF arm (pinocchio's J and dJ/dt, the NumPy reference): the same value and gradient
    ys_u, js_u = ST.evaluate([ST.Manipulability(0.0)], get_robot("planar_rrr_urdf"), q)
    ys_c, js_c = ST.evaluate([ST.Manipulability(0.0)], r, q)
    assert ys_u[0] == pytest.approx(ys_c[0], rel=1e-9)
    np.testing.assert_allclose(js_u, js_c, rtol=1e-7, atol=1e-12)
