"""Chapter 5: continuous robust task-space control with uncertain kinematics and dynamics.

For a non-redundant arm (n = m), with the link lengths phi_j uncertain:

.. math::
    e = x_d - x \\;(5.1),\\qquad \\hat J = J|_{\\phi_j = \\hat\\phi_j} \\;(5.4),\\qquad
    r = \\hat J^{-1}(\\dot x_d + \\alpha e) - \\dot\\theta \\;(5.3)

    \\tau = (K + I_n)[r(t) - r(0) + \\Gamma \\int_0^t r\\,d\\sigma] + \\Pi(t) \\;(5.14),\\qquad
    \\dot\\Pi = \\beta\\,\\mathrm{Sgn}(r),\\ \\Pi(0) = 0 \\;(5.15)

    \\dot{\\hat\\phi}_j = \\mathrm{proj}\\{\\Gamma_j W_j^T e\\} \\;(5.16)-(5.18)

The law runs as the compiled kernel ``controllers.law_kernels.ch5_eval``; :meth:`RobustLaw.reference_compute`
is the same law in NumPy (its reference in the tests).

The projection stops an estimate at its bound when the update would push it out (with a
fixed-step integrator an estimate can cross a bound by at most one step's update).

Law state z = [integral of r (n), Pi (n), phi_hat_j (p_kin), r(0) (n)]; r(0) is constant
(zero derivative), set by :meth:`initial_state` from the initial measurement so that
tau(0) = Pi(0) = 0.

Gain conditions (5.21)-(5.23): (5.22) lambda_min(alpha) > xi/2 and (5.23) lambda_min(Gamma) >
xi/2, with xi >= ||J_hat(theta)||_inf for all theta, are evaluated by :meth:`gain_conditions`
over the joint range and the projection box. (5.21) bounds beta by |Q_d| + |Q_d_dot| / Gamma_i
with Q_d of (5.10), which depends on the unknown model: it cannot be evaluated and is
reported as such.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import TYPE_CHECKING, Any

import numpy as np
import pydantic
from pydantic import FiniteFloat

from .base import OPTIONS_CONFIG, Array, GainSpec, LawError, LawOutput, require_non_redundant
from .kernel import KernelLaw

if TYPE_CHECKING:
    from robots import Robot


class RobustOptions(pydantic.BaseModel):
    """Options of :class:`RobustLaw`: the link-length estimate's start and projection box [m]."""

    model_config = OPTIONS_CONFIG
    phi_j0: tuple[FiniteFloat, ...] | None = pydantic.Field(None, description="initial link-length estimate (default: nominal)")
    phi_j_min: tuple[FiniteFloat, ...] | None = pydantic.Field(None, description="projection lower bounds (5.18) (default: 0.5 x nominal)")
    phi_j_max: tuple[FiniteFloat, ...] | None = pydantic.Field(None, description="projection upper bounds (5.18) (default: 1.5 x nominal)")


class RobustLaw(KernelLaw):
    """Chapter 5 law (5.14)-(5.18): the compiled kernel ``controllers.law_kernels.ch5_eval``, and
    :meth:`reference_compute` in NumPy (see the module docstring)."""

    name = "ch5-robust"
    conditions = (
        ('(5.21)', 'beta_i >= |Q_di(t)| + |dQ_di/dt(t)| / Gamma_i for all t'),
        ('(5.22)', 'lambda_min(alpha) > xi_J / 2, xi_J >= ||J-hat(theta)||_inf'),
        ('(5.23)', 'lambda_min(Gamma) > xi_J / 2'),
        ('Theorem 5.4.1', 'the entries of K large compared with the initial conditions'),
    )
    summary = "Chapter 5: continuous robust law with an uncertain Jacobian (link lengths estimated, projected)"
    Options = RobustOptions
    ref_space = "task"
    ref_order = 1
    kernel = "CH5"
    gain_specs = (
        GainSpec("alpha", "1/s", 0.0, 1000.0, 10.0, "n", "task error gain, diagonal of alpha", "(5.3)"),
        GainSpec("K", "N m s/rad", 0.0, 100.0, 0.05, "n", "feedback gain, diagonal of K", "(5.14)"),
        GainSpec("Gamma", "1/s", 0.0, 1000.0, 0.1, "n", "integral gain, diagonal of Gamma", "(5.14)"),
        GainSpec("beta", "N m/s", 0.0, 100.0, 0.1, "n", "robust gain, diagonal of beta", "(5.15)"),
        GainSpec("Gamma_j", "", 0.0, 1e4, 2.0, "pk", "kinematic adaptation gain, diagonal of Gamma_j", "(5.17)", log_scale=True),
    )

    def __init__(
        self,
        robot: Robot,
        gains: Mapping[str, Any] | None = None,
        *,
        phi_j0: Sequence[float] | None = None,
        phi_j_min: Sequence[float] | None = None,
        phi_j_max: Sequence[float] | None = None,
    ):
        require_non_redundant(self.name, robot)
        if len(robot.kin_names) == 0:
            raise LawError(f"{self.name} needs a robot with a link-length regressor W_j, not {robot.name!r}")
        self.pk = len(robot.kin_names)
        super().__init__(robot, gains)
        nom = robot.phi_kin
        self.phi_j0 = self._vec("phi_j0", nom if phi_j0 is None else phi_j0)
        self.lo = self._vec("phi_j_min", 0.5 * nom if phi_j_min is None else phi_j_min)
        self.hi = self._vec("phi_j_max", 1.5 * nom if phi_j_max is None else phi_j_max)
        if np.any(self.lo > self.hi) or np.any(self.phi_j0 < self.lo) or np.any(self.phi_j0 > self.hi):
            raise LawError(
                f"projection bounds must satisfy phi_j_min <= phi_j0 <= phi_j_max, got "
                f"{self.lo.tolist()} <= {self.phi_j0.tolist()} <= {self.hi.tolist()}"
            )
        self._init_kernel()

    def _pack(self) -> None:
        g = self.gains
        self.G = np.concatenate([g["alpha"], g["K"], g["Gamma"], g["beta"], g["Gamma_j"], self.lo, self.hi])
        self.cfg = np.array([self.pk, len(self.robot.phi_dyn_names)], dtype=np.int64)

    def diag_layout(self) -> list[tuple[str, int]]:
        n = self.robot.n
        return [("e", n), ("r", n), ("phi_j_hat", self.pk)]

    def _vec(self, name: str, v: Any) -> Array:
        a = np.asarray(v, float)
        if a.shape != (self.pk,) or not np.all(np.isfinite(a)) or np.any(a <= 0):
            raise LawError(f"{name} must be {self.pk} finite lengths > 0 [m] ({', '.join(self.robot.kin_names)}), got {v!r}")
        return a

    @property
    def n_z(self) -> int:
        return 3 * self.robot.n + self.pk

    def state_names(self) -> list[str]:
        j = self.robot.joint_names
        return ([f"int_r.{x}" for x in j] + [f"Pi.{x}" for x in j]
                + [f"{k}_hat" for k in self.robot.kin_names] + [f"r0.{x}" for x in j])

    def _r(self, q: Array, qd: Array, ref: Array, phi_j: Array) -> tuple[Array, Array]:
        e = ref[0] - self.robot.fk(q)  # (5.1)
        J_hat = self.robot.jacobian(q, phi_kin=phi_j)  # (5.4)
        r = np.linalg.solve(J_hat, ref[1] + self.gains["alpha"] * e) - qd  # (5.3)
        return r, e

    def initial_state(self, q0: Array | None = None, qd0: Array | None = None, ref0: Array | None = None) -> Array:
        n = self.robot.n
        z = np.zeros(self.n_z)
        z[2 * n : 2 * n + self.pk] = self.phi_j0
        if q0 is not None and ref0 is not None:
            r0, _ = self._r(np.asarray(q0, float), np.zeros(n) if qd0 is None else np.asarray(qd0, float), ref0, self.phi_j0)
            z[2 * n + self.pk :] = r0
        return z

    def reference_compute(self, t: float, q: Array, qd: Array, ref: Array, z: Array) -> LawOutput:
        n, pk, g = self.robot.n, self.pk, self.gains
        ir, Pi, phi_j, r0 = z[:n], z[n : 2 * n], z[2 * n : 2 * n + pk], z[2 * n + pk :]
        r, e = self._r(q, qd, ref, phi_j)
        tau = (g["K"] + 1.0) * (r - r0 + g["Gamma"] * ir) + Pi  # (5.14)
        mu = g["Gamma_j"] * (self.robot.velocity_regressor(q, qd).T @ e)  # (5.17)
        blocked = ((phi_j <= self.lo) & (mu < 0)) | ((phi_j >= self.hi) & (mu > 0))
        dphi = np.where(blocked, 0.0, mu)  # proj{mu}, (5.18)
        zdot = np.concatenate([r, g["beta"] * np.sign(r), dphi, np.zeros(n)])  # (5.15)
        return LawOutput(tau, zdot, {"e": e, "r": r, "phi_j_hat": phi_j.copy()})

    def _length_basis(self, q: Array) -> tuple[Array, Array]:
        """(J_0 (m, n), B (p_kin, m, n)) with J_hat(q; phi_j) = J_0 + sum_k phi_j[k] B_k."""
        basis = getattr(self.robot, "jacobian_lengths", None)
        if basis is not None:
            J0, B = basis(q)
            return J0, B
        J0 = self.robot.jacobian(q, phi_kin=np.zeros(self.pk))
        return J0, np.stack([self.robot.jacobian(q, phi_kin=e) - J0 for e in np.eye(self.pk)])

    def gain_conditions(self, samples: int = 2000, seed: int = 0) -> dict[str, Any]:
        """(5.22) and (5.23) with xi = the largest ||J_hat||_inf over the joint range and the
        projection box (``samples`` seeded samples of the joints, each at every corner of the
        box: a sampled estimate of the maximum, so xi may be a little low); (5.21) is not
        evaluable.

        J_hat is affine in the link lengths (the velocity kinematics are linear in them,
        Property 1, (2.29)), so each sample takes p_kin + 1 Jacobians (J at zero lengths and at
        each unit length), or one kinematics pass on a URDF arm
        (:meth:`robots.urdf.UrdfRobot.jacobian_lengths`), and the 2^p_kin corners follow by
        linear combination. (Evaluating every corner's Jacobian took 41 s on the UR5's six
        lengths: 128 000 Jacobians in Python.)"""
        rng = np.random.default_rng(seed)
        lim = self.robot.limits
        qs = rng.uniform(lim.q_min, lim.q_max, (samples, self.robot.n))
        corners = np.array(np.meshgrid(*[[a, b] for a, b in zip(self.lo, self.hi, strict=True)])).reshape(self.pk, -1).T
        xi = 0.0
        for q in qs:
            J0, B = self._length_basis(q)
            Jc = J0 + np.tensordot(corners, B, axes=1)  # J_hat at each corner (2^p_kin, m, n)
            xi = max(xi, float(np.abs(Jc).sum(axis=2).max()))
        a_min, g_min = float(np.min(self.gains["alpha"])), float(np.min(self.gains["Gamma"]))
        return {
            "xi_J_hat": float(xi),
            "5.21": "not evaluable: Q_d of (5.10) depends on the uncertain model",
            "5.22": {"lambda_min_alpha": a_min, "bound": xi / 2, "holds": bool(a_min > xi / 2)},
            "5.23": {"lambda_min_Gamma": g_min, "bound": xi / 2, "holds": bool(g_min > xi / 2)},
        }
