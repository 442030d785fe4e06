"""The simulated plant: a robot's rigid-body dynamics with hard stops.

Integrates ``M(q) qdd + C(q, qd) qd + G(q) + F_d qd = tau + tau_stop`` where ``tau_stop`` is a
stiff spring-damper at each joint limit (active beyond the limit; the damper acts only while the
joint moves further in, so it never pulls the joint into the stop). Robots with compiled kernels
use ``sim.plant_kernels``; others (URDF) use the same equations through Python.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from robots import Robot

from . import plant_kernels as _plant
from .errors import SetupError
from .generated import units as _units
from .integrators import METHOD_ID, TABLEAUX, check_method

Array = np.ndarray

#: method id -> name (the inverse of METHOD_ID), for :meth:`Plant.advance`'s Python path
_METHOD_NAME = {v: k for k, v in METHOD_ID.items()}


@dataclasses.dataclass(frozen=True)
class HardStops:
    """Joint hard stops at the robot's position limits.

    stiffness [N m/rad], damping [N m s/rad], transition delta [rad] of the progressive spring
    (``sim.plant_kernels.stop_torque``); enabled=False removes them. The defaults hold the built-in
    arms' torque limits within a few hundredths of a radian and stay well inside the stability
    region of ODE3/RK4 at 1 ms for their mass matrices.
    """

    enabled: bool = True
    stiffness: float = 20.0
    damping: float = 0.1
    delta: float = 0.005

    def __post_init__(self) -> None:
        for name in ("stiffness", "damping", "delta"):
            v = getattr(self, name)
            if not np.isfinite(v) or v < 0:
                raise SetupError(f"hard stop {name} must be finite and >= 0, got {v!r}")

    def vector(self) -> Array:
        if self.delta <= 0:
            raise SetupError(f"hard stop delta must be > 0, got {self.delta!r}")
        return np.array([self.stiffness, self.damping, self.delta]) if self.enabled else np.zeros(3)


class Plant:
    """A robot plus hard stops; state y = [q, qd], shape (2n,)."""

    def __init__(self, robot: Robot, stops: HardStops | None = None):
        self.robot = robot
        self.stops = stops or HardStops()
        self._stop = self.stops.vector()
        self._qmin = np.ascontiguousarray(robot.limits.q_min, float)
        self._qmax = np.ascontiguousarray(robot.limits.q_max, float)
        self._fd = np.ascontiguousarray(robot.fd, float)
        self.compiled = robot.model_id >= 0

    def kernel_params(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """(F_d (n,), q_min (n,), q_max (n,), the stops' (k, b, delta)): what the compiled plant
        step takes besides the robot and the state."""
        return self._fd, self._qmin, self._qmax, self._stop

    def advance(self, y: Array, tau: Array, h: float, nsub: int, method_id: int, info: Array,
                W: Array | None = None, acc: Array | None = None) -> int:
        """The hot path of :meth:`steps_elements`, for a loop that calls it every tick (the
        realtime simulated device): y (2n,) advanced in place by ``nsub`` steps of ``h`` [s] with
        ``tau`` (n,) [N m] held, the elements W (walls, couplings) acting at every stage when
        given, with ``acc`` (2,) their port energies [J]. No argument checks (they cost ~10 us a
        call): the caller passes contiguous float arrays, ``method_id`` from
        :data:`sim.integrators.METHOD_ID` and ``info`` (1,) int64. Returns 0, or the 1-based
        failing step with the failing state index in ``info[0]``."""
        if self.compiled:
            r = self.robot
            if W is not None and W.shape[0]:
                return int(_units.PLANT_STEPS_ELEMENTS[r.model_id](r.P, self._fd, y, tau, h, nsub, method_id, self._qmin,
                                                                   self._qmax, self._stop, info, W, acc))
            return int(_units.PLANT_STEPS[r.model_id](r.P, self._fd, y, tau, h, nsub, method_id, self._qmin, self._qmax,
                                                      self._stop, info))
        status, joint = self.steps_elements(y, tau, h, nsub, _METHOD_NAME[method_id], np.zeros((0, _plant.ELEM_COLS)) if W is None else W,
                                            np.zeros(2) if acc is None else acc)
        info[0] = joint
        return status

    def warm_up(self) -> None:
        """Load the compiled plant functions now (from the kernel cache, ~10-50 ms the first
        time), not in the first ticks of a loop; a no-op for a robot without compiled kernels."""
        if not self.compiled:
            return
        r, n = self.robot, self.robot.n
        y = np.concatenate([0.5 * (self._qmin + self._qmax), np.zeros(n)])
        info = np.full(1, -1, dtype=np.int64)
        W = np.zeros((1, _plant.ELEM_COLS))
        self.advance(y.copy(), np.zeros(n), 1e-6, 1, 1, info)
        self.advance(y.copy(), np.zeros(n), 1e-6, 1, 1, info, W, np.zeros(2))
        _units.ELEMENTS_TORQUE[r.model_id](r.P, y[:n].copy(), y[n:].copy(), W, 0)
        self.accel(y[:n], y[n:], np.zeros(n))

    def stop_torque(self, q: Array, qd: Array) -> Array:
        k, b, delta = self._stop
        t = np.zeros_like(q)
        if k > 0:
            for i in range(len(q)):
                if q[i] > self._qmax[i]:
                    t[i] = _plant.stop_torque(q[i] - self._qmax[i], qd[i], k, b, delta)
                elif q[i] < self._qmin[i]:
                    t[i] = -_plant.stop_torque(self._qmin[i] - q[i], -qd[i], k, b, delta)
        return t

    def stop_potential(self, q: Array) -> float:
        """Energy stored in the stop springs [J]."""
        k, _, d = self._stop
        if k == 0:
            return 0.0
        pen = np.maximum(q - self._qmax, 0.0) + np.maximum(self._qmin - q, 0.0)
        return float(k * np.sum(pen**2 / 2 - d * pen + d * d * np.log1p(pen / d)))

    def accel(self, q: Array, qd: Array, tau: Array) -> Array:
        """qdd for applied joint torque tau (actuators plus external), shape (n,) [rad/s^2]."""
        q = np.ascontiguousarray(q, float)
        qd = np.ascontiguousarray(qd, float)
        tau = np.ascontiguousarray(tau, float)
        if self.compiled:
            return _units.STOP_TORQUE_AND_ACCEL[self.robot.model_id](
                self.robot.P, self._fd, q, qd, tau, self._qmin, self._qmax, self._stop
            )
        try:
            return self.robot.forward_dynamics(q, qd, tau + self.stop_torque(q, qd))
        except Exception:
            return np.full(self.robot.n, np.nan)

    def steps(self, y: Array, tau: Array, h: float, nsub: int, method: str = "rk4") -> tuple[int, int]:
        """Advance y in place by nsub steps of h [s] with tau held.

        Returns (0, -1), or (the 1-based failing step, the joint whose position or rate became
        non-finite); y then holds the last finite state."""
        return self.steps_elements(y, tau, h, nsub, method, np.zeros((0, _plant.ELEM_COLS)), np.zeros(2))

    def steps_elements(
        self, y: Array, tau: Array, h: float, nsub: int, method: str, W: Array, acc: Array
    ) -> tuple[int, int]:
        """:meth:`steps` with task-space elements W (walls, couplings; ``sim.plant_kernels``) acting at
        every solver stage; acc (2,) accumulates the energy into the arm through the
        environment and operator ports [J]. W's armed flags are updated in place."""
        check_method(method)
        tau = np.ascontiguousarray(tau, float)
        n = self.robot.n
        if self.compiled:
            info = np.full(1, -1, dtype=np.int64)
            status = int(_units.PLANT_STEPS_ELEMENTS[self.robot.model_id](
                self.robot.P, self._fd, y, tau, float(h), int(nsub),
                METHOD_ID[method], self._qmin, self._qmax, self._stop, info, W, acc,
            ))
            return status, (int(info[0]) % n if status else -1)
        _, a, b = TABLEAUX[method]
        r = self.robot
        for step in range(nsub):
            ks: list[Array] = []
            ps: list[Array] = []
            for i in range(len(b)):
                yi = y + h * sum((a[i][j] * ks[j] for j in range(i)), np.zeros_like(y))
                q, qd = yi[:n], yi[n:]
                if W.shape[0] == 0:
                    ks.append(np.concatenate([qd, self.accel(q, qd, tau)]))
                    ps.append(np.zeros(2))
                    continue
                J = r.jacobian(q)
                xd = J @ qd
                f = _plant.elements_force(r.fk(q), xd, W, 1 if i == 0 else 0)
                ks.append(np.concatenate([qd, self.accel(q, qd, tau + J.T @ f.sum(axis=0))]))
                ps.append(f @ xd)
            new = y + h * sum(bi * ki for bi, ki in zip(b, ks, strict=True))
            bad = np.flatnonzero(~np.isfinite(new))
            if bad.size:
                return step + 1, int(bad[0]) % n
            acc += h * sum(bi * pi for bi, pi in zip(b, ps, strict=True))
            y[:] = new
        return 0, -1

    def energy(self, q: Array, qd: Array) -> float:
        """Kinetic + gravity potential + stop-spring energy [J]."""
        return self.robot.energy(q, qd) + self.stop_potential(np.asarray(q, float))
