"""Joint-space PD with optional gravity compensation: the law used to test the loop.

.. math:: \\tau = G(\\theta) + K_p (\\theta_d - \\theta) + K_d (\\dot\\theta_d - \\dot\\theta)

(G only with ``gravity_compensation``). Not a thesis law; the thesis laws follow in
``controllers/`` one per file. Reference: joint space, ``ref = [theta_d, thetadot_d]``, shape (2, n).
With K_p = K_d = 0 and gravity compensation it is the pure gravity-compensation law.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import TYPE_CHECKING, Any

import numpy as np
import pydantic

from .base import OPTIONS_CONFIG, Array, GainSpec, Law, LawOutput
from .kernel import KernelLaw

if TYPE_CHECKING:
    from robots import Robot


class JointPDOptions(pydantic.BaseModel):
    """Options of :class:`JointPD`."""

    model_config = OPTIONS_CONFIG
    gravity_compensation: bool = pydantic.Field(True, description="add G(theta)")


class JointPD(KernelLaw):
    """Joint PD: the compiled kernel ``controllers.law_kernels.pd_eval`` on closed-form robots, and
    :meth:`reference_compute` in NumPy (which runs on URDF robots)."""

    name = "joint-pd"
    conditions = (
        ('PD', 'K_p, K_d positive; the sampled loop needs lambda_max(M^-1 K_d) T < 2'),
    )
    summary = "joint-space PD with gravity compensation (not a thesis law: the loop's test law)"
    Options = JointPDOptions
    ref_space = "joint"
    ref_order = 1
    kernel = "PD"
    gain_specs = (
        GainSpec("Kp", "N m/rad", 0.0, 1000.0, 1.0, "n", "proportional gain, diagonal of K_p"),
        GainSpec("Kd", "N m s/rad", 0.0, 100.0, 0.05, "n", "derivative gain, diagonal of K_d"),
    )

    def __init__(self, robot: Robot, gains: Mapping[str, Any] | None = None, gravity_compensation: bool = True):
        super().__init__(robot, gains)
        self.gravity_compensation = bool(gravity_compensation)
        self._init_kernel()

    def _pack(self) -> None:
        self.G = np.concatenate([np.ravel(self.gains["Kp"]), np.ravel(self.gains["Kd"])])
        self.cfg = np.array([int(self.gravity_compensation)], dtype=np.int64)

    def diag_layout(self) -> list[tuple[str, int]]:
        return [("e_joint", self.robot.n)]

    def reference_compute(self, t: float, q: Array, qd: Array, ref: Array, z: Array) -> LawOutput:
        e = ref[0] - q
        ed = ref[1] - qd
        tau = self.gains["Kp"] * e + self.gains["Kd"] * ed
        if self.gravity_compensation:
            tau = tau + self.robot.gravity(q)
        return LawOutput(tau=tau, zdot=np.zeros(0), diag={"e_joint": e})


class ZeroTorque(Law):
    """tau = 0: the unforced plant."""

    name = "zero"
    summary = "zero torque: the unforced plant"
    ref_space = "joint"
    ref_order = 0

    def compute(self, t: float, q: Array, qd: Array, ref: Array, z: Array) -> LawOutput:
        return LawOutput(tau=np.zeros(self.robot.n), zdot=np.zeros(0), diag={})
