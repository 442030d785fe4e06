"""Display geometry for the dashboard: where an arm's joints and a wall are in the 3D scene.

This module draws; it computes no control. An arm is shown as clean primitives (its joint
origins joined by segments, from the robot's URDF through pinocchio where it has one), placed
in the scene by a rigid display transform ``p_scene = A p_arm + b``:

* the Omni's device frame (2.46) has Y up and Z towards the user, so A turns it Z-up
  (scene = (X, -Z, Y));
* a planar arm moves in its x-y plane; it is shown standing in the scene's x-z plane, the same
  way (scene = (x, 0, y));
* a URDF arm in the URDF convention (z up: the shipped arms, a user's URDF) stands as it is
  (scene = arm frame), drawn with its visual meshes where its URDF has them
  (:mod:`server.dashboard.meshes`);
* the Omni 2-DOF (theta_1 = 0) moves in its device Y-Z plane, and its task (Y, Z) is mapped
  onto a planar slave's (x, y) (Chapter 8, R = I): it is shown with Y along the scene's x and
  Z along its z (scene = (Y, -X, Z)), so that both arms move the same way on the screen; its
  physical "up" (device Y) then points sideways.

Task coordinates (the telemetry's ``x``, walls, the operator's target) are the components
``task_axes`` of the arm frame: (0, 1) for a planar arm, (0, 1, 2) for the Omni and (1, 2) for
the Omni 2-DOF (theta_1 = 0). ``overlay`` draws the master through the master-to-slave mapping
x_s = offset + s R x_m, in the slave's place. All lengths in metres.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import numpy as np

Array = np.ndarray

#: arm frame -> scene for the Omni's device frame and for planar arms (a rotation of +90 deg
#: about x: (x, y, z) -> (x, -z, y))
UPRIGHT = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]])
#: the Omni 2-DOF's device frame -> scene: (X, Y, Z) -> (Y, -X, Z)
TASK_PLANE_YZ = np.array([[0.0, 1.0, 0.0], [-1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])


def _pin_chain(path: str) -> tuple[Any, Any, list[int], Any]:
    import pinocchio as pin

    model = pin.buildModelFromUrdf(path)
    data = model.createData()
    tip = model.getFrameId(model.frames[len(model.frames) - 1].name)
    return pin, model, [tip], data


class Skeleton:
    """q [rad] -> the joint origins and the tip of one arm in its own frame, (k, 3) [m]."""

    def __init__(self, robot: Any):
        self.robot = robot
        self.name = robot.name
        self.task_axes: tuple[int, ...] = _task_axes(robot)
        self._map = getattr(robot, "urdf_joint_angles", None)
        path = robot.urdf_path
        if path is not None and not path.startswith("/"):
            from robots import builtin_urdf

            path = builtin_urdf(path)
        self._pin = None
        if getattr(robot, "model", None) is not None and getattr(robot, "fid", None) is not None:
            # a URDF arm: its own model, with the joints it locks (fingers, a gripper) taken out
            import pinocchio as pin

            self._pin, self._model, self._tips = pin, robot.model, [robot.fid]
            self._data = robot.model.createData()
        elif path is not None:
            self._pin, self._model, self._tips, self._data = _pin_chain(path)

    def points(self, q: Array) -> Array:
        q = np.asarray(q, float)
        if self._pin is None:  # a planar chain without a URDF: cumulative angles
            L = np.asarray(self.robot.phi_kin, float)[: len(q)]
            a = np.cumsum(q)
            xy = np.vstack([[0.0, 0.0], np.cumsum(np.c_[L * np.cos(a), L * np.sin(a)], axis=0)])
            return np.c_[xy, np.zeros(len(xy))]
        qu = self._map(q) if self._map is not None else q
        pin = self._pin
        pin.forwardKinematics(self._model, self._data, qu)
        pin.updateFramePlacements(self._model, self._data)
        pts = [np.array(self._data.oMi[i].translation) for i in range(self._model.njoints)]
        pts += [np.array(self._data.oMf[f].translation) for f in self._tips]
        out = [pts[0]]
        for p in pts[1:]:  # joints at one place (the Omni's turret and shoulder) drawn once
            if np.linalg.norm(p - out[-1]) > 1e-9:
                out.append(p)
        return np.array(out)

    def frame_of_task(self, x: Array, rest: Array | None = None) -> Array:
        """A point of the arm frame (3,) whose task components are ``x``; the others from
        ``rest`` (default 0)."""
        p = np.zeros(3) if rest is None else np.array(rest, float)
        p[list(self.task_axes)] = np.asarray(x, float)[: len(self.task_axes)]  # a pose task: its position
        return p


def _task_axes(robot: Any) -> tuple[int, ...]:
    axes = getattr(robot, "axes", None)
    if axes is not None:
        return tuple(int(a) for a in axes)
    if robot.name == "omni_2d":
        return (1, 2)
    return tuple(range(robot.m))


@dataclasses.dataclass
class Placement:
    """p_scene = A p_arm + b."""

    A: Array
    b: Array

    def __call__(self, p: Array) -> Array:
        p = np.asarray(p, float)
        return p @ self.A.T + self.b

    def inverse(self, p_scene: Array) -> Array:
        return (np.asarray(p_scene, float) - self.b) @ self.A


def placement(robot: Any, offset: Array | tuple[float, float, float] = (0.0, 0.0, 0.0)) -> Placement:
    """The display transform of ``robot`` (see the module docstring), moved by ``offset`` [m]. A
    URDF arm whose world frame has z up (the URDF convention: the shipped arms, a user's URDF)
    stands as it is."""
    if getattr(robot, "up", None) == "z":
        return Placement(np.eye(3), np.asarray(offset, float))
    A = TASK_PLANE_YZ if _task_axes(robot) == (1, 2) else UPRIGHT
    return Placement(A.copy(), np.asarray(offset, float))


class ArmView:
    """One arm in the scene: its skeleton, placement and task frame."""

    def __init__(self, robot: Any, offset: Array | tuple[float, float, float] = (0.0, 0.0, 0.0),
                 law_space: str = "task"):
        self.skeleton = Skeleton(robot)
        self.law_space = law_space  # what the arm's law follows: "task" or "joint" (joint PD)
        self.place = placement(robot, offset)
        self.m = robot.m

    def points(self, q: Array) -> Array:
        """(k, 3) scene points of the joint origins and the tip [m]."""
        return self.place(self.skeleton.points(q))

    def task_to_scene(self, x: Array) -> Array:
        return self.place(self.skeleton.frame_of_task(x))

    @property
    def joint_space(self) -> bool:
        """Whether the arm's law follows its joints (joint PD): no task target to drag."""
        return self.law_space == "joint"

    @property
    def has_pose(self) -> bool:
        """Whether the task carries an orientation (a URDF arm's pose task, m = 6)."""
        return bool(getattr(self.skeleton.robot, "pose", False))

    def pose_to_scene(self, x: Array) -> tuple[Array, Array]:
        """A pose task's x = [p; phi] (6,) as a scene frame: (position (3,) [m], orientation
        (w, x, y, z)), the orientation R = A R_0 exp(phi) (robots.urdf: phi is the rotation
        vector relative to R_0, the home orientation)."""
        import pinocchio as pin
        import viser.transforms as tf

        x = np.asarray(x, float)
        R = self.place.A @ self.skeleton.robot.R0 @ pin.exp3(x[3:6])
        return self.place(x[:3]), np.asarray(tf.SO3.from_matrix(R).wxyz, float)

    def scene_to_pose(self, position: Array, wxyz: Array) -> Array:
        """The inverse of :meth:`pose_to_scene`: a scene frame (position (3,) [m], orientation
        (w, x, y, z)) as the pose task's x = [p; phi] (6,), phi = log(R_0^T A^T R_scene) [rad]."""
        import pinocchio as pin
        import viser.transforms as tf

        R = self.place.A.T @ tf.SO3(np.asarray(wxyz, float)).as_matrix()
        phi = pin.log3(self.skeleton.robot.R0.T @ R)
        return np.concatenate([self.place.inverse(position), np.asarray(phi, float)])

    def scene_to_task(self, p: Array) -> Array:
        return self.place.inverse(p)[list(self.skeleton.task_axes)]

    def vector_to_scene(self, f: Array) -> Array:
        """A task-frame vector (a force [N]) as a scene direction (3,)."""
        v = np.zeros(3)
        v[list(self.skeleton.task_axes)] = np.asarray(f, float)
        return self.place.A @ v

    def plane_axes(self) -> tuple[bool, bool, bool]:
        """The scene axes along which the task moves (for a gizmo constrained to the task)."""
        e = np.zeros((3, 3))
        for i in self.skeleton.task_axes:
            e[:, i] = self.place.A[:, i]
        return tuple(bool(np.abs(e[k]).max() > 0.5) for k in range(3))  # type: ignore[return-value]


class Overlay:
    """The master drawn in the slave's place through the mapping x_s = offset + s R x_m: each
    of the master's points goes to the slave frame point with those task coordinates."""

    def __init__(self, master: ArmView, slave: ArmView, mapping: Any):
        self.master, self.slave = master, slave
        m = master.m
        self.R = np.eye(m) if mapping is None else np.asarray(mapping.R, float)
        self.s = 1.0 if mapping is None else float(mapping.scale)
        self.off = np.zeros(m) if mapping is None else np.asarray(mapping.offset, float)

    def points(self, q_master: Array) -> Array:
        own = self.master.skeleton.points(q_master)
        ax = list(self.master.skeleton.task_axes)
        xs = (own[:, ax] @ (self.s * self.R).T) + self.off
        return np.array([self.slave.task_to_scene(x) for x in xs])

    def task_to_scene(self, x_master: Array) -> Array:
        return self.slave.task_to_scene(self.off + self.s * self.R @ np.asarray(x_master, float))


def wall_box(wall: dict[str, Any], view: ArmView, depth: float = 0.08, extent: float = 0.6) -> dict[str, Array]:
    """A wall (a dict of ``GET /walls``) as a scene box: ``position`` (3,), ``dimensions`` (3,)
    [m] and ``wxyz``. A task-frame box keeps its size (``depth`` across a 2-D task); a
    half-space is a thin slab of side ``extent`` on its boundary, its free side along the
    normal."""
    A = view.place.A
    if wall["type"] == "box":
        c = view.task_to_scene(wall["center"])
        half = np.full(3, depth / 2)
        half[list(view.skeleton.task_axes)] = wall["half"]
        dims = np.abs(A @ (2 * half))
        return {"position": c, "dimensions": dims, "wxyz": np.array([1.0, 0, 0, 0])}
    p = view.task_to_scene(wall["point"])
    n = view.vector_to_scene(wall["normal"])
    n = n / np.linalg.norm(n)
    return {"position": p - 0.001 * n, "dimensions": np.array([extent, extent, 0.002]), "wxyz": quat_z_to(n)}


def quat_z_to(n: Array) -> Array:
    """The unit quaternion (w, x, y, z) turning +z onto the unit vector ``n``."""
    z = np.array([0.0, 0.0, 1.0])
    c = float(np.dot(z, n))
    if c < -1 + 1e-12:
        return np.array([0.0, 1.0, 0.0, 0.0])
    ax = np.cross(z, n)
    q = np.array([1.0 + c, *ax])
    return q / np.linalg.norm(q)


def wall_center(wall: dict[str, Any]) -> list[float]:
    return list(wall["center"] if wall["type"] == "box" else wall["point"])


__all__ = ["TASK_PLANE_YZ", "UPRIGHT", "ArmView", "Overlay", "Placement", "Skeleton", "placement", "quat_z_to", "wall_box", "wall_center"]
