"""The dashboard's display geometry and plumbing, without a browser: every arm's drawn tip is
its forward kinematics, the overlay puts the master where the mapping sends it, walls become
the boxes and slabs they are, the telemetry window and the command throttle keep the newest
data, and the live stability checks compute what they say."""

from __future__ import annotations

import threading
import time

import numpy as np
import pytest

from robots import get_robot
from server.dashboard import Feed, Throttle
from server.dashboard.views import ArmView, Overlay, quat_z_to, wall_box
from server.realtime.telemetry import Layout

ROBOTS = ["omni", "omni_2d", "planar_rrr", "planar_nlink", "planar_rrr_urdf", "omni_urdf", "panda", "so101"]


@pytest.mark.parametrize("name", ROBOTS)
def test_the_drawn_tip_is_the_forward_kinematics(name):
    r = get_robot(name)
    v = ArmView(r, offset=(0.1, -0.2, 0.3))
    rng = np.random.default_rng(3)
    for _ in range(5):
        q = rng.uniform(r.limits.q_min, r.limits.q_max) * 0.9
        pts = v.points(q)
        assert pts.shape[1] == 3 and len(pts) >= 2
        np.testing.assert_allclose(v.scene_to_task(pts[-1]), r.fk(q), atol=1e-12)
        np.testing.assert_allclose(v.task_to_scene(r.fk(q)), v.place(v.skeleton.frame_of_task(r.fk(q))), atol=1e-15)
        # links keep their lengths through the display transform (a rotation and a shift)
        own = v.skeleton.points(q)
        np.testing.assert_allclose(np.linalg.norm(np.diff(pts, axis=0), axis=1),
                                   np.linalg.norm(np.diff(own, axis=0), axis=1), atol=1e-12)
    assert abs(np.linalg.det(v.place.A) - 1.0) < 1e-12


@pytest.mark.parametrize("name", ["panda", "ur5", "so101"])
def test_a_shipped_arm_is_drawn_with_its_meshes_where_its_model_puts_its_links(name):
    """The dashboard draws a shipped arm with its visual meshes (viser's URDF support; the
    Panda's and the UR5's are Collada files, the SO-101's STL), standing as its URDF has it (z
    up), and poses them from the model's joint angles: at seeded random states every link's
    drawn pose is pinocchio's placement of that link in the arm's model, whose locked joints
    (the Panda's fingers, the SO-101's gripper) are drawn where the model holds them. The
    primitives stay for the closed-form arms and for a URDF without mesh files."""
    import pinocchio as pin
    import viser

    from server.dashboard.meshes import MeshArm, has_meshes
    from tests.conftest import free_port

    r = get_robot(name)
    assert has_meshes(r) and not has_meshes(get_robot("planar_rrr_urdf")) and not has_meshes(get_robot("omni"))
    view = ArmView(r)
    np.testing.assert_array_equal(view.place.A, np.eye(3))
    server = viser.ViserServer(host="127.0.0.1", port=free_port(), verbose=False)
    try:
        arm = MeshArm(server, r, view.place, "arm")
        assert arm.meshes >= 5, arm.meshes
        links = [f.name for f in r.model.frames if f.type == pin.FrameType.BODY]
        assert len(links) >= r.n
        data = r.model.createData()
        rng = np.random.default_rng(5)
        for _ in range(3):
            q = rng.uniform(r.limits.q_min, r.limits.q_max)
            arm.update(q)
            pin.framesForwardKinematics(r.model, data, q)
            for link in links:
                want = data.oMf[r.model.getFrameId(link)].homogeneous
                np.testing.assert_allclose(arm.link_pose(link, q), want, atol=1e-9, err_msg=f"{name}: {link}")
        arm.remove()
    finally:
        server.stop()


@pytest.mark.parametrize("name", ["panda", "ur5", "so101"])
def test_the_light_meshes_have_fewer_faces_in_the_same_place_and_colours(name):
    """The dashboard's default meshes (server/dashboard/meshes.py, "light"): every mesh of more
    than LIGHT_ABOVE faces decimated, so the arm has at most a third of its faces (the Panda a
    sixth: measured 22 600 of 135 000; the SO-101's CAD meshes keep more, 120 000 of 399 000);
    each mesh keeps its place (bounding box within 3 mm, its extent within 5 %), and its
    material's main colour."""
    from server.dashboard import meshes

    path = str(get_robot(name).urdf_path)
    full, light = meshes.faces(path, False), meshes.faces(path, True)
    print(f"{name}: {full} faces, light {light}")
    assert light < full / 3 and (name != "panda" or light < full / 5)
    fu, lu = meshes._urdf(path, False)[0].scene.geometry, meshes._urdf(path, True)[0].scene.geometry
    assert set(fu) == set(lu)
    for k, g in fu.items():
        h = lu[k]
        if len(g.faces) <= meshes.LIGHT_ABOVE:
            np.testing.assert_array_equal(h.faces, g.faces)  # kept as it is
            continue
        assert len(h.faces) < 0.6 * len(g.faces), k
        np.testing.assert_allclose(h.bounds, g.bounds, atol=3e-3 + 0.05 * np.ptp(g.bounds, axis=0).max(), err_msg=k)
        mat = getattr(g.visual, "material", None)
        want = mat.main_color if mat is not None else g.visual.main_color
        np.testing.assert_array_equal(h.visual.main_color, want, err_msg=k)


def test_a_pose_task_is_drawn_as_the_frame_the_model_computes():
    """A pose task's x = [p; phi] becomes a scene frame at the task frame's placement: at seeded
    random states the frame of fk(q) is pinocchio's placement of panda_hand_tcp (position and
    orientation), and a desired pose turned by a rotation vector about R_0 is that turn."""
    import pinocchio as pin
    import viser.transforms as tf

    r = get_robot("panda", pose=True)
    v = ArmView(r)
    assert v.has_pose and not ArmView(get_robot("panda")).has_pose
    data = r.model.createData()
    rng = np.random.default_rng(8)
    for _ in range(4):
        q = r.home + rng.uniform(-0.4, 0.4, r.n)
        pos, wxyz = v.pose_to_scene(r.fk(q))
        pin.framesForwardKinematics(r.model, data, q)
        M = data.oMf[r.fid]
        np.testing.assert_allclose(pos, M.translation, atol=1e-12)
        np.testing.assert_allclose(tf.SO3(wxyz).as_matrix(), M.rotation, atol=1e-9)
    x = r.fk(r.home)
    turn = np.array([0.0, 0.0, 0.3])
    _, wxyz = v.pose_to_scene(np.concatenate([x[:3], turn]))
    np.testing.assert_allclose(tf.SO3(wxyz).as_matrix(), r.R0 @ pin.exp3(turn), atol=1e-12)


def test_the_operator_handle_of_a_pose_task_reads_back_as_the_pose_it_shows():
    """The 6-DOF handle's frame (position, wxyz) is read as the pose task's x = [p; phi]: the
    inverse of the drawing, at seeded random poses up to 2.4 rad from home (and on a placed
    arm: a planar arm's (X, Y) through its display transform)."""
    r = get_robot("panda", pose=True)
    v = ArmView(r, offset=(0.1, -0.2, 0.0))
    rng = np.random.default_rng(9)
    for _ in range(20):
        axis = rng.normal(size=3)
        x = np.concatenate([rng.uniform(-0.5, 0.5, 3), rng.uniform(0.0, 2.4) * axis / np.linalg.norm(axis)])
        pos, wxyz = v.pose_to_scene(x)
        np.testing.assert_allclose(v.scene_to_pose(pos, wxyz), x, atol=1e-9)
    planar = ArmView(get_robot("planar_rrr"), offset=(0.25, 0.0, 0.0))
    assert not planar.has_pose and not planar.joint_space and planar.plane_axes().count(True) == 2
    np.testing.assert_allclose(planar.scene_to_task(planar.task_to_scene(np.array([0.1, 0.2]))), [0.1, 0.2], atol=1e-12)


def test_a_planar_slave_and_an_omni_2dof_master_move_the_same_way_on_screen():
    """Chapter 8 maps the master's (Y, Z) onto the slave's (x, y) with R = I: both task planes
    are drawn as the scene's x-z plane, with the same orientation."""
    m, s = ArmView(get_robot("omni_2d")), ArmView(get_robot("planar_rrr"))
    for e in np.eye(2):
        np.testing.assert_allclose(m.vector_to_scene(e), s.vector_to_scene(e), atol=1e-15)
    assert m.plane_axes() == s.plane_axes() == (True, False, True)


def test_the_overlay_puts_the_master_where_the_mapping_sends_it():
    class Mapping:
        R = np.array([[0.0, -1.0], [1.0, 0.0]])
        scale = 0.5
        offset = np.array([0.1, -0.05])

    master, slave = get_robot("omni_2d"), get_robot("planar_rrr")
    mv, sv = ArmView(master, (-0.25, 0, 0)), ArmView(slave, (0.25, 0, 0))
    ov = Overlay(mv, sv, Mapping)
    q = np.array([0.5, 0.4])
    tip = ov.points(q)[-1]
    xs = Mapping.offset + Mapping.scale * Mapping.R @ master.fk(q)
    np.testing.assert_allclose(sv.scene_to_task(tip), xs, atol=1e-12)
    np.testing.assert_allclose(ov.task_to_scene(master.fk(q)), tip, atol=1e-12)


def test_walls_become_boxes_and_slabs():
    v = ArmView(get_robot("planar_rrr"), (0.25, 0.0, 0.0))
    box = wall_box({"type": "box", "center": [0.1, -0.2], "half": [0.05, 0.02]}, v, depth=0.08)
    np.testing.assert_allclose(box["position"], [0.35, 0.0, -0.2], atol=1e-15)
    np.testing.assert_allclose(box["dimensions"], [0.1, 0.08, 0.04], atol=1e-15)
    slab = wall_box({"type": "half_space", "point": [0.0, 0.1], "normal": [0.0, 1.0]}, v)
    n = np.array([0.0, 0.0, 1.0])  # task +y is the scene's +z for a planar arm
    R = _rot(slab["wxyz"])
    np.testing.assert_allclose(R @ [0, 0, 1], n, atol=1e-12)
    np.testing.assert_allclose(slab["position"], [0.25, 0.0, 0.1] - 0.001 * n, atol=1e-12)


def _rot(q):
    w, x, y, z = q
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
                     [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
                     [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)]])


def test_quat_z_to_turns_z_onto_any_direction():
    rng = np.random.default_rng(0)
    for n in [*rng.normal(size=(20, 3)), [0, 0, 1], [0, 0, -1]]:
        n = np.asarray(n, float) / np.linalg.norm(n)
        q = quat_z_to(n)
        assert abs(np.linalg.norm(q) - 1) < 1e-12
        np.testing.assert_allclose(_rot(q) @ [0, 0, 1], n, atol=1e-12)


def test_the_feed_keeps_the_newest_window_in_order():
    L = Layout([("t", 1), ("q", 2)])
    f = Feed(L, rate=20.0, clock_t0_ns=lambda: None)  # a window of max(64, 5 s x 20 Hz) = 100 rows
    assert f.cap == 100 and f.latest() is None and f.window().shape == (0, 3)
    rows = np.c_[np.arange(250.0), np.zeros((250, 2))]
    for i in range(0, 250, 37):  # blocks that wrap around the ring at odd places
        f.push(rows[i:i + 37])
    w = f.window()
    np.testing.assert_array_equal(w[:, 0], np.arange(150.0, 250.0))
    assert f.latest()[0] == 249.0 and f.newest()[0] == 249.0
    f.push(rows[:300])  # a block larger than the window keeps its own newest rows
    np.testing.assert_array_equal(f.window()[:, 0], np.arange(150.0, 250.0))


def test_the_throttle_sends_the_newest_value_at_its_rate():
    sent: list[tuple[float, int]] = []
    errors: list[Exception] = []
    failed = threading.Event()
    th = Throttle(0.05, lambda e: (errors.append(e), failed.set()))
    done = threading.Event()
    t0 = time.monotonic()
    for i in range(100):  # a slider dragged: 100 values in about 0.2 s (longer on a loaded host)
        th.submit("gain", lambda i=i: sent.append((time.monotonic(), i)))
        time.sleep(0.002)
    th.submit("gain", lambda: (sent.append((time.monotonic(), 100)), done.set()))
    dragged = time.monotonic() - t0
    assert done.wait(30.0)
    th.submit("other", lambda: 1 / 0)
    assert failed.wait(30.0)  # the error reached the handler
    th.close()
    values = [v for _, v in sent]
    # the last value always goes; most are dropped: at most one per 50 ms of the drag, and the last
    assert values[-1] == 100 and len(values) <= dragged / 0.05 + 2 and len(values) < 50, (len(values), dragged)
    gaps = np.diff([t for t, _ in sent])
    assert gaps.min() > 0.045  # never faster than one per 50 ms
    assert len(errors) == 1 and isinstance(errors[0], ZeroDivisionError)


def test_the_live_conditions_compute_what_they_say():
    import scenarios
    from server.dashboard import Scene, conditions

    sc0 = scenarios.load("ch3-emk-nullspace")
    L = Layout([("t", 1), ("q", 3), ("diag.js_null_sq", 1)])
    sc = Scene.of(sc0.model_dump(mode="json"), L, 1000.0)
    q = np.array(sc0.q0)
    row = np.r_[0.0, q, 0.04]
    M = sc.robot.mass(q)
    for kr in (0.5, 3.0):
        got = {eq: (ok, text) for eq, ok, text in conditions(sc, {"Kr": kr, "eps": 0.1}, row)}
        lam = np.max(np.linalg.eigvals(np.linalg.solve(M, kr * np.eye(3))).real) * 1e-3
        assert got["sampled loop"][0] == (lam < 2) and f"{lam:.3g}" in got["sampled loop"][1]
        assert got["(3.16)"][0] is True  # 0.04 > 0.1^2
    assert conditions(sc, {"Kr": 3.0, "eps": 0.3}, row)[1][1] is False  # 0.04 < 0.3^2
    # the thesis's K_r = 3 breaks the 1 kHz bound at q0 (docs/model-notes.md), 0.5 keeps it
    assert not conditions(sc, {"Kr": 3.0}, row)[0][1] and conditions(sc, {"Kr": 0.5}, row)[0][1]

    rob = scenarios.load("ch5-robust")
    L5 = Layout([("t", 1), ("q", 2)])
    sc5 = Scene.of(rob.model_dump(mode="json"), L5, 1000.0)
    xi = sc5.law.gain_conditions()["xi_J_hat"]
    got = {eq: ok for eq, ok, _ in conditions(sc5, {"alpha": [xi, xi], "Gamma": [0.1 * xi, xi]}, np.r_[0.0, rob.q0])}
    assert got["(5.22)"] is True and got["(5.23)"] is False

    tel = scenarios.load("ch8-teleop-redundant")
    sc8 = Scene.of(tel.model_dump(mode="json"), Layout([("t", 1), ("q", 5)]), 1000.0)
    b = float(np.min(sc8.robot.slave.fd[sc8.robot.slave.fd > 0])) if np.any(sc8.robot.slave.fd > 0) else 0.0
    soft = {"type": "box", "stiffness": 0.1, "damping": 0.0}
    hard = {"type": "box", "stiffness": 1e6, "damping": 0.0}
    got = conditions(sc8, {}, np.zeros(6), {"soft": soft, "hard": hard})
    assert [ok for _, ok, _ in got] == [b > 0.1 * 5e-4, b > 500.0]
    assert "wall hard" in got[1][2] and "500" in got[1][2]
