"""A teleoperation experiment (Chapters 7-8): master device (sim or Omni), simulated slave,
the scenario's operator (or the browser's handle, through ``operator_target``), walls,
observer and channel.

Heartbeat (with ``heartbeat_timeout``): when the operator's heartbeat is older than the
timeout, the slave holds the position it had at that moment with a joint PD plus gravity
compensation (a real position hold, not the last torque), and the master gets zero torque at
once, not ramped down. A new heartbeat resumes teleoperation (bumpless through the rate
limit).

The common case, two simulated arms over an ideal channel, runs as one compiled tick
(:func:`server.realtime._fast_tick.teleop_tick`, tested equal to :meth:`TeleopExperiment.tick`
running the law's NumPy reference).
"""

from __future__ import annotations

from typing import Any

import numpy as np

from robots.pair import PairRobot
from scenarios import TeleopSetup
from sim import plant_kernels as _plant
from sim.environment import Environment, wall_from
from sim.teleop import measure

from . import messages as msg
from .devices import Device, SimDevice, open_device, open_omni_pair
from .experiment_base import Array, ExperimentBase
from .safety import Safety
from .spec import ExperimentSpec, WorkerConfig, device_names


class TeleopExperiment(ExperimentBase):
    """Chapters 7-8 in real time: master device (sim or omni), simulated slave, the scenario's
    operator (or the browser's handle, through ``operator_target``), walls, observer, channel."""

    kind = "teleop"
    fast_kernel = "teleop_tick"

    def __init__(self, spec: ExperimentSpec, built: TeleopSetup, config: WorkerConfig | None = None):
        from sim.teleop import Sites

        super().__init__(spec, config)
        self.setup = st = built.teleop
        self.pair, self.law = st.pair, st.law
        p = self.pair
        # the true arms: the scenario's plant where simulated (a real master is what it is, and
        # the law's model stands for it). The law, the observer, the safety and the slave's
        # position hold keep the law's models (p).
        names = device_names(spec.device)  # None: simulated; one name: a real master; two: master and slave real
        two = names is not None and len(names) == 2
        self.arms = (st.arms if names is None else PairRobot(p.master, p.slave) if two
                     else PairRobot(p.master, st.arms.slave))
        q0 = built.q0
        self.env = st.environment
        W1 = []
        if st.fixtures is not None:
            W1 += list(st.fixtures.pack())
        if st.coupling is not None:
            W1.append(st.coupling.row())
        self.W1 = np.array(W1, float).reshape(len(W1), _plant.ELEM_COLS)
        W2 = self.env.pack() if self.env is not None else np.zeros((0, _plant.ELEM_COLS))
        sim: dict[str, Any] = {"max_step": st.dt, "method": st.method, "stops": st.stops}  # integrate like the scenario
        self.slave: Device
        if names is None:
            self.master: Device = SimDevice(self.arms.master, q0[: p.n1], elements=self.W1, **sim)
        elif two:  # Chapter 7's two Omnis, on one libHD scheduler
            assert names is not None
            self.master, self.slave = open_omni_pair(names, p.master, p.slave, self.config.libhd)
        else:
            self.master = open_device(spec.device, p.master, q0[: p.n1], self.config.libhd)
        if not two:
            self.slave = SimDevice(self.arms.slave, q0[p.n1 :], elements=W2, **sim)
        # the modelled world acts in the simulated arms' own plant steps
        if isinstance(self.master, SimDevice):
            self.master.external = st.operator
            if st.coupling is not None:
                self.master.coupling_target = self._coupling_target
        if isinstance(self.slave, SimDevice):  # a real slave's environment is the real one
            self.slave.external = st.slave_forces
        self.safe = (self._safety(p.master, self.master), self._safety(p.slave, self.slave))
        self.sites = Sites(st, q0, np.zeros(p.n))
        self.obs = st.observer
        self.w = self.obs.initial_state(np.zeros(p.n1)) if self.obs is not None else np.zeros(0)
        self.wdot = np.zeros_like(self.w)  # the observer's last derivative, applied at the next tick
        self.target_override: Array | None = None
        self._init_fast()
        Ms = p.slave.mass(q0[p.n1 :])
        lam = float(np.linalg.eigvalsh(Ms).max())
        wn = 2 * np.pi * 2.0
        self.hold_gains = (lam * wn * wn, 2 * 0.7 * lam * wn)
        self.hold_q: Array | None = None
        self.sites.torque(0.0, q0[: p.n1], np.zeros(p.n1), q0[p.n1 :], np.zeros(p.n2), np.zeros(p.n1), np.zeros(p.n2))
        k, m = p.master.m, p.slave.m
        self.columns += [("q", p.n), ("qd", p.n), ("tau", p.n), ("tau_cmd", p.n), ("x", p.m), ("xE", k),
                         ("xE_norm", 1), ("g", 1), ("f_env", m), ("f_op", k), ("tau_op", p.n1),
                         ("tau_f_hat", p.n1), ("E_op", 1), ("E_env", 1), ("tau_f", p.n), ("z", len(self.w)),
                         ("f_fix", k), ("E_fix", 1), ("Mbar_offdiag", 1), ("tau_null", p.n2)]
        self.rec = np.zeros(self.width)
        self._fast = self._fast_args()

    def _fast_args(self) -> dict[str, Any] | None:
        """The compiled tick's fixed arguments, or None when this experiment needs the Python
        tick (a non-simulated master, a delayed channel, a wrapped law, other operator models)."""
        from controllers.passive_decomposition import PassiveDecompositionLaw
        from controllers.trajectories import Trajectory
        from sim.operator import SinusoidalForces

        st, p = self.setup, self.pair
        ok = (isinstance(self.master, SimDevice) and isinstance(self.slave, SimDevice)
              and st.to_slave.ideal and st.to_master.ideal
              and type(self.law) is PassiveDecompositionLaw and self.law.compiled
              and (st.operator is None or isinstance(st.operator, SinusoidalForces))
              and (st.slave_forces is None or isinstance(st.slave_forces, SinusoidalForces))
              and (st.coupling_target is None or isinstance(getattr(st.coupling_target, "traj", None), Trajectory))
              and (self.obs is None or p.master.model_id >= 0))
        if not ok:
            return None

        def sines(op: Any, n: int) -> tuple[bool, Array, float, Array]:
            if op is None:
                return False, np.zeros(n), 0.0, np.zeros(n)
            return True, np.ascontiguousarray(op.a, float), float(op.f), np.ascontiguousarray(op.ph, float)

        traj = getattr(st.coupling_target, "traj", None)
        names = ["q", "qd", "tau", "tau_cmd", "x", "xE", "xE_norm", "g", "f_env", "f_op", "tau_op", "tau_f_hat", "E_op", "E_env",
                 "tau_f", "z", "f_fix", "E_fix", "Mbar_offdiag", "tau_null"]
        kf = np.broadcast_to(self.obs.gains["Kf"], (p.n1,)) if self.obs is not None else np.zeros(p.n1)
        kl = np.broadcast_to(self.obs.gains["Kl"], (p.n1,)) if self.obs is not None else np.zeros(p.n1)
        return {
            "op": sines(st.operator, p.n1), "sl": sines(st.slave_forces, p.n2),
            "traj": traj.kernel_params() if traj is not None else (0, np.zeros(1)),
            "Kf": np.ascontiguousarray(kf, float), "Kl": np.ascontiguousarray(kl, float),
            "off": self.layout.offsets(*names), "info": np.full(1, -1, dtype=np.int64),
        }

    @property
    def fast_ids(self) -> tuple[int, int]:
        return self.pair.master.model_id, self.pair.slave.model_id

    def _fast_argv(self) -> tuple[Any, ...]:
        """The compiled tick's arguments after the per-tick array ``sc``. Arrays are passed once
        and updated in place by the kernel. Rebuilt whenever an array may have been replaced
        (a Python tick, a gain, wall or target change)."""
        f, p, st = self._fast, self.pair, self.setup
        assert f is not None
        ma, sl = self.master, self.slave
        assert isinstance(ma, SimDevice) and isinstance(sl, SimDevice)
        cp_traj = st.coupling is not None and st.coupling_target is not None and self.target_override is None
        if st.coupling is not None and self.target_override is not None:
            ma.W[-1, 5 : 5 + p.master.m] = self.target_override
        op, so = f["op"], f["sl"]
        self.w = np.ascontiguousarray(self.w, float).copy()
        self.wdot = np.ascontiguousarray(self.wdot, float).copy()
        world = (*op, *so, cp_traj, f["traj"][0], f["traj"][1])
        observer = (self.obs is not None, f["Kf"], f["Kl"], self.w, self.wdot)
        s1, s2 = self.safe
        model = (p.master.P, np.ascontiguousarray(p.master.fd, float), p.slave.P)  # the law's models of the arms
        return (ma.kernel_state(), sl.kernel_state(), world, self.law.kernel_params(), model, observer,
                s1.kernel_state(), s2.kernel_state(), (self.rec, f["off"], f["info"]))

    def fast_ready(self, t: float) -> bool:
        hold_now = self.spec.heartbeat_timeout is not None and (t - self.last_heartbeat) > self.spec.heartbeat_timeout
        return super().fast_ready(t) and not hold_now

    def fast_args(self) -> tuple[Any, ...]:
        self.hold_q = None  # a compiled tick ends any position hold
        return super().fast_args()

    def fast_parts(self) -> tuple[list[Any], list[Safety]]:
        return [self.master, self.slave], list(self.safe)

    def devices(self) -> list[Device]:
        return [self.master, self.slave]

    def set_gains(self, values: dict[str, Any]) -> None:
        self.law = self.setup.law = self.law.with_gains(values)  # the sites use setup.law
        self._argv = None

    def _coupling_target(self, t_law: float) -> Array:
        """The virtual coupling's set point at law time t_law [s]: the browser's target when one
        was set, else the scenario's path or its fixed target."""
        st = self.setup
        if self.target_override is not None:
            return self.target_override
        if st.coupling_target is not None:
            return np.asarray(st.coupling_target(t_law), float)
        assert st.coupling is not None
        return np.asarray(st.coupling.target, float)

    def operator_target(self, target: Array) -> None:
        m = self.pair.master.m
        if self.setup.coupling is None:
            raise msg.CommandError("this scenario's operator is not a virtual coupling; no target to move")
        if target.shape != (m,) or not np.all(np.isfinite(target)):
            raise msg.CommandError(f"operator target must be {m} finite numbers [m], got {target.tolist()}")
        self.target_override = target.copy()
        self._argv = None

    def walls(self, cmd: msg.WallAdd | msg.WallUpdate | msg.WallRemove) -> None:
        """Add, change or remove a wall around the slave (WallError, a ValueError, names what
        is wrong; nothing changes then)."""
        if not isinstance(self.slave, SimDevice):
            raise msg.CommandError("walls act on a simulated slave; this slave is a real Omni (its environment is the real one)")
        if self.env is None:
            self.env = Environment(self.pair.slave)
        if isinstance(self.slave, SimDevice):
            self.env.unpack_armed(self.slave.W)  # the plant's arming of the walls as they are, before the change
        if isinstance(cmd, msg.WallAdd):
            self.env.add(cmd.name, wall_from(cmd.wall))
        elif isinstance(cmd, msg.WallUpdate):
            self.env.update(cmd.name, **cmd.fields.given())
        else:
            self.env.remove(cmd.name)
        if isinstance(self.slave, SimDevice):
            self.slave.W = self.env.pack()
        self._argv = None

    def tick(self, k: int, t: float, dt: float, timing: tuple[float, float, int, int]) -> Array:
        p, st = self.pair, self.setup
        n1 = p.n1
        dtl = self.advance_law_time(dt)
        tl = self.t_law
        hold_now = self.spec.heartbeat_timeout is not None and (t - self.last_heartbeat) > self.spec.heartbeat_timeout
        if self.fast_ready(t):
            return self._fast_tick(k, t, dt, timing)
        self._argv = None  # the Python tick may replace the arrays the compiled tick holds
        self.w = self.w + dtl * self.wdot  # the observer's state: forward Euler, the previous derivative over the tick
        # the plants over the span since the previous tick, the modelled world at every step
        q1, d1 = self.master.read(t, tl - dtl)
        q2, d2 = self.slave.read(t, tl - dtl)
        if st.coupling is not None and isinstance(self.master, SimDevice):
            self.master.W[-1, 5 : 5 + p.master.m] = self._coupling_target(tl)  # for this tick's forces
        # step 1 as offline (sim.teleop.measure). The modelled operator acts on a simulated master
        # only: on a real device the human's torque is not measured, so the law must not be told
        # the model's (zero, or the observer's estimate)
        tau_op, f1, f2, tf1, tf2 = measure(st, self.arms, tl, q1, d1, q2, d2, _elements(self.master),
                                           _elements(self.slave), self.w, operator=isinstance(self.master, SimDevice),
                                           slave_forces=isinstance(self.slave, SimDevice))
        tau_cmd = np.zeros(p.n)
        g = 0.0
        law_diag = (0.0, np.zeros(p.n2))  # (Mbar_offdiag, tau_null) of the law's evaluation, if any
        hold = hold_now
        if not self.paused and not hold:
            self.hold_q = None
            try:
                tau_cmd, out_m, _, _, tf2 = self.sites.torque(tl, q1, d1, q2, d2, tf1, tf2)  # tf2: the slave's torque the master site used
                g = float(out_m.diag.get("g", 0.0))
                law_diag = (float(out_m.diag["Mbar_offdiag"]), np.asarray(out_m.diag["tau_null"], float))
                if not np.all(np.isfinite(tau_cmd)):
                    self.fault("law_nonfinite", f"t = {tl:.4f} s: the law returned a non-finite torque")
            except Exception as exc:
                self.fault("law_exception", f"t = {tl:.4f} s: {type(exc).__name__}: {exc}")
        elif hold and not self.paused:
            if self.hold_q is None:
                self.hold_q = q2.copy()
                self.events.append(msg.Hold(t=t, q=tuple(self.hold_q.tolist())))
            kp, kd = self.hold_gains
            tau_cmd = np.concatenate([np.zeros(n1), kp * (self.hold_q - q2) - kd * d2 + p.slave.gravity(q2)])
        for dev in self.devices():
            for f in dev.faults():
                self.fault(f"device:{f}", f"device fault {f}")
        if self.faults or self.paused:
            tau = np.concatenate([self.safe[0].zero(), self.safe[1].zero()])
        elif hold:  # the master goes limp at once (stopping is never rate-limited); the slave holds
            tau = np.concatenate([self.safe[0].zero(), self.safe[1].apply(tau_cmd[n1:], q2, dt, self.rate_dt(dt))])
        else:
            rdt = self.rate_dt(dt)
            tau = np.concatenate([self.safe[0].apply(tau_cmd[:n1], q1, dt, rdt), self.safe[1].apply(tau_cmd[n1:], q2, dt, rdt)])
        self.master.write(tau[:n1])  # a simulated arm adds the modelled human's or environment's torque itself
        self.slave.write(tau[n1:])
        if self.obs is not None and not self.paused:
            self.wdot = self.obs.derivative(q1, d1, tau[:n1], self.w)
        return self._record(k, t, timing, q1, d1, q2, d2, tau, tau_cmd, f1, f2, tau_op, tf1, tf2, g, law_diag, hold)

    def _record(self, k, t, timing, q1, d1, q2, d2, tau, tau_cmd, f1, f2, tau_op, tf1, tf2, g, law_diag, hold) -> Array:
        r, L = self.rec, self.layout
        self.write_header(k, t, timing, self.paused, hold)
        x1, x2 = self.arms.master.fk(q1), self.arms.slave.fk(q2)  # the true arms (the plant)
        xE = self.law.task_error(np.concatenate([q1, q2]), self.arms)  # (7.15), of the true arms
        top = tau_op + (self.arms.master.jacobian(q1).T @ f1[1] if self.W1.shape[0] else 0.0)
        e_op = float(self.master.energy[1] + self.master.work[0]) if isinstance(self.master, SimDevice) else 0.0
        e_env = float(self.slave.energy[0] + self.slave.work[0]) if isinstance(self.slave, SimDevice) else 0.0
        e_fix = float(self.master.energy[0]) if isinstance(self.master, SimDevice) else 0.0
        for name, v in (("q", (q1, q2)), ("qd", (d1, d2)), ("tau", tau), ("tau_cmd", tau_cmd), ("x", (x1, x2)),
                        ("xE", xE), ("xE_norm", np.sqrt(xE @ xE)), ("g", g), ("f_env", f2[0]), ("f_op", f1[1]),
                        ("tau_op", top), ("tau_f_hat", tf1), ("E_op", e_op), ("E_env", e_env), ("tau_f", (tf1, tf2)),
                        ("z", self.w), ("f_fix", f1[0]), ("E_fix", e_fix), ("Mbar_offdiag", law_diag[0]),
                        ("tau_null", law_diag[1])):
            r[L.slice(name)] = np.concatenate(v) if isinstance(v, tuple) else v
        return r


def _elements(dev: Device) -> Array:
    """The element rows (walls, coupling) a simulated device's plant carries; none for hardware."""
    return dev.W if isinstance(dev, SimDevice) else np.zeros((0, _plant.ELEM_COLS))


