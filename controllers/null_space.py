"""Chapter 3: task-space control of a redundant arm with null-space control of one sub-task.

Auxiliary signals (3.1)-(3.6):

.. math::
    e = x_d - x,\\quad r_a = J^+(\\dot x_d + \\alpha e) + (I_n - J^+ J) h,\\quad r = r_a - \\dot\\theta

Torque (3.9) ``tau = Y phi + K_r r + J^T e - y_s J_s^T`` with the null-space controller (3.15)
``h = -(I - J+J) J_s^T / ||J_s (I - J+J)||^2 [k_s y_s + J_s J+ (xd_dot + alpha e)]``.
Options: the adaptive law (3.27)-(3.28), ``phi_hat_dot = Gamma Y^T r``; the earlier law (3.10)
(no ``y_s J_s^T`` term) and null-space controller (3.17) ``h = -k_s [J_s (I - J+J)]^T y_s``;
no null-space control (h = 0).

Y = Y(theta, thetadot, r_a, r_a_dot) is the regressor of (3.8) with the exact r_a_dot (complex
step, see controllers.law_kernels). Singularity condition (3.16): where ||J_s (I - J+J)|| <= eps the
law sets h = 0 for that evaluation and reports ``singular = 1`` (no division by zero). The
``- y_s J_s^T`` term of (3.9) stays.

The law runs as a compiled kernel (``controllers.law_kernels``). :meth:`CompiledTaskLaw.reference_compute`
is the same law written again in plain NumPy from the equations, through the robot's public
interface (f, J, M, C, G, the regressor), the sub-tasks' NumPy ``reference`` and a sixth-order
central difference for r_a-dot (:func:`controllers.base.rate_along`) instead of the complex
step. It is the kernel's reference (the tests compare them at random states) and runs when
``compiled`` is set to False. With friction that is not regressed (``regress_friction`` False),
the exact-model Y phi has no F_d term: the law does not know that friction.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import TYPE_CHECKING, Any, Literal

import numpy as np
import pydantic
from pydantic import FiniteFloat

from .base import OPTIONS_CONFIG, Array, GainSpec, Law, LawError, LawOutput, rate_along
from .kernel import KernelLaw
from .subtasks import Subtask, limits_array, pack

if TYPE_CHECKING:
    from robots import Robot


class CompiledTaskLaw(KernelLaw):
    """A task-space law of Chapters 3-4 whose computation is a compiled kernel of controllers.law_kernels."""

    ref_space = "task"
    ref_order = 2

    adaptive: bool = False

    def __init__(
        self,
        robot: Robot,
        gains: Mapping[str, Any] | None = None,
        subtasks: Sequence[Subtask] = (),
        phi_hat0: Sequence[float] | None = None,
    ):
        super().__init__(robot, gains)
        self.subtasks = tuple(subtasks)
        self.S = pack(self.subtasks, robot)
        self.lim = limits_array(robot)
        # the compiled kernel on a closed-form robot; on any other (a URDF arm through
        # pinocchio) compute() runs the NumPy reference, the same equations (tested equal)
        self.compiled = robot.model_id >= 0
        self._pack()
        self.phi_hat0 = np.array(robot.phi if phi_hat0 is None else phi_hat0, float)
        if self.phi_hat0.shape != (robot.p,) or not np.all(np.isfinite(self.phi_hat0)):
            raise LawError(
                f"phi_hat0 must be {robot.p} finite numbers ({', '.join(robot.phi_names)}), got {phi_hat0!r}"
            )

    @property
    def n_z(self) -> int:
        """Adaptive laws carry the parameter estimate phi_hat (p,) as their state."""
        return self.robot.p if self.adaptive else 0

    def initial_state(self, q0: Array | None = None, qd0: Array | None = None, ref0: Array | None = None) -> Array:
        return self.phi_hat0.copy() if self.adaptive else np.zeros(0)

    def state_names(self) -> list[str]:
        return [f"{n}_hat" for n in self.robot.phi_names] if self.adaptive else []

    @classmethod
    def _from_options(cls, robot: Any, gains: Mapping[str, Any] | None, opts: pydantic.BaseModel,
                      subtasks: tuple[Any, ...], context: dict[str, Any]) -> Law:
        return cls(robot, gains, subtasks, **opts.model_dump())  # type: ignore[call-arg]

    # -- the plain NumPy reference ---------------------------------------------------------
    def reference_compute(self, t: float, q: Array, qd: Array, ref: Array, z: Array) -> LawOutput:
        """The law in plain NumPy from the thesis's equations (the compiled kernel's reference;
        see the module docstring). Same outputs and diagnostics as :meth:`compute`."""
        terms = self.reference_terms(t, q, qd, ref, z)
        return LawOutput(terms["tau"], terms["zdot"], {name: terms[name] for name, _ in self.diag_layout()})

    def reference_terms(self, t: float, q: Array, qd: Array, ref: Array, z: Array) -> dict[str, Any]:
        """Every term of the NumPy reference by name: tau, zdot, the diagnostics, and r_a,
        r_a_dot [rad/s, rad/s^2], Y_phi [N m] and the Jacobians."""
        raise NotImplementedError

    def _reference_model_term(self, q: Array, qd: Array, ra: Array, ra_dot: Array, r: Array,
                              z: Array) -> tuple[Array, Array]:
        """Y(theta, thetadot, r_a, r_a_dot) phi of (3.8)/(4.13) [N m] and the update
        Gamma Y^T r of (3.28)/(4.15). Exact model: M r_a_dot + C r_a + G (+ F_d thetadot when
        friction is regressed), from the law robot's M, C, G. Adaptive: Y phi_hat, phi_hat = z."""
        rob = self.robot
        if self.adaptive:
            Y = rob.regressor(q, qd, ra, ra_dot)
            return Y @ z, self.gains["Gamma"] * (Y.T @ r)  # (3.27)/(4.14) and (3.28)/(4.15)
        y_phi = rob.mass(q) @ ra_dot + rob.coriolis(q, qd) @ ra + rob.gravity(q)  # (3.8)/(4.13)
        if rob.regress_friction:
            y_phi = y_phi + rob.friction(qd)
        return y_phi, np.zeros(0)


class NullSpaceOptions(pydantic.BaseModel):
    """Options of :class:`NullSpaceLaw`."""

    model_config = OPTIONS_CONFIG
    adaptive: bool = pydantic.Field(False, description="estimate phi by (3.28) (adaptive law (3.27)); else the exact model (3.9)")
    null_space: Literal["3.15", "3.17", "none"] = pydantic.Field("3.15", description="null-space controller h: (3.15), (3.17) or h = 0")
    torque: Literal["3.9", "3.10"] = pydantic.Field("3.9", description="(3.9) with -y_s J_s^T, or the earlier (3.10)")
    phi_hat0: tuple[FiniteFloat, ...] | None = pydantic.Field(None, description="initial estimate of phi (default: the robot's phi)")


class NullSpaceLaw(CompiledTaskLaw):
    """Chapter 3 laws, exact-model (3.9) or adaptive (3.27)-(3.28); see module docstring."""

    name = "ch3-null-space"
    conditions = (
        ('(3.16)', '||J_s (I_n - J^+ J)|| > eps along the motion: the null-space term (3.14) is defined'),
        ('Theorem 3.3.1', 'K_r, alpha and k_s positive: exponential task-space and sub-task tracking where (3.16) holds'),
        ('sampled loop', 'lambda_max(M^-1 K_r) T < 2 at the loop period T (a zero-order hold; docs/model-notes.md)'),
    )
    summary = "Chapter 3: task-space tracking with null-space control of one sub-task, exact model or adaptive"
    Options = NullSpaceOptions
    subtask_count = (0, 1)
    kernel = "CH3"
    gain_specs = (
        GainSpec("alpha", "1/s", 0.0, 1000.0, 2.0, "m", "task error gain, diagonal of alpha", "(3.3)"),
        GainSpec("Kr", "N m s/rad", 0.0, 1000.0, 3.0, "n", "auxiliary error gain, diagonal of K_r", "(3.9)"),
        GainSpec("ks", "1/s", 0.0, 1000.0, 2.0, 1, "sub-task gain k_s", "(3.15)"),
        GainSpec("Gamma", "", 0.0, 1e4, 2.0, "p", "adaptation gain, diagonal of Gamma", "(3.28)", log_scale=True),
        GainSpec("eps", "", 1e-12, 1.0, 1e-6, 1, "singularity threshold on ||J_s (I - J+J)||", "(3.16)", log_scale=True),
    )

    def __init__(
        self,
        robot: Robot,
        gains: Mapping[str, Any] | None = None,
        subtasks: Sequence[Subtask] = (),
        *,
        adaptive: bool = False,
        null_space: str = "3.15",
        torque: str = "3.9",
        phi_hat0: Sequence[float] | None = None,
    ):
        if null_space not in ("3.15", "3.17", "none"):
            raise LawError(f"null_space must be '3.15', '3.17' or 'none', got {null_space!r}")
        if torque not in ("3.9", "3.10"):
            raise LawError(f"torque must be '3.9' or '3.10', got {torque!r}")
        if null_space != "none" and len(subtasks) != 1:
            raise LawError(f"Chapter 3 null-space control takes exactly one sub-task, got {len(subtasks)}")
        self.adaptive, self.null_space, self.torque = bool(adaptive), null_space, torque
        super().__init__(robot, gains, subtasks, phi_hat0)

    def _pack(self) -> None:
        g = self.gains
        self.G = np.concatenate([g["alpha"], g["Kr"], [g["ks"]], g["Gamma"], [g["eps"]], self.robot.phi])
        mode = {"none": 0, "3.15": 1, "3.17": 2}[self.null_space]
        self.cfg = np.array([int(self.adaptive), mode, int(self.torque == "3.9"), self.robot.p], dtype=np.int64)

    def diag_layout(self) -> list[tuple[str, int]]:
        return [("e", self.robot.m), ("ys", 1), ("r", self.robot.n), ("js_null_sq", 1), ("singular", 1)]

    def _reference_ra(self, q: Array, xd: Array, xd_dot: Array, h_on: bool = True) -> tuple[Array, dict[str, Any]]:
        """r_a of (3.5) [rad/s] and its parts, in NumPy; ``h_on`` False: h = 0."""
        rob, g = self.robot, self.gains
        J = rob.jacobian(q)
        e = xd - rob.fk(q)  # (3.1)
        u = xd_dot + g["alpha"] * e  # xdot_d + alpha e
        Jp = J.T @ np.linalg.inv(J @ J.T)  # J+ = J^T (J J^T)^-1
        N = np.eye(rob.n) - Jp @ J  # I_n - J+ J (symmetric)
        ys, Js = self.subtasks[0].reference(rob, q) if self.subtasks else (0.0, np.zeros(rob.n))
        w = N @ Js  # (I_n - J+ J) J_s^T = (J_s (I_n - J+ J))^T
        den = float(w @ w)  # ||J_s (I_n - J+ J)||^2
        h = np.zeros(rob.n)
        if self.null_space == "3.15" and h_on:
            h = -w / den * (g["ks"] * ys + Js @ Jp @ u)  # (3.15)
        elif self.null_space == "3.17":
            h = -g["ks"] * w * ys  # (3.17)
        ra = Jp @ u + N @ h  # (3.5)
        return ra, {"e": e, "ys": ys, "Js": Js, "J": J, "js_null_sq": den, "h": h}

    def reference_terms(self, t: float, q: Array, qd: Array, ref: Array, z: Array) -> dict[str, Any]:
        q, qd, ref, z = (np.asarray(a, float) for a in (q, qd, ref, z))
        eps = self.gains["eps"]
        ra, parts = self._reference_ra(q, ref[0], ref[1])
        singular = self.null_space == "3.15" and not parts["js_null_sq"] > eps * eps  # (3.16) fails
        h_on = not singular  # where (3.16) fails: h = 0 for this evaluation (and along its derivative)
        if singular:
            ra, parts = self._reference_ra(q, ref[0], ref[1], h_on)
        ra_dot = rate_along(lambda qq, a, b: self._reference_ra(qq, a, b, h_on)[0], q, qd, ref)
        r = ra - qd  # (3.6)
        y_phi, zdot = self._reference_model_term(q, qd, ra, ra_dot, r, z)
        tau = y_phi + self.gains["Kr"] * r + parts["J"].T @ parts["e"]  # (3.9)/(3.10)/(3.27)
        if self.torque == "3.9" and self.null_space != "none":
            tau = tau - parts["ys"] * parts["Js"]  # - y_s J_s^T of (3.9)
        return {**parts, "tau": tau, "zdot": zdot, "r": r, "ra": ra, "ra_dot": ra_dot, "Y_phi": y_phi,
                "singular": float(singular)}
