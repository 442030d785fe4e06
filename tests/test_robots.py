"""Properties of every robot model (Chapter 2), each asserted numerically."""

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from robots import JointLimitError, RobotError, UnknownRobotError, available_robots, get_robot
from robots.omni import Omni
from robots.planar_rrr import P_THESIS, PlanarRRR, lumped_from_physical, physical_parameters
from robots.urdf_gen import GENERATORS

from .conftest import ALL, make, random_states


def fd_jacobian(f, q, h=1e-6):
    return np.column_stack([(f(q + h * e) - f(q - h * e)) / (2 * h) for e in np.eye(len(q))])


def test_mass_symmetric_positive_definite(robot):
    for q, *_ in random_states(robot, 50):
        M = robot.mass(q)
        assert np.allclose(M, M.T, atol=1e-15, rtol=0)
        assert np.linalg.eigvalsh(M).min() > 1e-6


# Properties over states that hypothesis draws within the joint limits (edges included), with
# a fixed derandomized search: the same examples every run.
PROPERTY = settings(max_examples=40, deadline=None, derandomize=True, database=None,
                    suppress_health_check=[HealthCheck.too_slow])
ROBOTS = {name: make(name) for name in ALL}


def states(robot):
    """(q inside the limits [rad], qd [rad/s], v, a), each of shape (n,)."""
    q = st.tuples(*[st.floats(float(lo), float(hi), allow_nan=False)
                    for lo, hi in zip(robot.limits.q_min, robot.limits.q_max, strict=True)])
    vec = st.tuples(*[st.floats(-5.0, 5.0, allow_nan=False)] * robot.n)
    return st.tuples(q, vec, vec, vec).map(lambda s: tuple(np.array(x, float) for x in s))


@pytest.mark.parametrize("name", ALL)
def test_property4_skew(name):
    """Mdot - 2C skew-symmetric (2.37); Mdot from fourth-order central differences of M (the
    second-order ones with h = 1e-6 left 1e-9 of truncation and rounding on the 7-DOF arms;
    these leave about 1e-11)."""
    robot = ROBOTS[name]

    @PROPERTY
    @given(states(robot))
    def check(s):
        q, qd, _, _ = s
        h = 1e-4
        M = lambda k: robot.mass(q + k * h * qd)  # noqa: E731
        Mdot = (M(-2) - 8 * M(-1) + 8 * M(1) - M(2)) / (12 * h)
        S = Mdot - 2 * robot.coriolis(q, qd)
        scale = max(1.0, np.abs(Mdot).max())
        assert np.abs(S + S.T).max() < 1e-9 * scale

    check()


def test_property7_switching(robot):
    """C(q, a) b = C(q, b) a (2.43) for the Christoffel form."""
    for q, a, b, _ in random_states(robot, 10, seed=2):
        assert np.allclose(robot.coriolis(q, a) @ b, robot.coriolis(q, b) @ a, atol=1e-13)


@pytest.mark.parametrize("name", ALL)
def test_dynamic_regressor_identity(name):
    """Y(q, qd, v, a) phi = M a + C(q, qd) v + G + F_d qd (2.38), (3.8), with friction."""
    robot = ROBOTS[name]
    r = robot if robot.kernels is None else robot.with_friction(np.linspace(0.01, 0.03, robot.n))

    @PROPERTY
    @given(states(r))
    def check(s):
        q, qd, v, a = s
        Y = r.regressor(q, qd, v, a)
        assert Y.shape == (r.n, r.p)
        rhs = r.mass(q) @ a + r.coriolis(q, qd) @ v + r.gravity(q) + r.friction(qd)
        scale = np.abs(Y).max() * np.abs(r.phi).max()
        assert np.abs(Y @ r.phi - rhs).max() <= 1e-12 * scale + 1e-14
        # linear in the parameters (Property 5): the same Y gives the torque of an arm with other ones
        if other is not None:
            rhs2 = other.mass(q) @ a + other.coriolis(q, qd) @ v + other.gravity(q) + other.friction(qd)
            assert np.abs(Y @ other.phi - rhs2).max() <= 1e-12 * np.abs(Y).max() * np.abs(other.phi).max() + 1e-14

    rng = np.random.default_rng(12)
    other = None if r.kernels is None else r.replace(phi_dyn=r.phi_dyn * rng.uniform(0.5, 1.5, len(r.phi_dyn)),
                                                     fd=r.fd * 2.0)
    check()
    if other is not None:  # the other arm is really another arm
        q, _, _, a = next(random_states(r, 1, seed=3))
        assert np.abs(other.mass(q) @ a - r.mass(q) @ a).max() > 1e-2 * np.abs(r.mass(q) @ a).max()


def test_velocity_regressor_identity(builtin):
    """W_j(q, qd) phi_kin = J qd (2.29), and J is linear in phi_kin."""
    r = builtin
    for q, qd, *_ in random_states(r, 20, seed=4):
        W = r.velocity_regressor(q, qd)
        assert np.allclose(W @ r.phi_kin, r.jacobian(q) @ qd, atol=1e-15)
        other = 1.3 * r.phi_kin
        assert np.allclose(W @ other, r.jacobian(q, phi_kin=other) @ qd, atol=1e-15)


@pytest.mark.parametrize("name", ALL)
def test_jacobian_against_finite_differences(name):
    robot = ROBOTS[name]

    @PROPERTY
    @given(states(robot))
    def check(s):
        q = s[0]
        assert np.allclose(robot.jacobian(q), fd_jacobian(robot.fk, q), atol=1e-9)

    check()


def test_jacobian_dot_exact(robot):
    """dJ/dt along (q, qd) to 1e-8 relative, against a Richardson-extrapolated difference."""
    for q, qd, *_ in random_states(robot, 20, seed=6):
        def d(h):
            return (robot.jacobian(q + h * qd) - robot.jacobian(q - h * qd)) / (2 * h)
        ref = (4 * d(1e-4) - d(2e-4)) / 3
        Jd = robot.jacobian_dot(q, qd)
        assert np.abs(Jd - ref).max() <= 1e-8 * max(1.0, np.abs(ref).max()) + 1e-12


GRAVITY_FREE = {"planar_rrr", "planar_rrr_urdf"}  # the RRR arm moves in a horizontal plane (2.54)


def test_gravity_is_gradient_of_potential(robot):
    """G = dU/dq. Arms under gravity: G is of order 0.1-1 N m and matches the gradient of U to
    1e-7 relative; the planar RRR arm has G = 0 and a constant U."""
    for q, *_ in random_states(robot, 10, seed=7):
        G = robot.gravity(q)
        g_fd = fd_jacobian(lambda x: np.array([robot.potential(x)]), q)[0]
        if robot.name in GRAVITY_FREE:
            assert np.all(G == 0.0) and np.all(g_fd == 0.0)
        else:
            assert np.abs(G).max() > 1e-3  # a real gravity torque, not 0 = 0
            assert np.abs(G - g_fd).max() <= 1e-7 * np.abs(G).max()


def test_omni_limits_keep_mass_positive_definite():
    """docs/model-notes.md: M of (2.49) is indefinite outside the workspace; the limits keep it PD."""
    o = Omni()
    lo, hi = o.limits.q_min, o.limits.q_max
    worst = min(
        np.linalg.eigvalsh(o.mass(np.array([0.0, a, b]))).min()
        for a in np.linspace(lo[1], hi[1], 40) for b in np.linspace(lo[2], hi[2], 40)
    )
    assert worst > 5e-5
    # ... and the note's counter-example is indeed indefinite
    assert o.mass(np.array([0.0, 0.0, -np.pi / 2]))[0, 0] < 0


def test_rrr_m13_correction():
    """M13 = p5 + p7 (c3 + c23), not the printed p7 (c3 + c23)."""
    r = PlanarRRR()
    q = np.array([0.1, 0.7, -0.4])
    p = dict(zip(r.phi_names, P_THESIS, strict=False))
    assert r.mass(q)[0, 2] == pytest.approx(p["p5"] + p["p7"] * (np.cos(q[2]) + np.cos(q[1] + q[2])), rel=1e-14)


def test_rrr_physical_parameters_roundtrip():
    ph = physical_parameters()
    lumped = lumped_from_physical(ph["m"], ph["lc"], ph["I"])
    # p3..p7 exact, p1 = 2 p6 and p2 = 2 p7 within the printed rounding (0.5 % and 3.4 %)
    assert np.allclose(lumped[2:], P_THESIS[2:], rtol=1e-12)
    assert lumped[0] == pytest.approx(P_THESIS[0], rel=0.006)
    assert lumped[1] == pytest.approx(P_THESIS[1], rel=0.04)


def test_rrr_closed_form_matches_pinocchio():
    """The lumped model and the physical URDF through pinocchio agree to a few percent."""
    r, u = get_robot("planar_rrr"), get_robot("planar_rrr_urdf")
    for q, qd, *_ in random_states(r, 30, seed=8):
        assert np.allclose(r.fk(q), u.fk(q), atol=1e-12)
        assert np.allclose(r.jacobian(q), u.jacobian(q), atol=1e-12)
        M, Mu = r.mass(q), u.mass(q)
        assert np.linalg.norm(M - Mu) / np.linalg.norm(M) < 0.02
        h, hu = r.coriolis(q, qd) @ qd, u.coriolis(q, qd) @ qd
        assert np.linalg.norm(h - hu) <= 0.05 * np.linalg.norm(h) + 1e-9
    # with the lumped parameters a physical arm implies, the match is exact (to the URDF's 9 digits)
    ph = physical_parameters()
    exact = PlanarRRR(phi_dyn=lumped_from_physical(ph["m"], ph["lc"], ph["I"]))
    for q, qd, *_ in random_states(r, 10, seed=9):
        assert np.allclose(exact.mass(q), u.mass(q), rtol=1e-7, atol=1e-12)
        assert np.allclose(exact.coriolis(q, qd), u.coriolis(q, qd), rtol=1e-7, atol=1e-10)


def test_omni_urdf_kinematics_match_closed_form():
    o, u = Omni(), get_robot("omni_urdf")
    for q, *_ in random_states(o, 30, seed=10):
        assert np.allclose(u.fk(Omni.urdf_joint_angles(q)), o.fk(q), atol=1e-12)


def test_nlink_matches_pinocchio_for_equivalent_urdf(tmp_path):
    """A 4-link arm under gravity: closed form vs pinocchio on the same physical parameters."""
    L, m, c, I = [0.3, 0.25, 0.2, 0.15], [1.0, 0.8, 0.5, 0.3], [0.15, 0.1, 0.12, 0.05], [0.01, 0.008, 0.004, 0.002]
    r = get_robot("planar_nlink", lengths=L, masses=m, com=c, inertias=I, gravity=9.81)
    links = []
    for i in range(4):
        x0 = 0.0 if i == 0 else L[i - 1]
        parent = "base" if i == 0 else f"l{i}"
        links.append(
            f'<joint name="j{i + 1}" type="revolute"><parent link="{parent}"/><child link="l{i + 1}"/>'
            f'<origin xyz="{x0} 0 0"/><axis xyz="0 0 1"/><limit lower="-3" upper="3" effort="5" velocity="9"/></joint>'
            f'<link name="l{i + 1}"><inertial><origin xyz="{c[i]} 0 0"/><mass value="{m[i]}"/>'
            f'<inertia ixx="{I[i]}" ixy="0" ixz="0" iyy="{I[i]}" iyz="0" izz="{I[i]}"/></inertial></link>'
        )
    # gravity along -y of the plane: build the arm in the world's x-z plane rotated so that
    # pinocchio's -z gravity is the arm's -y: rotate the base by +90 deg about x
    urdf = (
        '<robot name="n4"><link name="world"/><joint name="fix" type="fixed"><parent link="world"/>'
        '<child link="base"/><origin rpy="1.5707963267948966 0 0"/></joint><link name="base"/>'
        + "".join(links)
        + f'<joint name="tipj" type="fixed"><parent link="l4"/><child link="tip"/><origin xyz="{L[3]} 0 0"/></joint><link name="tip"/></robot>'
    )
    path = tmp_path / "n4.urdf"
    path.write_text(urdf)
    u = get_robot(f"urdf:{path}", frame="tip", axes="xz")
    for q, qd, *_ in random_states(r, 10, seed=11):
        assert np.allclose(r.mass(q), u.mass(q), rtol=1e-9, atol=1e-12)
        assert np.allclose(r.coriolis(q, qd), u.coriolis(q, qd), rtol=1e-9, atol=1e-12)
        assert np.allclose(r.gravity(q), u.gravity(q), rtol=1e-9, atol=1e-10)
        assert np.allclose(r.fk(q), u.fk(q), atol=1e-12)


def test_shipped_urdfs_are_generated():
    from robots import builtin_urdf

    for name, gen in GENERATORS.items():
        with open(builtin_urdf(name)) as fh:
            assert fh.read() == gen(), f"{name} is stale: run python -m robots.urdf_gen"


def test_unknown_robot_lists_available():
    with pytest.raises(UnknownRobotError) as err:
        get_robot("ur5e")
    msg = str(err.value)
    for name in ("omni", "omni_2d", "planar_rrr", "planar_nlink", "urdf:PATH"):
        assert name in msg
    assert set(err.value.available) == set(available_robots())


def test_limit_error_names_joint_value_and_limits():
    r = PlanarRRR()
    with pytest.raises(JointLimitError) as err:
        r.check_within_limits([0.0, 3.0, 0.0])
    e = err.value
    assert (e.joint, e.value, e.lower, e.upper) == ("theta2", 3.0, -2.8, 2.8)
    assert "theta2" in str(e) and "3" in str(e) and "-2.8" in str(e)


@pytest.mark.parametrize("bad", [[0.0, np.nan, 0.0], [0.0, np.inf, 0.0], [0.0, 1.0]])
def test_non_finite_or_misshaped_state_rejected(bad):
    with pytest.raises(ValueError, match="q"):
        PlanarRRR().check_within_limits(bad)


def test_the_shipped_arms_have_their_models_limits_and_home_pose():
    """Panda, xArm7 (7 joints), UR5 (6) and SO-101 (5: the gripper locked out) from
    example-robot-data: the joints named as in their URDFs, the fingers and gripper gone,
    limits and torque limits from the URDFs, the home pose inside the limits and away from a
    singularity (the task Jacobian's smallest singular value > 0.05 m)."""
    from robots import arms

    want = {"panda": (7, "panda_joint7", 87.0), "xarm7": (7, "joint7", 50.0), "ur5": (6, "wrist_3_joint", 150.0),
            "so101": (5, "wrist_roll", 10.0)}
    for name, (n, last, tau0) in want.items():
        r = get_robot(name)
        assert (r.n, r.m, r.joint_names[-1]) == (n, 3, last), name
        assert not set(arms.ARMS[name].lock) & set(r.joint_names)
        assert r.limits.tau_max[0] == tau0 and np.all(np.isfinite(r.limits.q_min)) and np.all(r.limits.q_min < r.limits.q_max)
        q = r.home
        assert q.shape == (n,) and np.all((q > r.limits.q_min) & (q < r.limits.q_max)), name
        assert np.linalg.svd(r.jacobian(q), compute_uv=False).min() > 0.05, name
        assert arms.urdf_path(name).is_file() and r.describe()["name"] == name


def test_the_pose_task_is_position_and_rotation_vector_with_its_analytic_jacobian():
    """robot_options pose = true on the Panda: x = [p; log(R_0^T R)] (m = 6), zero rotation at
    home; J matches central differences of fk to 1e-8 and dJ/dt those of J along theta-dot, at
    seeded random states; the rotation part is the orientation itself: fk's rotation vector
    rebuilds R through exp; and a pose task with other axes is refused, naming the field."""
    import pinocchio as pin

    from robots import RobotError

    r = get_robot("panda", pose=True)
    assert (r.n, r.m) == (7, 6) and r.task_names[3:] == ("RX", "RY", "RZ")
    assert r.task_units == ("m", "m", "m", "rad", "rad", "rad")
    x0 = r.fk(r.home)
    np.testing.assert_allclose(x0[:3], get_robot("panda").fk(r.home), atol=1e-15)
    assert np.abs(x0[3:]).max() < 1e-12
    rng = np.random.default_rng(3)
    h = 1e-6
    for _ in range(4):
        q = r.home + rng.uniform(-0.5, 0.5, r.n)
        qd = rng.uniform(-1.0, 1.0, r.n)
        J = r.jacobian(q)
        Jn = np.column_stack([(r.fk(q + h * e) - r.fk(q - h * e)) / (2 * h) for e in np.eye(r.n)])
        np.testing.assert_allclose(J, Jn, atol=1e-8)
        Jdn = (r.jacobian(q + h * qd) - r.jacobian(q - h * qd)) / (2 * h)
        np.testing.assert_allclose(r.jacobian_dot(q, qd), Jdn, atol=1e-7)
        x = r.fk(q)
        pin.framesForwardKinematics(r.model, r.data, q)
        np.testing.assert_allclose(r.R0 @ pin.exp3(x[3:]), r.data.oMf[r.fid].rotation, atol=1e-12)
        assert np.abs(x[3:]).max() > 0.05  # the random states turned the hand
    with pytest.raises(RobotError, match=r"axes must be 'xyz'.*'xy'"):
        get_robot("panda", pose=True, axes="xy")


def test_a_shipped_arm_without_its_package_names_the_install_command(monkeypatch):
    from importlib import metadata

    from robots import RobotError, arms

    def missing(name):
        raise metadata.PackageNotFoundError(name)

    monkeypatch.setattr(metadata, "distribution", missing)
    with pytest.raises(RobotError, match=r"pip install 'teletune\[arms\]'"):
        get_robot("panda")
    assert not arms.installed()


@pytest.mark.parametrize("name", ["planar_rrr_urdf", "omni_urdf", "panda", "ur5", "so101"])
def test_pinocchio_coriolis_is_the_christoffel_form(name):
    """The URDF arms' C (pinocchio's computeCoriolisMatrix) equals the Christoffel form built by
    polarization of h(w) = C(q, w) w from RNEA, at random states (the form the regressor uses)."""
    r = get_robot(name)
    for q, qd, *_ in random_states(r, 20, seed=21):
        C, Cp = r.coriolis(q, qd), r.coriolis_polarized(q, qd)
        assert np.abs(C - Cp).max() <= 1e-12 * max(1.0, np.abs(Cp).max())


@pytest.mark.parametrize("name,options", [("ur5", {"pose": True}), ("ur5", {}), ("panda", {}), ("xarm7", {}),
                                          ("so101", {}), ("omni_urdf", {}), ("planar_rrr_urdf", {})])
def test_a_urdf_arm_has_link_lengths_and_their_regressor(name, options):
    """The link lengths of a URDF arm (robots/urdf.py): J(q; phi_kin) of other lengths equals
    pinocchio's Jacobian of the model with its offsets scaled so (an independent computation),
    J(q; nominal) is the arm's own, and W_j (2.29) is the part of J qd linear in the lengths:
    W_j phi = J qd on the position rows, zero on the pose's orientation rows, and
    (J(q; phi) - J(q; phi')) qd = W_j (phi - phi')."""
    import pinocchio as pin

    r = get_robot(name, **options)
    assert len(r.kin_names) == len(r.phi_kin) >= 2 and np.all(r.phi_kin > 0)
    rng = np.random.default_rng(11)
    scale = rng.uniform(0.6, 1.4, len(r.phi_kin))
    other = r.phi_kin * scale
    # the model with those lengths: each offset along the chain scaled by its length's ratio
    model = pin.Model(r.model)
    k = 0
    for b in [*r._chain[1:], None]:
        t = np.array(model.jointPlacements[b].translation) if b is not None else np.array(model.frames[r.fid].placement.translation)
        if np.linalg.norm(t) > 1e-9:
            if b is not None:
                model.jointPlacements[b].translation = t * scale[k]
            else:
                model.frames[r.fid].placement.translation = t * scale[k]
            k += 1
    assert k == len(scale)
    data = model.createData()
    for q, qd, *_ in random_states(r, 5, seed=12, margin=0.2):
        J = r.jacobian(q)
        np.testing.assert_allclose(r.jacobian(q, phi_kin=r.phi_kin), J, atol=1e-14)
        Jv = np.array(pin.computeFrameJacobian(model, data, q, r.fid, pin.LOCAL_WORLD_ALIGNED))[:3]
        J_other = r.jacobian(q, phi_kin=other)
        np.testing.assert_allclose(J_other[:3] if r.pose else J_other, Jv if r.pose else Jv[r.axes], atol=1e-13)
        if r.pose:
            np.testing.assert_allclose(J_other[3:], J[3:], atol=0)  # the orientation does not depend on them
        W = r.velocity_regressor(q, qd)
        assert W.shape == (r.m, len(r.phi_kin))
        lin = (J @ qd)[:3] if r.pose else J @ qd
        np.testing.assert_allclose(W[:3] @ r.phi_kin if r.pose else W @ r.phi_kin, lin, atol=1e-13)
        if r.pose:
            assert not W[3:].any()
        np.testing.assert_allclose((J_other - J) @ qd, W @ (other - r.phi_kin), atol=1e-13)


def test_a_urdf_arms_lengths_are_the_files():
    """A plant cannot change a URDF arm's lengths (they are the file's); a law estimates them."""
    r = get_robot("ur5")
    assert r.replace(phi_kin=r.phi_kin.copy()).phi_kin.tolist() == r.phi_kin.tolist()
    with pytest.raises(RobotError, match="phi_kin"):
        r.replace(phi_kin=1.1 * r.phi_kin)
