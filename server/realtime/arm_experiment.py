"""A single-arm experiment: a law of Chapters 3-6 (or joint PD) tracking its scenario's
trajectory on a device (the simulated arm or the Omni), or the operator's target once one is
set (``operator_target``: the browser's handle, ``POST /api/experiments/{id}/operator``).

The common case, a simulated arm under a compiled law (Chapters 3-6, joint PD), runs as one compiled tick
(:func:`server.realtime._fast_tick.arm_tick`, tested equal to :meth:`ArmExperiment.tick` running the
law's NumPy reference).
"""

from __future__ import annotations

from typing import Any

import numpy as np

from scenarios import ArmSetup

from . import messages as msg
from .devices import Device, SimDevice, open_device
from .experiment_base import Array, ExperimentBase, diag_sizes
from .safety import Safety
from .spec import ExperimentSpec, WorkerConfig

#: The operator's target is reached in this long at least [s], longer for a far one (see
#: :meth:`ArmExperiment.operator_target`), along a smooth move from the reference as it was.
TARGET_MOVE_S = 0.5
#: The speeds a move to a target stays under on average: its position coordinates [m/s] and a
#: pose task's rotation vector [rad/s] (a degree-7 move from rest peaks at 2.19x its average).
TARGET_SPEED = 0.25
TARGET_TURN_RATE = 0.5
#: A pose task's rotation vector phi = log(R_0^T R) stays within this of the home orientation
#: [rad] (robots.urdf: its Jacobian grows without bound as |phi| -> pi).
TARGET_PHI_MAX = 2.5


class ArmExperiment(ExperimentBase):
    """A single-arm law (Chapters 3-6, or joint PD) tracking its scenario's trajectory, or the
    operator's target once one is set."""

    kind = "arm"
    fast_kernel = "arm_tick"
    nonfinite_what = "torque or state"

    def __init__(self, spec: ExperimentSpec, built: ArmSetup, config: WorkerConfig | None = None):
        super().__init__(spec, config)
        self.setup = built
        # the arm simulated (the scenario's plant) on the sim device; the law keeps its model
        self.robot = built.plant if spec.device == "sim" else built.robot
        self.law, self.traj = built.law, built.trajectory
        sc = built.scenario  # a simulated arm integrates like the scenario (method, step, stops)
        self.device = open_device(spec.device, self.robot, built.q0, self.config.libhd, max_step=sc.dt, method=sc.method,
                                  stops=built.options.stops)
        self.safety = self._safety(self.robot, self.device, built.options.tau_max)
        q, qd = self.device.read(0.0)
        self.z = np.asarray(self.law.initial_state(q, qd, self.traj(0.0)), float)
        self.zdot = np.zeros_like(self.z)  # the last tick's dz/dt, applied at the next tick (forward Euler)
        out = self.law.compute(0.0, q, qd, self.traj(0.0), self.z)  # warm-up (compiles or loads)
        self.diag_cols = diag_sizes(out.diag)
        n, m = self.robot.n, self.robot.m
        self.columns += [("q", n), ("qd", n), ("tau", n), ("tau_cmd", n), ("x", m), ("xd", m), ("z", self.law.n_z)]
        self.columns += [(f"diag.{k}", w) for k, w in self.diag_cols]
        self.rec = np.zeros(self.width)
        self._init_fast()
        self._fast = self._fast_args()

    def devices(self) -> list[Device]:
        return [self.device]

    # -- the compiled tick (server.realtime._fast_tick.arm_tick) --------------------------------------
    def _fast_args(self) -> dict[str, Any] | None:
        """The compiled tick's fixed parts, or None where this experiment needs the Python tick
        (the Omni, a law without a compiled kernel (a URDF robot, the zero law), a wrapped law,
        a trajectory without a compiled form)."""
        from controllers.kernel import KernelLaw
        from controllers.trajectories import Trajectory

        law, r = self.law, self.robot
        ok = (isinstance(self.device, SimDevice) and isinstance(law, KernelLaw) and law.kernel_ready
              and isinstance(self.traj, Trajectory) and r.model_id >= 0)
        if not ok:
            return None
        names = ["q", "qd", "tau", "tau_cmd", "x", "xd", "z"]
        off = np.append(self.layout.offsets(*names), self.layout.slice("z").stop)
        return {"off": off, "info": np.full(1, -1, dtype=np.int64)}

    @property
    def fast_ids(self) -> tuple[int, int]:
        return self.law.law_id, self.robot.model_id

    def _fast_argv(self) -> tuple[Any, ...]:
        """:func:`server.realtime._fast_tick.arm_tick`'s structures after ``sc``, each from its owner."""
        f, d = self._fast, self.device
        assert f is not None and isinstance(d, SimDevice)
        self.z = np.ascontiguousarray(self.z, float).copy()
        self.zdot = np.ascontiguousarray(self.zdot, float).copy()
        return (d.kernel_state(), self.law.kernel_params(), self.traj.kernel_params(), (self.z, self.zdot),
                self.safety.kernel_state(), (self.rec, f["off"], f["info"]))

    def fast_parts(self) -> tuple[list[Any], list[Safety]]:
        return [self.device], [self.safety]

    def set_gains(self, values: dict[str, Any]) -> None:
        super().set_gains(values)
        self._argv = None

    def operator_target(self, target: Array) -> None:
        """From the next tick on, the reference moves from where it is (x_d and its first three
        derivatives at the last tick's law time) to ``target`` and stays there
        (:func:`controllers.trajectories.move_to`). ``target`` holds the reference's
        coordinates: the task's (m,) (a position [m]; a pose task's rotation vector relative to
        the home orientation [rad] in its last three), or joint PD's joint angles (n,) [rad],
        within the joint limits. The move takes ``TARGET_MOVE_S``, or longer where its average
        speed would pass ``TARGET_SPEED`` or ``TARGET_TURN_RATE`` (joint PD: its joints at most
        ``TARGET_TURN_RATE``). A new target mid-move starts from the move as it is."""
        from controllers.trajectories import move_to

        joints = getattr(self.law, "ref_space", "task") == "joint"  # joint PD follows the n joints
        m = self.robot.n if joints else self.robot.m
        pose = not joints and bool(getattr(self.robot, "pose", False))
        what = ("joint angles [rad]" if joints else "position [m] and rotation vector [rad]" if pose
                else "task coordinates [m]")
        if target.shape != (m,) or not np.all(np.isfinite(target)):
            raise msg.CommandError(f"target must be {m} finite numbers ({what}), got {target.tolist()}")
        if joints:
            lim = self.robot.limits
            for i, (v, lo, hi) in enumerate(zip(target, lim.q_min, lim.q_max, strict=True)):
                if not lo <= v <= hi:
                    raise msg.CommandError(f"target.{i} = {float(v)!r} rad is outside joint {i}'s limits [{lo:.4g}, {hi:.4g}] rad")
        start = np.asarray(self.traj(self.t_law), float)
        lin = slice(0, 3) if pose else slice(0, m)
        speed = TARGET_TURN_RATE if joints else TARGET_SPEED  # joint PD's path is in [rad]
        T = max(TARGET_MOVE_S, float(np.linalg.norm(target[lin] - start[0, lin])) / speed)
        if pose:
            phi = float(np.linalg.norm(target[3:6]))
            if phi > TARGET_PHI_MAX:
                raise msg.CommandError(f"target rotation vector {target[3:6].tolist()} is {phi:.3f} rad from the home "
                                       f"orientation; at most {TARGET_PHI_MAX} rad is allowed")
            T = max(T, float(np.linalg.norm(target[3:6] - start[0, 3:6])) / TARGET_TURN_RATE)
        self.traj = move_to(start, self.t_law, target, T)
        self._argv = None

    def tick(self, k: int, t: float, dt: float, timing: tuple[float, float, int, int]) -> Array:
        """See :meth:`ExperimentBase.tick`. The law's state advances by forward Euler over law
        time: z(t_k) = z(t_{k-1}) + (t_k - t_{k-1}) zdot(t_{k-1}), applied before the law is
        evaluated at t_k (as the offline sampled simulator does; paused time does not count)."""
        d = self.device
        dtl = self.advance_law_time(dt)
        if self.fast_ready(t):
            return self._fast_tick(k, t, dt, timing)
        self._argv = None  # the Python tick may replace the arrays the compiled tick holds
        self.z = self.z + dtl * self.zdot
        self.zdot = np.zeros_like(self.z)
        q, qd = d.read(t)
        tl = self.t_law
        ref = self.traj(tl)
        tau_cmd = np.zeros(self.robot.n)
        diag: dict[str, Any] = {}
        if not self.paused:
            try:
                out = self.law.compute(tl, q, qd, ref, self.z)
                tau_cmd = np.asarray(out.tau, float)
                diag = dict(out.diag)
                if not (np.all(np.isfinite(tau_cmd)) and np.all(np.isfinite(out.zdot))):
                    self.fault("law_nonfinite", f"t = {tl:.4f} s: the law returned a non-finite torque or state")
                elif not self.faults:
                    self.zdot = np.asarray(out.zdot, float)
            except Exception as exc:
                self.fault("law_exception", f"t = {tl:.4f} s: {type(exc).__name__}: {exc}")
        for f in d.faults():
            self.fault(f"device:{f}", f"device fault {f}")
        if self.faults or self.paused:
            tau = self.safety.zero()
        else:
            tau = self.safety.apply(tau_cmd, q, dt, self.rate_dt(dt))
        d.write(tau)
        return self._record(k, t, timing, q, qd, tau, tau_cmd, ref, diag)

    def _record(self, k, t, timing, q, qd, tau, tau_cmd, ref, diag) -> Array:
        r, L = self.rec, self.layout
        self.write_header(k, t, timing, self.paused, hold=False)
        for name, v in (("q", q), ("qd", qd), ("tau", tau), ("tau_cmd", tau_cmd), ("x", self.robot.fk(q)),
                        ("xd", ref[0]), ("z", self.z)):
            sl = L.slice(name)
            r[sl] = np.asarray(v, float)[: sl.stop - sl.start]
        for key, w in self.diag_cols:
            v = diag.get(key)
            r[L.slice(f"diag.{key}")] = np.atleast_1d(np.asarray(v, float)).ravel()[:w] if v is not None else np.nan
        return r


