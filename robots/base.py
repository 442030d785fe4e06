"""The robot interface: kinematics, dynamics, regressors and limits of one arm.

Conventions (all robots):

* joints are revolute, angles in [rad], rates in [rad/s], torques in [N m];
* ``n`` joints, ``m`` task coordinates (end-effector position components, [m]);
* joint vectors have shape (n,), task vectors (m,), Jacobians (m, n), mass matrices (n, n);
* the dynamic model is (2.33)-(2.34) with tau_d = 0:
  ``M(q) qdd + C(q, qd) qd + G(q) + F_d qd = tau``;
* the dynamic parameter vector ``phi`` enters linearly (Property 5, (2.38)); when the robot's
  viscous friction is regressed, ``phi`` ends with the n friction coefficients;
* the kinematic parameter vector ``phi_kin`` (link lengths) enters the velocity kinematics
  linearly, ``W_j(q, qd) phi_kin = J(q) qd`` (Property 1, (2.29)), which Chapter 5 uses.

A :class:`Robot` is a frozen description plus methods. Closed-form robots also expose
``kernels``, a tuple of compiled functions with fixed signatures (see ``robots._kernels``), and a
``model_id`` through which compiled code (the simulator, the laws) calls them directly
(``robots.dispatch``). Robots without
kernels (URDF through pinocchio) implement the methods in Python and run on the general path.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from typing import Any

import numpy as np
from numpy.typing import NDArray

from . import _kernels as K

Array = NDArray[np.float64]
#: anything np.asarray turns into a float vector
Vector = Sequence[float] | NDArray[Any]


class RobotError(ValueError):
    """Base class of the errors raised for bad robot input."""


class UnknownRobotError(RobotError, KeyError):
    """An unknown robot name; carries the available names."""

    def __init__(self, name: str, available: Sequence[str]):
        self.name = name
        self.available = tuple(available)
        super().__init__(
            f"unknown robot {name!r}; available robots: {', '.join(self.available)}"
        )

    def __str__(self) -> str:  # KeyError would quote the message
        return self.args[0]


class JointLimitError(RobotError):
    """A joint value outside its limits: names the joint, the value and the limits."""

    def __init__(self, robot: str, joint: str, value: float, lower: float, upper: float, what: str = "position"):
        self.robot, self.joint, self.value, self.lower, self.upper = robot, joint, value, lower, upper
        super().__init__(
            f"{robot}: joint {joint!r} {what} {value:.6g} is outside its limits "
            f"[{lower:.6g}, {upper:.6g}]"
        )


class ShapeError(RobotError):
    """An array argument of the wrong shape or with non-finite entries."""


@dataclasses.dataclass(frozen=True)
class Limits:
    """Joint and actuator limits, each shape (n,).

    q_min, q_max: joint position limits [rad]; the simulator's hard stops sit there.
    tau_max: actuator torque limits [N m] (symmetric, |tau_i| <= tau_max_i).
    """

    q_min: Array
    q_max: Array
    tau_max: Array


class Robot:
    """A robot arm. Subclasses fill in the model; this class adds validation and helpers.

    Attributes
    ----------
    name: registry name.
    n, m: number of joints and of task coordinates.
    joint_names, task_names: labels, lengths n and m.
    phi_names, phi: dynamic parameter names and nominal values (Property 5).
    kin_names, phi_kin: kinematic parameter names and values (link lengths [m]).
    fd: viscous friction coefficients, shape (n,) [N m s/rad].
    limits: :class:`Limits`.
    kernels: compiled kernel tuple or None (see module docstring).
    model_id: the closed form's id for compiled code (``robots.dispatch``), or -1.
    P: packed parameter vector passed to the kernels.
    """

    name: str
    n: int
    m: int
    joint_names: tuple[str, ...]
    task_names: tuple[str, ...]
    phi_dyn_names: tuple[str, ...]
    kin_names: tuple[str, ...]
    limits: Limits
    kernels: tuple[Any, ...] | None = None
    reference_kernels: tuple[Any, ...] | None = None
    #: id of the closed form in ``robots.dispatch`` (-1: none; the robot runs through Python)
    model_id: int = -1
    description: str = ""
    urdf_path: str | None = None

    def __init__(
        self,
        phi_dyn: Vector,
        phi_kin: Vector,
        fd: Vector | None = None,
        regress_friction: bool = False,
        limits: Limits | None = None,
    ):
        self.phi_dyn = _finite_vector("phi_dyn", phi_dyn, len(self.phi_dyn_names))
        self.phi_kin = _finite_vector("phi_kin", phi_kin, len(self.kin_names))
        self.fd = _finite_vector("fd", np.zeros(self.n) if fd is None else fd, self.n)
        if np.any(self.fd < 0):
            raise RobotError(f"{self.name}: friction coefficients fd must be >= 0, got {self.fd}")
        self.regress_friction = bool(regress_friction)
        if limits is not None:
            self.limits = limits
        self.P = self._pack()

    # -- parameter handling ---------------------------------------------------------------
    def _pack(self) -> Array:
        """Packed kernel parameters: [phi_dyn, phi_kin, extra constants]."""
        return np.ascontiguousarray(np.concatenate([self.phi_dyn, self.phi_kin, self._extra()]))

    def _extra(self) -> Array:
        return np.zeros(0)

    @property
    def phi_names(self) -> tuple[str, ...]:
        """Names of phi: the dynamic parameters, then friction if it is regressed."""
        fr = tuple(f"fd_{j}" for j in self.joint_names) if self.regress_friction else ()
        return self.phi_dyn_names + fr

    @property
    def phi(self) -> Array:
        """The parameter vector phi of Property 5 (shape (p,))."""
        return np.concatenate([self.phi_dyn, self.fd]) if self.regress_friction else self.phi_dyn.copy()

    @property
    def p(self) -> int:
        return len(self.phi_names)

    def replace(self, **changes: Any) -> Robot:
        """A copy with some of phi_dyn, phi_kin, fd, regress_friction, limits changed."""
        kw = dict(
            phi_dyn=self.phi_dyn, phi_kin=self.phi_kin, fd=self.fd,
            regress_friction=self.regress_friction, limits=self.limits,
        )
        kw.update(changes)
        return type(self)(**kw)  # type: ignore[arg-type]

    def with_friction(self, fd: Vector, regressed: bool = True) -> Robot:
        """A copy with viscous friction F_d = diag(fd) [N m s/rad]."""
        return self.replace(fd=fd, regress_friction=regressed)

    # -- validation -------------------------------------------------------------------------
    def check_q(self, q: Any, name: str = "q") -> Array:
        return _finite_vector(name, q, self.n, self.name)

    def check_within_limits(self, q: Any) -> Array:
        """Return q as an array, or raise JointLimitError naming the first joint outside."""
        q = self.check_q(q)
        lo, hi = self.limits.q_min, self.limits.q_max
        for i in range(self.n):
            if not lo[i] <= q[i] <= hi[i]:
                raise JointLimitError(self.name, self.joint_names[i], float(q[i]), float(lo[i]), float(hi[i]))
        return q

    # -- model, overridden by robots without kernels ----------------------------------------
    def _k(self, i: int) -> Any:
        assert self.kernels is not None
        return self.kernels[i]

    def fk(self, q: Array) -> Array:
        """Forward kinematics x = f(q), shape (m,) [m]."""
        return self._k(0)(_c(q), self.P)

    def jacobian(self, q: Array, phi_kin: Array | None = None) -> Array:
        """Task Jacobian J = df/dq, shape (m, n) [m/rad]; optionally with other link lengths."""
        return self._k(1)(_c(q), self._P_kin(phi_kin))

    def jacobian_dot(self, q: Array, qd: Array) -> Array:
        """dJ/dt along the motion (q, qd), shape (m, n) [m/(rad s)] (exact, complex step)."""
        return self._k(2)(_c(q), _c(qd), self.P)

    def mass(self, q: Array) -> Array:
        """Generalized mass matrix M(q), shape (n, n) [kg m^2]."""
        return self._k(3)(_c(q), self.P)

    def coriolis(self, q: Array, qd: Array) -> Array:
        """Centripetal-Coriolis matrix C(q, qd) (Christoffel form), shape (n, n) [kg m^2/s]."""
        return self._k(4)(_c(q), _c(qd), self.P)

    def gravity(self, q: Array) -> Array:
        """Gravity torque G(q), shape (n,) [N m]."""
        return self._k(5)(_c(q), self.P)

    def potential(self, q: Array) -> float:
        """Potential energy U(q) with G = dU/dq [J] (zero for arms moving in a horizontal plane)."""
        return float(self._k(6)(_c(q), self.P))

    def regressor(self, q: Array, qd: Array, v: Array, a: Array) -> Array:
        """Dynamic regressor Y(q, qd, v, a), shape (n, p), with
        ``Y phi = M(q) a + C(q, qd) v + G(q) + F_d qd`` (Property 5, (2.38) and (3.8))."""
        Y = self._k(7)(_c(q), _c(qd), _c(v), _c(a), self.P)
        return Y if self.regress_friction else Y[:, : len(self.phi_dyn_names)]

    def velocity_regressor(self, q: Array, qd: Array) -> Array:
        """Velocity-kinematics regressor W_j(q, qd), shape (m, p_kin), with
        ``W_j phi_kin = J(q) qd`` (Property 1, (2.29))."""
        return self._k(8)(_c(q), _c(qd), self.P)

    # -- derived --------------------------------------------------------------------------------
    def friction(self, qd: Array) -> Array:
        """Viscous friction torque F_d qd, shape (n,) [N m]."""
        return np.asarray(self.fd * np.asarray(qd, dtype=float), dtype=np.float64)

    def forward_dynamics(self, q: Array, qd: Array, tau: Array) -> Array:
        """Joint acceleration of (2.33) for torque tau, shape (n,) [rad/s^2]."""
        rhs = np.asarray(tau, float) - self.coriolis(q, qd) @ qd - self.gravity(q) - self.friction(qd)
        return np.asarray(np.linalg.solve(self.mass(q), rhs), dtype=np.float64)

    def energy(self, q: Array, qd: Array) -> float:
        """Total mechanical energy 1/2 qd^T M qd + U(q) [J]."""
        qd = np.asarray(qd, float)
        return 0.5 * float(qd @ self.mass(q) @ qd) + self.potential(q)

    def _P_kin(self, phi_kin: Array | None) -> Array:
        if phi_kin is None:
            return self.P
        P = self.P.copy()
        k0 = len(self.phi_dyn_names)
        P[k0 : k0 + len(self.kin_names)] = _finite_vector("phi_kin", phi_kin, len(self.kin_names))
        return P

    @property
    def task_units(self) -> tuple[str, ...]:
        """The unit of each task coordinate (m,): "m" for a position; a pose task's rotation
        coordinates are "rad" (:class:`robots.urdf.UrdfRobot`)."""
        return ("m",) * self.m

    @property
    def home(self) -> Array:
        """A default configuration inside the limits (the middle of each range)."""
        return 0.5 * (self.limits.q_min + self.limits.q_max)

    def describe(self) -> dict[str, Any]:
        """A JSON-ready summary, for listings and the API."""
        return {
            "name": self.name,
            "description": self.description,
            "n": self.n,
            "m": self.m,
            "joints": list(self.joint_names),
            "task": list(self.task_names),
            "phi": dict(zip(self.phi_names, self.phi.tolist(), strict=True)),
            "phi_kin": dict(zip(self.kin_names, self.phi_kin.tolist(), strict=True)),
            "q_min": self.limits.q_min.tolist(),
            "q_max": self.limits.q_max.tolist(),
            "tau_max": self.limits.tau_max.tolist(),
            "compiled": self.kernels is not None,
        }

    def __repr__(self) -> str:
        return f"<{type(self).__name__} {self.name!r} n={self.n} m={self.m}>"


def _c(x: Any) -> Array:
    return np.ascontiguousarray(x, dtype=np.float64)


def _finite_vector(name: str, x: Any, n: int, owner: str = "") -> Array:
    pre = f"{owner}: " if owner else ""
    try:
        a = np.ascontiguousarray(x, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise ShapeError(f"{pre}{name} must be a vector of {n} numbers, got {x!r}") from exc
    if a.shape != (n,):
        raise ShapeError(f"{pre}{name} must have shape ({n},), got shape {a.shape}")
    bad = np.flatnonzero(~np.isfinite(a))
    if bad.size:
        raise ShapeError(f"{pre}{name}[{bad[0]}] = {a[bad[0]]} is not finite")
    return a


def kernels_of(*fns: Any) -> tuple[Any, ...]:
    """Bundle compiled kernels in the order of ``robots._kernels.KERNEL_SIGNATURES``."""
    assert len(fns) == len(K.KERNEL_SIGNATURES)
    return tuple(fns)
