"""Sub-task functions y_s(theta) and their Jacobians J_s = dy_s/dtheta (3.13), (4.3).

Each sub-task packs into one row for the compiled laws (see controllers.law_kernels); the Jacobians
are analytic. ``evaluate(subtasks, robot, q)`` returns (y_s, J_s) with shapes (k,), (k, n).

Each sub-task also has ``reference(robot, q) -> (y_s, J_s)``: the same function and its
Jacobian written again in plain NumPy from its definition, through the robot's public
interface. It is the compiled ``subtask_eval``'s reference (tests compare the two) and what
the laws' NumPy references (``reference_compute``) use.
"""

from __future__ import annotations

import dataclasses
import typing
from collections.abc import Sequence
from typing import TYPE_CHECKING, Any, ClassVar, Literal

import numpy as np
import pydantic

from .lazy import lazy_import

if TYPE_CHECKING:
    from robots import Robot

    from . import law_kernels as L
else:
    L = lazy_import("controllers.law_kernels")  # the compiled kernels: loaded when a law first runs


class SubtaskError(ValueError):
    """A sub-task that does not fit the robot: names the field, the value and what is allowed."""


@dataclasses.dataclass(frozen=True)
class Subtask:
    #: the sub-task's name in scenario files and the registry ``SUBTASKS``
    key: ClassVar[str] = ""

    def row(self, robot: Robot) -> np.ndarray:
        raise NotImplementedError

    def reference(self, robot: Robot, q: np.ndarray) -> tuple[float, np.ndarray]:
        """(y_s [unit of the sub-task], J_s = dy_s/dtheta, shape (n,)) at q, in plain NumPy."""
        raise NotImplementedError

    def _joint(self, robot: Robot, field: str, j: int) -> int:
        if not isinstance(j, int) or not 0 <= j < robot.n:
            raise SubtaskError(f"{type(self).__name__}.{field} = {j!r}: allowed joint indices 0..{robot.n - 1} ({', '.join(robot.joint_names)})")
        return j


@dataclasses.dataclass(frozen=True)
class JointTarget(Subtask):
    """y_s = theta_j - target (3.39): drives joint j to ``target`` [rad]."""

    key = "joint_target"

    joint: int = 0
    target: float = 0.5

    def row(self, robot: Robot) -> np.ndarray:
        return _row(L.JOINT_TARGET, [self._joint(robot, "joint", self.joint)], self.target)

    def reference(self, robot: Robot, q: np.ndarray) -> tuple[float, np.ndarray]:
        Js = np.zeros(robot.n)
        Js[self.joint] = 1.0
        return float(q[self.joint] - self.target), Js  # (3.39)


@dataclasses.dataclass(frozen=True)
class LaserTracer(Subtask):
    """Laser/camera tracer (4.28): y_s = l1/2 + l2 cos theta2 + l3 cos(theta2 + theta3) - target [m].

    Defined for the planar RRR arm; the link lengths default to the robot's."""

    key = "laser_tracer"

    target: float = 0.0

    def row(self, robot: Robot) -> np.ndarray:
        if robot.n != 3 or robot.m != 2 or len(robot.phi_kin) != 3:
            raise SubtaskError(f"LaserTracer (4.28) is defined for a planar 3-link arm, not {robot.name!r}")
        return _row(L.TRACER, list(robot.phi_kin), self.target)

    def reference(self, robot: Robot, q: np.ndarray) -> tuple[float, np.ndarray]:
        l1, l2, l3 = robot.phi_kin
        s2, s23 = np.sin(q[1]), np.sin(q[1] + q[2])
        y = 0.5 * l1 + l2 * np.cos(q[1]) + l3 * np.cos(q[1] + q[2]) - self.target  # (4.28)
        return float(y), np.array([0.0, -l2 * s2 - l3 * s23, -l3 * s23])


@dataclasses.dataclass(frozen=True)
class JointEqualisation(Subtask):
    """g = (theta_a - theta_b)^2 - target [rad^2] (Section 8.4 uses theta2, theta3 of the RRR arm)."""

    key = "joint_equalisation"

    a: int = 1
    b: int = 2
    target: float = 0.0

    def row(self, robot: Robot) -> np.ndarray:
        a, b = self._joint(robot, "a", self.a), self._joint(robot, "b", self.b)
        if a == b:
            raise SubtaskError("JointEqualisation needs two different joints")
        return _row(L.JOINT_EQUALISATION, [a, b], self.target)

    def reference(self, robot: Robot, q: np.ndarray) -> tuple[float, np.ndarray]:
        d = q[self.a] - q[self.b]
        Js = np.zeros(robot.n)
        Js[self.a], Js[self.b] = 2.0 * d, -2.0 * d
        return float(d * d - self.target), Js


@dataclasses.dataclass(frozen=True)
class JointLimitAvoidance(Subtask):
    """y = mean over joints j0..j0+count-1 of ((theta_i - mid_i) / half_range_i)^2 - target:
    zero at the centre of the range, 1 at the limits."""

    key = "joint_limits"

    first: int = 0
    count: int = 0  # 0: all joints from ``first``
    target: float = 0.0

    def row(self, robot: Robot) -> np.ndarray:
        j0 = self._joint(robot, "first", self.first)
        cnt = self.count or robot.n - j0
        if not 1 <= cnt <= robot.n - j0:
            raise SubtaskError(f"JointLimitAvoidance.count = {self.count!r}: allowed 1..{robot.n - j0}")
        return _row(L.JOINT_LIMITS, [j0, cnt], self.target)

    def reference(self, robot: Robot, q: np.ndarray) -> tuple[float, np.ndarray]:
        cnt = self.count or robot.n - self.first
        sel = slice(self.first, self.first + cnt)
        mid = 0.5 * (robot.limits.q_min + robot.limits.q_max)[sel]
        half = 0.5 * (robot.limits.q_max - robot.limits.q_min)[sel]
        u = (np.asarray(q)[sel] - mid) / half
        Js = np.zeros(robot.n)
        Js[sel] = 2.0 * u / (half * cnt)
        return float(np.mean(u * u) - self.target), Js


@dataclasses.dataclass(frozen=True)
class Manipulability(Subtask):
    """y = sqrt(det(J J^T)) - target [m^m]: drives Yoshikawa's manipulability to ``target``
    (the laws drive y_s to zero, so choose the value to hold, e.g. above the current one)."""

    key = "manipulability"

    target: float = 0.0

    def row(self, robot: Robot) -> np.ndarray:
        if robot.m > 3:  # the kernel's row (a URDF arm evaluates reference(), with pinocchio's dJ/dt)
            raise SubtaskError(f"Manipulability supports m <= 3 task coordinates, got {robot.m}")
        return _row(L.MANIPULABILITY, [], self.target)

    def reference(self, robot: Robot, q: np.ndarray) -> tuple[float, np.ndarray]:
        """w = sqrt(det A), A = J J^T; dw/dtheta_k = w/2 tr(A^-1 dA/dtheta_k) with
        dA/dtheta_k = dJ_k J^T + J dJ_k^T and dJ_k = dJ/dtheta_k, the robot's exact dJ/dt
        along the unit rate e_k."""
        J = robot.jacobian(q)
        A = J @ J.T
        w = float(np.sqrt(np.linalg.det(A)))
        Ai = np.linalg.inv(A)
        Js = np.empty(robot.n)
        for k, e_k in enumerate(np.eye(robot.n)):
            dJ = robot.jacobian_dot(q, e_k)
            Js[k] = 0.5 * w * np.trace(Ai @ (dJ @ J.T + J @ dJ.T))
        return w - self.target, Js


@dataclasses.dataclass(frozen=True)
class ElbowAngle(Subtask):
    """The elbow's swivel angle psi [rad] of a URDF arm: the angle of the elbow's origin about
    the shoulder-wrist line, measured from the plane through that line and the world's up axis
    (positive about the line, shoulder to wrist); y = psi - target. ``shoulder``, ``elbow``,
    ``wrist``: the joints whose origins are those points (0-based; the Panda's and the xArm7's
    defaults 1, 3, 5). On a 7-DOF arm with the hand's pose held it is the self-motion's angle:
    the elbow sub-task of Chapter 3 on the Panda. Needs a URDF arm (joint origins); undefined
    where the shoulder-wrist line is vertical (the up axis gives no reference plane there)."""

    key = "elbow"

    shoulder: int = 1
    elbow: int = 3
    wrist: int = 5
    target: float = 0.0

    def row(self, robot: Robot) -> np.ndarray:
        if getattr(robot, "urdf_path", None) is None or not hasattr(robot, "joint_origins"):
            raise SubtaskError(f"ElbowAngle needs a URDF arm (its joints' origins); {robot.name!r} is a closed-form "
                               f"robot: use joint_target or joint_limits")
        s, e, w = (self._joint(robot, f, getattr(self, f)) for f in ("shoulder", "elbow", "wrist"))
        if not s < e < w:
            raise SubtaskError(f"ElbowAngle: shoulder < elbow < wrist along the chain, got {s}, {e}, {w}")
        return _row(L.ELBOW, [s, e, w, "xyz".index(getattr(robot, "up", "z"))], self.target)

    def reference(self, robot: Robot, q: np.ndarray) -> tuple[float, np.ndarray]:
        """psi and its Jacobian in NumPy from the robot's joint origins (pinocchio): the same
        steps as the compiled row, for all joints at once."""
        p, z = robot.joint_origins(q)  # type: ignore[attr-defined]
        up = np.eye(3)["xyz".index(getattr(robot, "up", "z"))]
        i_s, i_e, i_w = self.shoulder, self.elbow, self.wrist

        def rates(i: int) -> np.ndarray:  # d p_i / d theta_j (n, 3): z_j x (p_i - p_j) for j < i
            out = np.zeros((robot.n, 3))
            out[:i] = np.cross(z[:i], p[i] - p[:i])
            return out

        s = p[i_w] - p[i_s]
        L_ = np.sqrt(s @ s)
        a = s / L_
        d0 = p[i_e] - p[i_s]
        c = d0 @ a
        d = d0 - c * a
        v = up - (up @ a) * a
        X, w = v @ d, np.cross(v, d)
        Y = a @ w
        ds = rates(i_w) - rates(i_s)
        da = (ds - np.outer(ds @ a, a)) / L_
        dd0 = rates(i_e) - rates(i_s)
        dc = dd0 @ a + da @ d0
        dd = dd0 - np.outer(dc, a) - c * da
        dv = -np.outer(da @ up, a) - (up @ a) * da
        dX = dv @ d + dd @ v
        dY = da @ w + np.cross(dv, d) @ a + np.cross(v, dd) @ a
        return float(np.arctan2(Y, X) - self.target), (X * dY - Y * dX) / (X * X + Y * Y)


def _row(kind: int, params: Sequence[float], target: float) -> np.ndarray:
    if not np.isfinite(target):
        raise SubtaskError(f"sub-task target must be finite, got {target!r}")
    r = np.zeros(L.SUB_COLS)
    r[0] = kind
    r[1 : 1 + len(params)] = params
    r[-1] = target
    return r


def pack(subtasks: Sequence[Subtask], robot: Robot) -> np.ndarray:
    """Rows (k, SUB_COLS); k >= 1 (a zero row means no sub-task)."""
    rows = [s.row(robot) for s in subtasks] or [np.zeros(L.SUB_COLS)]
    return np.ascontiguousarray(np.array(rows))


def limits_array(robot: Robot) -> np.ndarray:
    return np.ascontiguousarray(np.vstack([robot.limits.q_min, robot.limits.q_max]))


def evaluate(subtasks: Sequence[Subtask], robot: Robot, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(y_s (k,), J_s (k, n)) at q."""
    from .generated import units as _units

    S = pack(subtasks, robot)  # first: it refuses what the robot cannot give (closed-form kinematics)
    fn = _units.SUBTASK_EVAL.get(robot.model_id)
    if fn is None:  # no compiled kinematics (a URDF arm): the NumPy reference, tested equal
        if not subtasks:  # as the compiled kernel gives for its one zero row: no sub-task
            return np.zeros(1), np.zeros((1, robot.n))
        return evaluate_reference(subtasks, robot, q)
    return fn(S, np.ascontiguousarray(q, float), limits_array(robot), robot.P)


def evaluate_reference(subtasks: Sequence[Subtask], robot: Robot, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(y_s (k,), J_s (k, n)) at q from the plain NumPy ``Subtask.reference`` (k = len(subtasks))."""
    q = np.asarray(q, float)
    rows = [s.reference(robot, q) for s in subtasks]
    return np.array([y for y, _ in rows]), np.array([j for _, j in rows]).reshape(len(rows), robot.n)


SUBTASKS: dict[str, type[Subtask]] = {c.key: c for c in (JointTarget, LaserTracer, JointEqualisation,
                                                          JointLimitAvoidance, Manipulability, ElbowAngle)}


def spec_model(cls: type[Subtask]) -> type[pydantic.BaseModel]:
    """A frozen pydantic model of ``cls`` for scenario files and REST bodies: ``type`` (its key)
    and the dataclass's own fields (floats finite, unknown keys rejected); ``.build()`` gives
    the sub-task. Made from the dataclass, so the fields are declared once."""
    hints = typing.get_type_hints(cls)
    fields: dict[str, Any] = {"type": (Literal[cls.key], cls.key)}  # type: ignore[valid-type]
    for f in dataclasses.fields(cls):
        typ = pydantic.FiniteFloat if hints[f.name] is float else hints[f.name]
        fields[f.name] = (typ, f.default)

    def build(self: pydantic.BaseModel) -> Subtask:
        try:
            return cls(**self.model_dump(exclude={"type"}))
        except SubtaskError:
            raise
        except (TypeError, ValueError) as exc:
            raise SubtaskError(f"{cls.key}: {exc}") from None

    model = pydantic.create_model(  # type: ignore[call-overload]
        f"{cls.__name__}Spec", __config__=pydantic.ConfigDict(extra="forbid", frozen=True, defer_build=True), **fields)
    setattr(model, "build", build)  # noqa: B010
    model.__doc__ = cls.__doc__
    return model  # type: ignore[no-any-return]


SUBTASK_SPECS: dict[str, type[pydantic.BaseModel]] = {key: spec_model(c) for key, c in SUBTASKS.items()}
