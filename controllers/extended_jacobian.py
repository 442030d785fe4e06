"""Chapter 4: pseudo-inverse-free (extended-Jacobian) adaptive control with n - m sub-tasks.

x̄ = [f(theta); y_s(theta)] (4.4), J̄ = [J; J_s] (4.6), e = x̄_d - x̄ (4.8) with the sub-task
targets inside y_s, r = J̄^-1 (x̄̇_d + alpha e) - thetadot (4.10),
tau = Y phi_hat + K_r r + J̄^T e (4.14), phi_hat_dot = Gamma Y^T r (4.15). Y is the regressor
of (4.13) with the exact d/dt J̄^-1(...) (complex step, controllers._laws). A singular J̄ (smallest
elimination pivot <= eps) is reported as ``singular = 1`` and the law falls back to r_a = 0
(damping, tau = Y phi_hat - K_r thetadot + J̄^T e) for that evaluation: no division by zero.
``adaptive=False`` uses the law robot's phi (exact model).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

from robots import Robot

from . import _laws as L
from .base import GainSpec
from .null_space import CompiledTaskLaw
from .subtasks import Subtask


class ExtendedJacobianLaw(CompiledTaskLaw):
    name = "ch4-extended-jacobian"
    law_id = L.CH4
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
            raise ValueError(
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
