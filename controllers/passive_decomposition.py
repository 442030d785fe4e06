"""Chapters 7-8: passive decomposition of a bilateral teleoperator.

Chapter 7 (similar arms, square Jacobians n1 = n2 = m) and Chapter 8 (a redundant slave,
n2 > m: J_2^+ in (8.4) for J_2^-1, the non-square S with S^+ = S^T (S S^T)^-1 (8.6) for S^-1,
and the null-space torque (8.19)-(8.20) on the slave). For a :class:`robots.pair.PairRobot`:

.. math::
    \\bar M_i = J_i^{-T} M_i J_i^{-1} \\;(7.3)-(7.4),\\quad
    \\bar\\phi = (\\bar M_2^{-1}\\bar M_1 + I)^{-1} \\;(7.2),\\quad
    S = \\begin{bmatrix}(I-\\bar\\phi)J_1 & \\bar\\phi J_2\\\\ J_1 & -J_2\\end{bmatrix} \\;(7.1)

    [\\dot x_L; \\dot x_E] = S [\\dot\\theta_1; \\dot\\theta_2] \\;(7.5),\\qquad
    \\bar M = S^{-T} \\mathrm{diag}(M_1, M_2) S^{-1} \\;(7.7)

    \\bar C = S^{-T}\\mathrm{diag}(C_1, C_2)S^{-1} - S^{-T}\\mathrm{diag}(M_1, M_2)S^{-1}\\dot S S^{-1} \\;(7.8),
    \\quad [\\tau_{f_L}; \\tau_{f_E}] = S^{-T}[\\tau_{f_1}; \\tau_{f_2}] \\;(7.9)

    \\tau_E = \\bar C_{EL}\\dot x_L - K_v \\dot x_E - K_p x_E - \\tau_{f_E} \\;(7.13),\\quad
    \\tau_L = \\bar C_{LE}\\dot x_E \\;(7.16),\\quad [\\tau_1; \\tau_2] = S^T[\\tau_L; \\tau_E] \\;(7.10)

with x_E = x_1 - x_2. Chapter 8 adds to the slave torque
``(I - J_2^+ J_2) tau_null`` with ``tau_null = -K_null grad g`` (8.19)-(8.20), g a sub-task
(default: joint equalisation (theta_2.2 - theta_2.3)^2 of Section 8.4).

Null-space projector: (8.19) uses the Moore-Penrose J_2^+, and that projector does *not* keep
the end-effector still: J_2 M_2^-1 (I - J_2^+ J_2) tau is as large as for a generic torque
(tests/test_teleop.py). ``projector="dynamic"`` uses the dynamically consistent
``I - J_2^T Jbar_2^T`` with ``Jbar_2 = M_2^-1 J_2^T (J_2 M_2^-1 J_2^T)^-1``, for which that
acceleration is zero to rounding; ``"thesis"`` (the default) reproduces (8.19). Caution: (8.20)
has no null-space damping. With the dynamically consistent projector nothing else damps the
slave's self-motion, and with K_null = 1.2 it runs away (tens of rad/s within seconds). With
the thesis projector the coupling into the task motion damps it. The gain ``D_null`` (not in
the thesis, default 0) adds a damping term, tau_null = -K_null grad g - D_null theta_2-dot,
inside the same projector; with the dynamically consistent projector it damps the self-motion
without moving the end-effector (tests/test_teleop.py).

S-dot is exact: it is assembled from the exact dJ_i/dt (complex step)
and dM_i/dt = C_i + C_i^T (Christoffel C, Property 4), with
d(A^-1)/dt = -A^-1 (dA/dt) A^-1 for every inverse.

Gravity: the teleoperator model (2.44) has none; with ``gravity_compensation`` (default) the
law adds G(theta) of each arm, which turns a plant with gravity (the Omni, (2.51)) into (2.44).

Master-to-slave mapping: ``mapping`` (any object with ``offset`` (k,), ``R`` (k, k) and
``scale``, e.g. :class:`sim.operator.TaskMapping`) expresses the master's task coordinates in
the slave's frame, x_1' = offset + scale R x_1, J_1' = scale R J_1, before the decomposition. It is
an exact change of the master's task coordinates, so (7.1)-(7.17) hold for x_1' unchanged;
x_E = x_1' - x_2. Without it (the thesis) x_1' = x_1.

Implementation: for closed-form arms (both with a model id) :meth:`compute` runs the compiled
kernel of ``controllers.teleop_kernel`` (a few microseconds); :meth:`reference_compute` is the same
law in plain NumPy (~0.3 ms), used for URDF arms and as the tests' reference.

Reference input: the measured external joint torques, ``ref[0] = [tau_f1; tau_f2]`` (2n,) [N m]
(human on the master, environment on the slave; (7.13) needs tau_fE). Where no sensor exists,
the force observer of Chapter 8 (:mod:`controllers.force_observer`, (8.22)-(8.24)) estimates it.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import TYPE_CHECKING, Any, Literal

import numpy as np
import pydantic

from .base import OPTIONS_CONFIG, Array, GainSchema, GainSpec, Law, LawError, LawOutput
from .lazy import lazy_import
from .subtasks import JointEqualisation, Subtask, evaluate, limits_array, pack

if TYPE_CHECKING:
    from robots.pair import PairRobot

    from . import teleop_kernel as _teleop
else:
    _teleop = lazy_import("controllers.teleop_kernel")  # the compiled kernel: loaded when the law is first built

_EMPTY = np.zeros(0)


class _LazyDiag(dict):
    """The diagnostics, unpacked from the kernel's vector on first access (the realtime loop
    reads one entry; unpacking all costs more than the law)."""

    def __init__(self, law: PassiveDecompositionLaw, dg: np.ndarray):
        super().__init__()
        self._law, self._dg, self._done = law, dg, False

    def _fill(self) -> None:
        if not self._done:
            self._done = True
            super().update(self._law._split_diag(self._dg))

    def __getitem__(self, key):  # type: ignore[no-untyped-def]
        self._fill()
        return super().__getitem__(key)

    def get(self, key, default=None):  # type: ignore[no-untyped-def, override]
        if key == "g" and not self._done:
            return float(self._dg[-1])
        self._fill()
        return super().get(key, default)

    def __iter__(self):  # type: ignore[no-untyped-def]
        self._fill()
        return super().__iter__()

    def keys(self):  # type: ignore[no-untyped-def, override]
        self._fill()
        return super().keys()

    def items(self):  # type: ignore[no-untyped-def, override]
        self._fill()
        return super().items()

    def __len__(self) -> int:
        self._fill()
        return super().__len__()

    def __contains__(self, key) -> bool:  # type: ignore[no-untyped-def, override]
        self._fill()
        return super().__contains__(key)


def _inv_dot(A_inv: np.ndarray, A_dot: np.ndarray) -> np.ndarray:
    """d(A^-1)/dt = -A^-1 A_dot A^-1."""
    return -A_inv @ A_dot @ A_inv


class PassiveDecompositionOptions(pydantic.BaseModel):
    """Options of :class:`PassiveDecompositionLaw` (the sub-task g and the task mapping come
    from the scenario: :meth:`Law.from_options` takes them as a sub-task and ``mapping=``)."""

    model_config = OPTIONS_CONFIG
    projector: Literal["thesis", "dynamic"] = pydantic.Field(
        "thesis", description="null-space projector of (8.19): the thesis's I - J2+ J2, or dynamically consistent")
    gravity_compensation: bool = pydantic.Field(True, description="add each arm's G(theta) ((2.44) has none)")


#: the sub-tasks that are costs g with a minimum, which (8.20) can descend
G_COSTS = ("joint_equalisation", "joint_limits")


class PassiveDecompositionLaw(Law):
    name = "ch7-passive-decomposition"
    conditions = (
        ('(7.13)', 'K_v, K_p positive definite: the shape system is passive and x_E goes to zero'),
        ('Colgate', 'a virtual wall of stiffness K renders passively at period T only with damping b > K T / 2'),
        ('sampled loop', 'lambda_max(Mbar_E^-1 K_v) T < 2 (a zero-order hold)'),
    )
    summary = "Chapters 7-8: passive-decomposition bilateral teleoperation, similar arms or a redundant slave"
    Options = PassiveDecompositionOptions
    subtask_count = (0, 1)
    ref_space = "forces"
    ref_order = 0
    gain_specs = (
        GainSpec("Kv", "N s/m", 0.0, 1000.0, 10.0, "m", "shape damping, diagonal of K_v", "(7.13)"),
        GainSpec("Kp", "N/m", 0.0, 10000.0, 20.0, "m", "shape stiffness, diagonal of K_p", "(7.13)"),
        GainSpec("K_null", "N m", 0.0, 100.0, 1.2, 1, "null-space gain K_null (times I)", "(8.20)"),
        GainSpec("D_null", "N m s/rad", 0.0, 100.0, 0.0, 1,
                 "null-space damping D_null (not in the thesis; 0 reproduces (8.20))", "(8.20)"),
    )

    def __init__(
        self,
        robot: PairRobot,
        gains: Mapping[str, Any] | None = None,
        gravity_compensation: bool = True,
        subtask: Subtask | None = None,
        projector: str = "thesis",
        mapping: Any = None,
    ):
        from robots.pair import PairRobot

        if not isinstance(robot, PairRobot):
            raise TypeError(f"{self.name} needs a robots.pair.PairRobot, got {type(robot).__name__}")
        if robot.n1 != robot.master.m or robot.n2 < robot.master.m:
            raise LawError(
                f"{self.name} needs a non-redundant master (n1 = m) and a slave with n2 >= m; got "
                f"n1 = {robot.n1}, n2 = {robot.n2}, m = {robot.master.m}"
            )
        if projector not in ("thesis", "dynamic"):
            raise LawError(f"projector must be 'thesis' (8.19) or 'dynamic', got {projector!r}")
        self.k = robot.n1
        self.redundant = robot.n2 > robot.master.m
        self.projector = projector
        if self.redundant and subtask is None:
            subtask = JointEqualisation(1, 2) if robot.n2 >= 3 else None
        if subtask is not None and subtask.key not in G_COSTS:
            # (8.20) descends grad g: g must be a cost with a minimum, not a residual whose
            # gradient never vanishes (a constant one for joint_target drove a Panda's joint 3 to
            # -1.14 rad in 4 s) nor a measure to raise (manipulability would be lowered)
            raise LawError(f"subtask = {subtask.key!r}: the Chapter 8 null-space control (8.20), tau_null = -K_null "
                           f"grad g, lowers g; allowed: {', '.join(G_COSTS)} (squared costs with a minimum). The "
                           "residual sub-tasks (joint_target, laser_tracer) and manipulability are for the Chapter 3-4 "
                           "laws, which drive y_s to 0")
        self.subtask = subtask
        self.gravity_compensation = bool(gravity_compensation)
        self.robot = robot
        # gain sizes "m" are the task size of one arm (the master's), not the pair's 2m
        self.schema = GainSchema(self.name, self.gain_specs, robot.master)
        self.set_mapping(mapping)
        self.compiled = robot.master.model_id >= 0 and robot.slave.model_id >= 0
        if self.compiled:
            sub = [self.subtask] if (self.redundant and self.subtask is not None) else []
            self._sub = pack(sub, robot.slave)
            self._lim2 = limits_array(robot.slave)
            self._cfg = np.array([float(projector == "dynamic"), float(self.gravity_compensation), float(bool(sub))])
        self.gains = self.schema.validate(gains)

    @property
    def gains(self) -> dict[str, Any]:
        return self._gains

    @gains.setter
    def gains(self, value: dict[str, Any]) -> None:
        self._gains = value
        k = self.k
        self._G = np.concatenate([np.broadcast_to(value["Kv"], (k,)), np.broadcast_to(value["Kp"], (k,)),
                                  [float(np.asarray(value["K_null"]).reshape(-1)[0]),
                                   float(np.asarray(value["D_null"]).reshape(-1)[0])]]).astype(float)

    def set_mapping(self, mapping: Any) -> None:
        """Set the master-to-slave task mapping (None: the identity of the thesis)."""
        k = self.k
        if mapping is None:
            self._Amap, self._xoff = np.eye(k), np.zeros(k)
        else:
            A = float(mapping.scale) * np.asarray(mapping.R, float)
            off = np.asarray(mapping.offset, float)
            if A.shape != (k, k) or off.shape != (k,):
                raise LawError(f"mapping must be for {k} task coordinates, got R {A.shape}, offset {off.shape}")
            self._Amap, self._xoff = np.ascontiguousarray(A), np.ascontiguousarray(off)
        self.mapping = mapping

    @property
    def ref_dim(self) -> int:
        return self.robot.n

    def decomposition(self, q: Array, qd: Array) -> dict[str, Array]:
        """S, S-dot, M-bar, C-bar and the task velocities at (q, qd)."""
        pair: PairRobot = self.robot  # type: ignore[assignment]
        k = self.k
        (q1, q2), (d1, d2) = pair.split(q), pair.split(qd)
        arms = ((pair.master, q1, d1), (pair.slave, q2, d2))
        J, Jd, M, C = [], [], [], []
        for i, (arm, qq, dd) in enumerate(arms):
            A = self._Amap if i == 0 else np.eye(k)  # the master in the slave's task frame
            J.append(A @ arm.jacobian(qq))
            Jd.append(A @ arm.jacobian_dot(qq, dd))
            M.append(arm.mass(qq))
            C.append(arm.coriolis(qq, dd))
        # J_1^-1 (7.3)/(8.3); J_2^-1 or J_2^+ (7.4)/(8.4). d(J^+)/dt = -J^+ Jd J^+ + (I - J^+J) Jd^T (J J^T)^-1,
        # which reduces to d(J^-1)/dt for a square J.
        Ji, Jid = [], []
        for i in range(2):
            A_inv = np.linalg.inv(J[i] @ J[i].T)
            Jp = J[i].T @ A_inv
            Ji.append(Jp)
            Jid.append(-Jp @ Jd[i] @ Jp + (np.eye(J[i].shape[1]) - Jp @ J[i]) @ Jd[i].T @ A_inv)
        Mb = [Ji[i].T @ M[i] @ Ji[i] for i in range(2)]  # (7.3), (7.4)
        Mbd = [Jid[i].T @ M[i] @ Ji[i] + Ji[i].T @ (C[i] + C[i].T) @ Ji[i] + Ji[i].T @ M[i] @ Jid[i] for i in range(2)]
        M2i = np.linalg.inv(Mb[1])
        A = M2i @ Mb[0] + np.eye(k)
        Ad = _inv_dot(M2i, Mbd[1]) @ Mb[0] + M2i @ Mbd[0]
        phi = np.linalg.inv(A)  # (7.2)
        phid = _inv_dot(phi, Ad)
        Ik = np.eye(k)
        S = np.block([[(Ik - phi) @ J[0], phi @ J[1]], [J[0], -J[1]]])  # (7.1)
        Sd = np.block([[-phid @ J[0] + (Ik - phi) @ Jd[0], phid @ J[1] + phi @ Jd[1]], [Jd[0], -Jd[1]]])
        Si = S.T @ np.linalg.inv(S @ S.T)  # S^-1 (square, Ch7) or S^+ (8.6)
        Mfull = pair.mass(q)
        Mbar = Si.T @ Mfull @ Si  # (7.7)
        Cbar = Si.T @ pair.coriolis(q, qd) @ Si - Mbar @ Sd @ Si  # (7.8)
        xdot = S @ qd  # (7.5)
        return {"S": S, "S_dot": Sd, "S_inv": Si, "M_bar": Mbar, "C_bar": Cbar, "xdot_L": xdot[:k], "xdot_E": xdot[k:],
                "J2": J[1], "J2_pinv": Ji[1], "M2": M[1]}

    @classmethod
    def _from_options(cls, robot: Any, gains: Mapping[str, Any] | None, opts: pydantic.BaseModel,
                      subtasks: tuple[Any, ...], context: dict[str, Any]) -> Law:
        return cls(robot, gains, subtask=subtasks[0] if subtasks else None, mapping=context.get("mapping"),
                   **opts.model_dump())

    def zoh_number(self, q: Array, rate: float, gains: Mapping[str, Any] | None = None) -> float:
        """lambda_max(Mbar_E^-1 K_v) T at q [-]: the shape damper's step in a zero-order-hold
        loop at ``rate`` [Hz] (K_v from ``gains`` where given). Beyond 2 a held damper alone is
        unstable; with the stiffness and the coupling terms, runs here diverged from about 1.7
        (Section 8.4's gains at 100 Hz), so warnings start at 1.5."""
        k = self.k
        d = self.decomposition(np.asarray(q, float), np.zeros(self.robot.n))
        ME = d["M_bar"][k:, k:]
        Kv = np.diag(np.broadcast_to(np.asarray((gains or {}).get("Kv", self.gains["Kv"]), float), (k,)))
        return float(np.max(np.linalg.eigvals(np.linalg.solve(ME, Kv)).real)) / float(rate)

    def null_space_projector(self, d: dict[str, Array]) -> Array:
        """(I - J_2^+ J_2) of (8.19), or the dynamically consistent I - J_2^T Jbar_2^T."""
        J2, n2 = d["J2"], self.robot.n2  # type: ignore[attr-defined]
        if self.projector == "thesis":
            return np.eye(n2) - d["J2_pinv"] @ J2
        M2i = np.linalg.inv(d["M2"])
        Jbar = M2i @ J2.T @ np.linalg.inv(J2 @ M2i @ J2.T)
        return np.eye(n2) - J2.T @ Jbar.T

    def task_error(self, q: Array, arms: PairRobot | None = None) -> Array:
        """x_E = x_1' - x_2 (7.15) [m], shape (k,), with the master mapped into the slave's frame;
        ``arms``: whose forward kinematics (default the law's pair; a simulator passes its plant,
        the true arms)."""
        pair: PairRobot = self.robot if arms is None else arms  # type: ignore[assignment]
        x = pair.fk(q)
        return self._xoff + self._Amap @ x[: self.k] - x[self.k :]

    def kernel_params(self) -> tuple[Array, ...]:
        """(mapping A, offset, packed gains, configuration, the slave's sub-task rows, its joint
        limits): what ``controllers.teleop_kernel.pd_eval`` takes besides the arms and the state."""
        return self._Amap, self._xoff, self._G, self._cfg, self._sub, self._lim2

    def compute(self, t: float, q: Array, qd: Array, ref: Array, z: Array) -> LawOutput:
        if not self.compiled:
            return self.reference_compute(t, q, qd, ref, z)
        pair: PairRobot = self.robot  # type: ignore[assignment]
        r = np.asarray(ref, float)
        from .generated import units as _units

        tau, dg = _units.PD_EVAL[pair.master.model_id, pair.slave.model_id](
            pair.master.P, pair.slave.P,
            np.ascontiguousarray(q, float), np.ascontiguousarray(qd, float),
            np.ascontiguousarray(r if r.ndim == 1 else r.reshape(-1, self.robot.n)[0]),
            self._Amap, self._xoff, self._G, self._cfg, self._sub, self._lim2,
        )
        return LawOutput(tau, _EMPTY, _LazyDiag(self, dg))

    def _split_diag(self, dg: Array) -> dict[str, Any]:
        sizes = {"k": self.k, "n2": self.robot.n2, 1: 1}  # type: ignore[attr-defined]
        out: dict[str, Any] = {}
        i = 0
        for name, key in _teleop.DIAG_LAYOUT:
            w = sizes[key]
            out[name] = dg[i] if key == 1 else dg[i : i + w]
            i += w
        return out

    def reference_compute(self, t: float, q: Array, qd: Array, ref: Array, z: Array) -> LawOutput:
        """The law in plain NumPy (the compiled kernel's reference)."""
        pair: PairRobot = self.robot  # type: ignore[assignment]
        k, g = self.k, self.gains
        d = self.decomposition(q, qd)
        xE = self.task_error(q)  # (7.15): x_E = x_1 - x_2
        tau_f = np.asarray(ref[0], float)
        tfLE = d["S_inv"].T @ tau_f  # (7.9)
        Cb = d["C_bar"]
        tauE = Cb[k:, :k] @ d["xdot_L"] - g["Kv"] * d["xdot_E"] - g["Kp"] * xE - tfLE[k:]  # (7.13)
        tauL = Cb[:k, k:] @ d["xdot_E"]  # (7.16)
        tau = d["S"].T @ np.concatenate([tauL, tauE])  # (7.10) inverted: [tau1; tau2] = S^T [tau_L; tau_E]
        tau_null = np.zeros(pair.n2)
        gval = 0.0
        if self.redundant and self.subtask is not None:
            y, grad = evaluate([self.subtask], pair.slave, pair.split(q)[1])
            gval = float(y[0])
            qd2 = pair.split(qd)[1]
            # (8.19)-(8.20), plus the optional damping -D_null qd_2 (not in the thesis)
            tau_null = self.null_space_projector(d) @ (-g["K_null"] * grad[0] - g["D_null"] * qd2)
            tau = tau + np.concatenate([np.zeros(pair.n1), tau_null])
        if self.gravity_compensation:
            tau = tau + pair.gravity(q)  # (2.44) has no gravity; this makes the Omni plant (2.44)
        off = np.abs(d["M_bar"][:k, k:]).max() / np.abs(d["M_bar"]).max()
        return LawOutput(tau, np.zeros(0), {
            "xE": xE, "xdot_E": d["xdot_E"], "xdot_L": d["xdot_L"], "Mbar_offdiag": off,
            "tau_fL": tfLE[:k], "tau_null": tau_null, "g": gval,
        })
