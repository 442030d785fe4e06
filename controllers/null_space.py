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
step, see controllers._laws). Singularity condition (3.16): where ||J_s (I - J+J)|| <= eps the
law sets h = 0 for that evaluation and reports ``singular = 1`` (no division by zero).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

from robots import Robot

from . import _laws as L
from .base import Array, GainSpec, Law, LawOutput
from .subtasks import Subtask, limits_array, pack


class CompiledTaskLaw(Law):
    """A task-space law whose computation is a compiled kernel of controllers._laws."""

    law_id: int = 0
    G: np.ndarray  # packed gains for the kernel (set by _pack)
    cfg: np.ndarray  # packed integer configuration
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
        if robot.model_id < 0:
            raise ValueError(
                f"{self.name} runs as a compiled kernel and needs a closed-form robot "
                f"(omni, omni_2d, planar_rrr, planar_nlink), not {robot.name!r}"
            )
        super().__init__(robot, gains)
        self.subtasks = tuple(subtasks)
        self.S = pack(self.subtasks, robot)
        self.lim = limits_array(robot)
        self._pack()
        self.phi_hat0 = np.array(robot.phi if phi_hat0 is None else phi_hat0, float)
        if self.phi_hat0.shape != (robot.p,) or not np.all(np.isfinite(self.phi_hat0)):
            raise ValueError(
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

    def _pack(self) -> None:
        raise NotImplementedError

    def with_gains(self, updates: Mapping[str, Any]) -> Law:
        new = super().with_gains(updates)
        assert isinstance(new, CompiledTaskLaw)
        new._pack()
        return new

    def compute(self, t: float, q: Array, qd: Array, ref: Array, z: Array) -> LawOutput:
        tau, zdot, diag = L.law_eval(
            self.law_id, self.robot.model_id, self.robot.P, float(t),
            np.ascontiguousarray(q, float), np.ascontiguousarray(qd, float),
            np.ascontiguousarray(ref[:3], float), np.ascontiguousarray(z, float),
            self.G, self.cfg, self.S, self.lim,
        )
        return LawOutput(tau, zdot, self.split_diag(diag))

    def split_diag(self, diag: Array) -> dict[str, Any]:
        """Named diagnostics from the kernel's flat array (also used on recorded arrays)."""
        out: dict[str, Any] = {}
        i = 0
        for name, size in self.diag_layout():
            out[name] = diag[..., i : i + size] if size > 1 else diag[..., i]
            i += size
        return out

    def diag_layout(self) -> list[tuple[str, int]]:
        raise NotImplementedError

    @property
    def n_diag(self) -> int:
        return sum(s for _, s in self.diag_layout())


class NullSpaceLaw(CompiledTaskLaw):
    """Chapter 3 laws, exact-model (3.9) or adaptive (3.27)-(3.28); see module docstring."""

    name = "ch3-null-space"
    law_id = L.CH3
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
            raise ValueError(f"null_space must be '3.15', '3.17' or 'none', got {null_space!r}")
        if torque not in ("3.9", "3.10"):
            raise ValueError(f"torque must be '3.9' or '3.10', got {torque!r}")
        if null_space != "none" and len(subtasks) != 1:
            raise ValueError(f"Chapter 3 null-space control takes exactly one sub-task, got {len(subtasks)}")
        self.adaptive, self.null_space, self.torque = bool(adaptive), null_space, torque
        super().__init__(robot, gains, subtasks, phi_hat0)

    def _pack(self) -> None:
        g = self.gains
        self.G = np.concatenate([g["alpha"], g["Kr"], [g["ks"]], g["Gamma"], [g["eps"]], self.robot.phi])
        mode = {"none": 0, "3.15": 1, "3.17": 2}[self.null_space]
        self.cfg = np.array([int(self.adaptive), mode, int(self.torque == "3.9"), self.robot.p], dtype=np.int64)

    def diag_layout(self) -> list[tuple[str, int]]:
        return [("e", self.robot.m), ("ys", 1), ("r", self.robot.n), ("js_null_sq", 1), ("singular", 1)]
