"""A master-slave pair as one robot: the combined dynamics (2.45).

Joints are [theta_1 (master, n1); theta_2 (slave, n2)], task coordinates [x_1 (m1); x_2 (m2)].
M, C, G, F_d, J and dJ/dt are block-diagonal; names are prefixed "master." and "slave.".
It runs on the general (Python) path of the simulator.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from .base import Array, Limits, Robot, RobotError


def block_diag(a: Array, b: Array) -> Array:
    """[[a, 0], [0, b]] of two 2-D blocks (scipy.linalg.block_diag's two-block case, without
    scipy's import on every command that builds a pair)."""
    out = np.zeros((a.shape[0] + b.shape[0], a.shape[1] + b.shape[1]), dtype=np.result_type(a, b))
    out[: a.shape[0], : a.shape[1]] = a
    out[a.shape[0] :, a.shape[1] :] = b
    return out


class PairRobot(Robot):
    kernels = None

    def __init__(self, master: Robot, slave: Robot):
        if master.m != slave.m:
            raise RobotError(f"master and slave task spaces differ: m = {master.m} and {slave.m}")
        self.master, self.slave = master, slave
        self.n1, self.n2 = master.n, slave.n
        self.name = f"pair({master.name},{slave.name})"
        self.description = f"teleoperation pair: master {master.name}, slave {slave.name} (2.45)"
        self.n = master.n + slave.n
        self.m = master.m + slave.m
        self.joint_names = tuple(f"master.{j}" for j in master.joint_names) + tuple(f"slave.{j}" for j in slave.joint_names)
        self.task_names = tuple(f"master.{c}" for c in master.task_names) + tuple(f"slave.{c}" for c in slave.task_names)
        self.phi_dyn_names = ()
        self.kin_names = ()
        lim = Limits(
            q_min=np.concatenate([master.limits.q_min, slave.limits.q_min]),
            q_max=np.concatenate([master.limits.q_max, slave.limits.q_max]),
            tau_max=np.concatenate([master.limits.tau_max, slave.limits.tau_max]),
        )
        super().__init__([], [], np.concatenate([master.fd, slave.fd]), False, lim)

    def replace(self, **changes: Any) -> Robot:
        raise RobotError("change the master or the slave, then build a new PairRobot")

    def split(self, v: Array) -> tuple[Array, Array]:
        v = np.asarray(v, float)
        return v[: self.n1], v[self.n1 :]

    def fk(self, q: Array) -> Array:
        a, b = self.split(q)
        return np.concatenate([self.master.fk(a), self.slave.fk(b)])

    def jacobian(self, q: Array, phi_kin: Array | None = None) -> Array:
        a, b = self.split(q)
        return block_diag(self.master.jacobian(a), self.slave.jacobian(b))

    def jacobian_dot(self, q: Array, qd: Array) -> Array:
        (a, b), (da, db) = self.split(q), self.split(qd)
        return block_diag(self.master.jacobian_dot(a, da), self.slave.jacobian_dot(b, db))

    def mass(self, q: Array) -> Array:
        a, b = self.split(q)
        return block_diag(self.master.mass(a), self.slave.mass(b))

    def coriolis(self, q: Array, qd: Array) -> Array:
        (a, b), (da, db) = self.split(q), self.split(qd)
        return block_diag(self.master.coriolis(a, da), self.slave.coriolis(b, db))

    def gravity(self, q: Array) -> Array:
        a, b = self.split(q)
        return np.concatenate([self.master.gravity(a), self.slave.gravity(b)])

    def potential(self, q: Array) -> float:
        a, b = self.split(q)
        return self.master.potential(a) + self.slave.potential(b)

    def regressor(self, q: Array, qd: Array, v: Array, a: Array) -> Array:
        (q1, q2), (d1, d2), (v1, v2), (a1, a2) = self.split(q), self.split(qd), self.split(v), self.split(a)
        return block_diag(self.master.regressor(q1, d1, v1, a1), self.slave.regressor(q2, d2, v2, a2))

    @property
    def phi(self) -> Array:
        return np.concatenate([self.master.phi, self.slave.phi])

    @property
    def phi_names(self) -> tuple[str, ...]:
        return tuple(f"master.{p}" for p in self.master.phi_names) + tuple(f"slave.{p}" for p in self.slave.phi_names)

    def velocity_regressor(self, q: Array, qd: Array) -> Array:
        raise RobotError("a teleoperation pair has no single link-length regressor")
