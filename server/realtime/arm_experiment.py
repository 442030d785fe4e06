"""A single-arm experiment: a law of Chapters 3-6 (or joint PD) tracking its scenario's
trajectory on a device (the simulated arm or the Omni).

The common case, a simulated arm under a compiled law (Chapters 3-6, joint PD), runs as one compiled tick
(:func:`server.realtime._fast_tick.arm_tick`, tested equal to :meth:`ArmExperiment.tick` running the
law's NumPy reference).
"""

from __future__ import annotations

from typing import Any

import numpy as np

from scenarios import ArmSetup

from .devices import Device, SimDevice, open_device
from .experiment_base import Array, ExperimentBase, diag_sizes
from .safety import Safety
from .spec import ExperimentSpec, WorkerConfig


class ArmExperiment(ExperimentBase):
    """A single-arm law (Chapters 3-6, or joint PD) tracking its scenario's trajectory."""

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


