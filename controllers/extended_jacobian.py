"""Chapter 4: pseudo-inverse-free (extended-Jacobian) adaptive control with n - m sub-tasks.

x̄ = [f(theta); y_s(theta)] (4.4), J̄ = [J; J_s] (4.6), e = x̄_d - x̄ (4.8) with the sub-task
targets inside y_s, r = J̄^-1 (x̄̇_d + alpha e) - thetadot (4.10),
tau = Y phi_hat + K_r r + J̄^T e (4.14), phi_hat_dot = Gamma Y^T r (4.15). Y is the regressor
of (4.13) with the exact d/dt J̄^-1(...) (complex step, controllers.law_kernels). A singular J̄ (smallest
elimination pivot <= eps) is reported as ``singular = 1`` and the law falls back to r_a = 0
(damping, tau = Y phi_hat - K_r thetadot + J̄^T e) for that evaluation: no division by zero.
``adaptive=False`` uses the law robot's phi (exact model). The diagnostic ``ys`` is y_s itself
(the sub-task values, targets subtracted); ``e`` is the task part x_d - x of (4.8).

:meth:`reference_compute` is the law in plain NumPy (see ``controllers.null_space``): J-bar^-1 by
LAPACK's LU with partial pivoting (its smallest pivot is the singularity measure, as in the
kernel), the time derivative by a sixth-order central difference.
"""

from __future__ import annotations

import warnings
from collections.abc import Mapping, Sequence
from typing import TYPE_CHECKING, Any

import numpy as np
import pydantic
from pydantic import FiniteFloat

from .base import OPTIONS_CONFIG, Array, GainSpec, LawError, rate_along
from .null_space import CompiledTaskLaw
from .subtasks import Subtask, evaluate_reference

if TYPE_CHECKING:
    from robots import Robot


class ExtendedJacobianOptions(pydantic.BaseModel):
    """Options of :class:`ExtendedJacobianLaw`."""

    model_config = OPTIONS_CONFIG
    adaptive: bool = pydantic.Field(True, description="estimate phi by (4.15); else the exact model")
    phi_hat0: tuple[FiniteFloat, ...] | None = pydantic.Field(None, description="initial estimate of phi (default: the robot's phi)")


class ExtendedJacobianLaw(CompiledTaskLaw):
    name = "ch4-extended-jacobian"
    conditions = (
        ('(4.6)', 'the extended Jacobian J-bar stays nonsingular (its pivots above eps) along the motion'),
        ('Theorem 4.4.1', 'alpha, K_r and Gamma positive definite: asymptotic task-space tracking and sub-task control'),
        ('sampled loop', 'lambda_max(M^-1 K_r) T < 2 at the loop period T (a zero-order hold; docs/model-notes.md)'),
    )
    summary = "Chapter 4: pseudo-inverse-free adaptive control with n - m sub-tasks (extended Jacobian)"
    Options = ExtendedJacobianOptions
    subtask_count = (1, 16)
    kernel = "CH4"
    gain_specs = (
        GainSpec("alpha", "1/s", 0.0, 1000.0, 2.0, "n", "extended error gain, diagonal of alpha", "(4.10)"),
        GainSpec("Kr", "N m s/rad", 0.0, 1000.0, 3.0, "n", "auxiliary error gain, diagonal of K_r", "(4.14)"),
        GainSpec("Gamma", "", 0.0, 1e4, 1e-4, "p", "adaptation gain, diagonal of Gamma", "(4.15)", log_scale=True),
        GainSpec("eps", "", 1e-12, 1.0, 1e-6, 1, "singularity threshold on the pivots of J-bar", "(4.6)", log_scale=True),
    )

    def __init__(
        self,
        robot: Robot,
        gains: Mapping[str, Any] | None = None,
        subtasks: Sequence[Subtask] = (),
        *,
        adaptive: bool = True,
        phi_hat0: Sequence[float] | None = None,
    ):
        if len(subtasks) != robot.n - robot.m:
            raise LawError(
                f"the extended Jacobian needs n - m = {robot.n - robot.m} sub-tasks for {robot.name!r}, got {len(subtasks)}"
            )
        self.adaptive = bool(adaptive)
        super().__init__(robot, gains, subtasks, phi_hat0)

    def _pack(self) -> None:
        g = self.gains
        self.G = np.concatenate([g["alpha"], g["Kr"], g["Gamma"], [g["eps"]], self.robot.phi])
        self.cfg = np.array([int(self.adaptive), self.robot.p], dtype=np.int64)

    def diag_layout(self) -> list[tuple[str, int]]:
        k = self.robot.n - self.robot.m
        return [("e", self.robot.m), ("ys", k), ("r", self.robot.n), ("pivot", 1), ("singular", 1)]

    def _reference_ra(self, q: Array, xd: Array, xd_dot: Array) -> tuple[Array, dict[str, Any]]:
        """J-bar^-1 (x-bar-dot_d + alpha e) of (4.10) [rad/s] and its parts, in NumPy."""
        import scipy.linalg  # here, not at the top: validating a scenario needs no scipy

        rob, k = self.robot, self.robot.n - self.robot.m
        ys, Js = evaluate_reference(self.subtasks, rob, q)
        Jb = np.vstack([rob.jacobian(q), Js])  # (4.6)
        e = np.concatenate([xd - rob.fk(q), -ys])  # (4.8) with x-bar_d = [x_d; 0] (4.7): targets inside y_s
        u = np.concatenate([xd_dot, np.zeros(k)]) + self.gains["alpha"] * e
        with warnings.catch_warnings():  # an exactly singular J-bar: its zero pivot is reported below
            warnings.simplefilter("ignore", scipy.linalg.LinAlgWarning)
            lu = scipy.linalg.lu_factor(Jb, check_finite=False)
            pivot = float(np.abs(np.diag(lu[0])).min())
            ra = scipy.linalg.lu_solve(lu, u) if pivot > self.gains["eps"] else np.zeros(rob.n)
        return ra, {"e_bar": e, "ys": ys, "J_bar": Jb, "pivot": pivot}

    def reference_terms(self, t: float, q: Array, qd: Array, ref: Array, z: Array) -> dict[str, Any]:
        q, qd, ref, z = (np.asarray(a, float) for a in (q, qd, ref, z))
        ra, parts = self._reference_ra(q, ref[0], ref[1])
        singular = not parts["pivot"] > self.gains["eps"]
        # a singular J-bar: r_a = 0 and its derivative 0 (pure damping) for this evaluation
        ra_dot = np.zeros(self.robot.n) if singular else rate_along(
            lambda qq, a, b: self._reference_ra(qq, a, b)[0], q, qd, ref)
        r = ra - qd  # (4.10)
        y_phi, zdot = self._reference_model_term(q, qd, ra, ra_dot, r, z)
        tau = y_phi + self.gains["Kr"] * r + parts["J_bar"].T @ parts["e_bar"]  # (4.14)
        return {**parts, "tau": tau, "zdot": zdot, "e": parts["e_bar"][: self.robot.m], "r": r, "ra": ra,
                "ra_dot": ra_dot, "Y_phi": y_phi, "singular": float(singular)}
