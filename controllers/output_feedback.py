"""Chapter 6: robust output-feedback task-space control with a high-gain observer.

Only the task-space position x is measured (velocities are not used):

.. math::
    e = x_d - x \\;(6.5),\\qquad r = \\dot e + 2e \\;(6.6)

    \\tau = D\\,\\mathrm{Sat}(K \\hat r) + D\\,\\tau_{ff} \\;(6.7)

    \\dot{\\hat r} = \\frac{1}{\\epsilon^2}\\alpha_2 (e - \\hat e) \\;(6.8),\\qquad
    \\dot{\\hat e} = \\hat r - 2\\hat e + \\frac{1}{\\epsilon}\\alpha_1 (e - \\hat e) \\;(6.9)

D is the sign matrix of the SDU decomposition J M^-1 = S D U (6.3), computed from the law
robot's model at the measured configuration (:func:`sdu`); the thesis assumes it known. For the
Omni 2-DOF it is I along the Section 6.3 path but flips sign where det J changes sign inside the
joint range (where the law's sign convention then changes: tests check the study stays clear). Sat clips each entry to
+-tau_sat. tau_ff = 0 (the thesis uses no feed-forward term). Law state z = [e_hat (n), r_hat (n)].

The law runs as the compiled kernel ``controllers.law_kernels.ch6_eval`` (D from the pivots' signs of
J M^-1 with M^-1 J^T by LDL^T); :meth:`OutputFeedbackLaw.reference_compute` is the same law in
NumPy (:func:`sdu` in full). Where the decomposition does not exist (a zero leading minor) the
reference raises and the kernel returns a non-finite torque: both are faults in the loop.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import TYPE_CHECKING, Any

import numpy as np

from .base import Array, GainSpec, LawError, LawOutput, require_non_redundant
from .kernel import KernelLaw

if TYPE_CHECKING:
    from robots import Robot


def sdu(A: Array) -> tuple[Array, Array, Array]:
    """A = S D U (6.3): S symmetric positive-definite, D diagonal +-1, U unit upper triangular.

    From the LDU factorisation A = L D1 U (no pivoting; needs non-zero leading principal minors):
    S = L |D1| L^T, D = sign(D1), U' = (D L^-T D) U (docs/model-notes.md). Returns (S, D, U').
    """
    A = np.asarray(A, float)
    n = A.shape[0]
    L = np.eye(n)
    Ur = A.copy()
    for j in range(n):
        if abs(Ur[j, j]) < 1e-300:
            raise LawError(f"SDU decomposition needs non-zero leading principal minors; minor {j + 1} is zero")
        for i in range(j + 1, n):
            L[i, j] = Ur[i, j] / Ur[j, j]
            Ur[i, :] -= L[i, j] * Ur[j, :]
    d1 = np.diag(Ur).copy()
    U = Ur / d1[:, None]  # unit upper triangular
    D = np.diag(np.sign(d1))
    S = L @ np.diag(np.abs(d1)) @ L.T
    Up = D @ np.linalg.inv(L).T @ D @ U
    return S, D, Up


class OutputFeedbackLaw(KernelLaw):
    """Chapter 6 law (6.5)-(6.9): the compiled kernel ``controllers.law_kernels.ch6_eval``, and
    :meth:`reference_compute` in NumPy (see the module docstring)."""

    name = "ch6-output-feedback"
    conditions = (
        ('Theorem 6.2.1', 'K, alpha_1, alpha_2 positive and epsilon small: uniformly ultimately bounded tracking'),
        ('sampled loop', 'epsilon well above the loop period: the observer poles ~ alpha/epsilon must stay below the Nyquist rate'),
    )
    ref_space = "task"
    ref_order = 1
    kernel = "CH6"
    summary = "Chapter 6: robust output feedback (position only) with a high-gain observer"
    gain_specs = (
        GainSpec("K", "N m s/m", 0.0, 1000.0, 3.0, "n", "control gain, diagonal of K", "(6.7)"),
        GainSpec("alpha1", "", 0.0, 1000.0, 10.0, "n", "observer gain, diagonal of alpha_1", "(6.9)"),
        GainSpec("alpha2", "", 0.0, 1000.0, 10.0, "n", "observer gain, diagonal of alpha_2", "(6.8)"),
        GainSpec("epsilon", "", 1e-4, 1.0, 0.01, 1, "high-gain observer parameter epsilon", "(6.8)-(6.9)", log_scale=True),
        GainSpec("tau_sat", "N m", 0.0, 10.0, 0.4, 1, "saturation level of Sat", "(6.7)"),
    )

    def __init__(self, robot: Robot, gains: Mapping[str, Any] | None = None):
        require_non_redundant(self.name, robot)
        super().__init__(robot, gains)
        self._init_kernel()

    def _pack(self) -> None:
        g = self.gains
        self.G = np.concatenate([g["K"], g["alpha1"], g["alpha2"], [g["epsilon"], g["tau_sat"]]])
        self.cfg = np.zeros(1, dtype=np.int64)

    def diag_layout(self) -> list[tuple[str, int]]:
        n = self.robot.n
        return [("e", n), ("e_hat", n), ("r_hat", n), ("D", n)]

    @property
    def n_z(self) -> int:
        return 2 * self.robot.n

    def state_names(self) -> list[str]:
        return [f"e_hat.{c}" for c in self.robot.task_names] + [f"r_hat.{c}" for c in self.robot.task_names]

    def initial_state(self, q0: Array | None = None, qd0: Array | None = None, ref0: Array | None = None) -> Array:
        """e_hat(0) = e(0) (the first measurement), r_hat(0) = 0."""
        z = np.zeros(self.n_z)
        if q0 is not None and ref0 is not None:
            z[: self.robot.n] = ref0[0] - self.robot.fk(np.asarray(q0, float))
        return z

    def reference_compute(self, t: float, q: Array, qd: Array, ref: Array, z: Array) -> LawOutput:
        n, g = self.robot.n, self.gains
        e_hat, r_hat = z[:n], z[n:]
        e = ref[0] - self.robot.fk(q)  # (6.5), from the measured position only
        _, D, _ = sdu(self.robot.jacobian(q) @ np.linalg.inv(self.robot.mass(q)))  # (6.3)
        d = np.diag(D)
        tau = d * np.clip(g["K"] * r_hat, -g["tau_sat"], g["tau_sat"])  # (6.7), tau_ff = 0
        eps = g["epsilon"]
        de = e - e_hat
        zdot = np.concatenate([
            r_hat - 2.0 * e_hat + g["alpha1"] / eps * de,  # (6.9)
            g["alpha2"] / eps**2 * de,  # (6.8)
        ])
        return LawOutput(tau, zdot, {"e": e, "e_hat": e_hat.copy(), "r_hat": r_hat.copy(), "D": d})
