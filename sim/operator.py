"""Operator models (the human on the master) and the master-to-slave task mapping.

Each operator model is a callable ``(t, q, qd) -> joint torque`` [N m] on one arm, usable as the
simulator's ``tau_ext`` (alone or summed with an :class:`sim.environment.Environment`):

* :class:`SinusoidalForces`: joint torques a_i sin(2 pi f t + ph_i), e.g. Section 7.4's
  tau_f1 = 1e-3 (sin, cos, sin) of 2 pi t;
* :class:`VirtualCoupling`: a spring-damper from a target position to the end-effector,
  f = K (x_target - x) - B xdot, tau = J^T f; the browser's drag handle will move the target;
* :class:`RecordedForce`: task-space forces from a CSV (t, f_1..f_m), linearly interpolated
  and held outside the recording, tau = J^T f.

:class:`TaskMapping` maps master task coordinates to slave ones: x_s = offset + scale R x_m
(R orthonormal, scale > 0), velocities by scale R, and forces back to the master by
f_m = scale R^T f_s, so that the power f.v is the same on both sides.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np
from numpy.typing import ArrayLike

from controllers.trajectories import read_numeric_csv
from robots import Robot

from . import plant_kernels as _plant

Array = np.ndarray


class OperatorError(ValueError):
    """Bad operator or mapping input: names the field, the value and what is allowed."""


def _finite(name: str, v: object, shape: tuple[int, ...] | None = None) -> Array:
    a = np.asarray(v, float)
    if (shape is not None and a.shape != shape) or not np.all(np.isfinite(a)):
        want = f"shape {shape}" if shape else "finite values"
        raise OperatorError(f"{name} must be finite with {want}, got {v!r}")
    return a


class SinusoidalForces:
    """Joint torques a_i sin(2 pi f t + ph_i) [N m]."""

    def __init__(self, amplitude: Sequence[float], frequency: float, phase: Sequence[float]):
        self.a = _finite("amplitude", amplitude)
        self.ph = _finite("phase", phase, self.a.shape)
        if not np.isfinite(frequency) or frequency < 0:
            raise OperatorError(f"frequency must be finite and >= 0 [Hz], got {frequency!r}")
        self.f = float(frequency)

    @classmethod
    def section_7_4_master(cls) -> SinusoidalForces:
        """tau_f1 = 0.001 [sin(2 pi t), cos(2 pi t), sin(2 pi t)] (Section 7.4)."""
        return cls([1e-3] * 3, 1.0, [0.0, np.pi / 2, 0.0])

    @classmethod
    def section_7_4_slave(cls) -> SinusoidalForces:
        """tau_f2 = 0.001 [cos(2 pi t), sin(2 pi t), cos(2 pi t)] (Section 7.4)."""
        return cls([1e-3] * 3, 1.0, [np.pi / 2, 0.0, np.pi / 2])

    def __call__(self, t: float, q: Array, qd: Array) -> Array:
        return self.a * np.sin(2 * np.pi * self.f * t + self.ph)


class VirtualCoupling:
    """f = K (x_target - x) - B xdot on the end-effector, tau = J^T f.

    stiffness K [N/m], damping B [N s/m]; ``target`` (m,) [m] may be moved between calls.
    """

    def __init__(self, robot: Robot, target: ArrayLike, stiffness: float = 50.0, damping: float = 1.0):
        self.robot = robot
        for name, v in (("stiffness", stiffness), ("damping", damping)):
            if not np.isfinite(v) or v < 0:
                raise OperatorError(f"virtual coupling {name} must be finite and >= 0, got {v!r}")
        self.K, self.B = float(stiffness), float(damping)
        self.target = _finite("target", target, (robot.m,))

    def move(self, target: ArrayLike) -> None:
        self.target = _finite("target", target, (self.robot.m,))

    def row(self) -> Array:
        """The coupling as a compiled element (``sim.plant_kernels``), operator port, so the plant
        evaluates it at every solver stage."""
        r = np.zeros(_plant.ELEM_COLS)
        m = self.robot.m
        r[0], r[1], r[2], r[3], r[4], r[11] = _plant.COUPLING, 1.0, 1.0, self.K, self.B, 1.0
        r[5 : 5 + m] = self.target
        return r

    def force(self, q: Array, qd: Array) -> Array:
        x = self.robot.fk(q)
        return self.K * (self.target - x) - self.B * (self.robot.jacobian(q) @ qd)

    def __call__(self, t: float, q: Array, qd: Array) -> Array:
        return self.robot.jacobian(q).T @ self.force(q, qd)


class RecordedForce:
    """Task-space forces recorded in a CSV with header t, f_1, ..., f_m; tau = J^T f."""

    def __init__(self, robot: Robot, path: str | Path):
        path = Path(path)
        data = read_numeric_csv(path, "force recording", OperatorError)
        if data.ndim != 2 or data.shape[0] < 2 or data.shape[1] != robot.m + 1:
            raise OperatorError(f"{path}: need at least 2 rows of t and {robot.m} force columns")
        if not np.all(np.isfinite(data)) or np.any(np.diff(data[:, 0]) <= 0):
            raise OperatorError(f"{path}: times must increase and values be finite")
        self.robot, self.t, self.f = robot, data[:, 0], data[:, 1:]

    def force(self, t: float) -> Array:
        return np.array([np.interp(t, self.t, self.f[:, j]) for j in range(self.f.shape[1])])

    def __call__(self, t: float, q: Array, qd: Array) -> Array:
        return self.robot.jacobian(q).T @ self.force(t)


class TaskMapping:
    """x_slave = offset + scale R x_master (see module docstring)."""

    def __init__(self, offset: ArrayLike, rotation: Sequence[Sequence[float]] | Array | None = None, scale: float = 1.0):
        self.offset = _finite("offset", offset)
        m = len(self.offset)
        self.R = np.eye(m) if rotation is None else _finite("rotation", rotation, (m, m))
        if not np.allclose(self.R.T @ self.R, np.eye(m), atol=1e-9) or np.linalg.det(self.R) < 0:
            raise OperatorError(f"rotation must be a proper rotation matrix (R^T R = I, det R = 1), got {self.R.tolist()}")
        if not np.isfinite(scale) or scale <= 0:
            raise OperatorError(f"scale must be finite and > 0, got {scale!r}")
        self.scale = float(scale)

    @classmethod
    def coordinating(cls, x_master0: ArrayLike, x_slave0: ArrayLike, rotation=None, scale: float = 1.0) -> TaskMapping:
        """The mapping that puts both start poses into coordination: offset = x_s0 - s R x_m0."""
        xm = np.asarray(x_master0, float)
        R = np.eye(len(xm)) if rotation is None else np.asarray(rotation, float)
        return cls(np.asarray(x_slave0, float) - scale * R @ xm, R, scale)

    def to_slave(self, x_master: Array) -> Array:
        return self.offset + self.scale * self.R @ x_master

    def to_master(self, x_slave: Array) -> Array:
        return self.R.T @ (x_slave - self.offset) / self.scale

    def velocity_to_slave(self, v_master: Array) -> Array:
        return self.scale * self.R @ v_master

    def force_to_master(self, f_slave: Array) -> Array:
        return self.scale * self.R.T @ f_slave
