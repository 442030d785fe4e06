"""One experiment inside the realtime worker: devices, law, safety, one tick at a time.

:class:`ExperimentSpec` (pydantic, validated in the parent before anything starts) names a
scenario (built-in id or TOML path) with overrides, the device, the rate and the duration.
:func:`build` turns it into an :class:`ArmExperiment` (a single-arm law and its trajectory)
or a :class:`TeleopExperiment` (Chapters 7-8: master and slave, operator, walls, channel).

``tick(k, t, dt, timing)`` is everything one loop tick does after waking: read the devices,
evaluate the law, check it, pass it through :class:`server.safety.Safety`, write the devices,
advance the law's state by forward Euler over the measured dt, and return the telemetry record.

Faults latch until a ``reset_fault`` command: a non-finite torque (``law_nonfinite``), a law
that raises (``law_exception``), a device error (its name, e.g. ``HD_COMM_ERROR``), more than
20 missed ticks in a row (``missed_ticks``, which also stops the run). While a fault is
latched the devices get zero torque and the loop keeps running.

Heartbeat (teleoperation with ``heartbeat_timeout``): when the operator's heartbeat is older
than the timeout, the slave holds the position it had at that moment with a joint PD plus
gravity compensation (a real position hold, not the last torque), and the master gets zero
torque at once, not ramped down. A new heartbeat resumes teleoperation (bumpless through the
rate limit).
"""

from __future__ import annotations

from typing import Any, Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from sim import _plant
from sim.environment import Box, HalfSpace, WallError

from .devices import Device, SimDevice, open_device
from .safety import ForceLimit, Safety

Array = np.ndarray

FAULT_BITS = {"law_nonfinite": 1, "law_exception": 2, "missed_ticks": 4, "device": 8}
MISS_RUN_LIMIT = 20


class ExperimentSpec(BaseModel):
    """What to run in the worker (all validated; errors name the field and the value)."""

    model_config = ConfigDict(extra="forbid")

    scenario: str
    sets: list[str] = Field(default_factory=list, description="scenario overrides path=value")
    device: Literal["sim", "omni"] = "sim"
    rate: float = Field(1000.0, gt=0, le=20000, allow_inf_nan=False, description="loop rate [Hz]")
    duration: float | None = Field(None, gt=0, allow_inf_nan=False, description="[s]; None: until stopped")
    heartbeat_timeout: float | None = Field(None, gt=0, allow_inf_nan=False, description="[s]")
    torque_rate: float | None = Field(None, gt=0, allow_inf_nan=False,
                                      description="torque rate limit [N m/s]; default: full range in 20 ms")
    libhd: str | None = None
    realtime: bool = Field(True, description="ask for SCHED_FIFO, a CPU and a small timer slack")
    telemetry_capacity: int = Field(1 << 16, ge=1024, le=1 << 24)
    stop_on_missed: bool = True
    miss_run_limit: int = Field(MISS_RUN_LIMIT, ge=1, le=100000,
                                description="more missed ticks in a row than this: fault and safe stop")
    law_wrapper: str | None = Field(None, description="MODULE:FUNCTION taking and returning the law (plugins, tests)")
    compiled_loop: bool = Field(True, description="run the whole loop compiled where the experiment has a compiled "
                                "tick (False: the Python loop around it; for comparison and debugging)")


def _diag_sizes(diag: dict[str, Any]) -> list[tuple[str, int]]:
    """(name, number of values) of a law's diagnostics: their telemetry columns."""
    return [(key, np.asarray(v, float).size) for key, v in diag.items()]


class _Base:
    """Common parts: columns, faults, commands."""

    kind = "base"
    law: Any
    rec: Array

    def tick(self, k: int, t: float, dt: float, timing: tuple[float, float, int, int]) -> Array:
        """One tick at deadline k, time t [s], dt [s] since the previous executed tick;
        timing = (wake lateness [s], wake time [s], missed ticks so far, missed just before)."""
        raise NotImplementedError

    def __init__(self, spec: ExperimentSpec):
        self.spec = spec
        self.faults: dict[str, str] = {}
        self.paused = False
        self.stop_requested = False
        self.columns: list[tuple[str, int]] = [
            ("t", 1), ("tick", 1), ("wall", 1), ("late_us", 1), ("compute_us", 1), ("missed", 1),
            ("miss_run", 1), ("fault", 1), ("paused", 1), ("hold", 1), ("busy_us", 1),
        ]
        self.events: list[tuple[str, Any]] = []
        self.t_law = 0.0
        self.last_heartbeat = 0.0

    # -- the compiled tick and loop (server._fast_tick, server._fast_loop) ---------------
    # A subclass that has a compiled tick sets ``_fast`` (its fixed parts, None where it needs
    # the Python tick), ``fast_kernel`` (the kernel's name in server._fast_tick) and
    # ``nonfinite_what``, and implements ``_fast_argv`` and ``fast_parts``.
    _fast: dict[str, Any] | None = None
    fast_kernel = ""
    nonfinite_what = "torque"

    def _init_fast(self) -> None:
        self.use_fast = True  # the compiled tick where it applies (False: always the Python tick)
        self._argv: tuple[Any, ...] | None = None
        self._sc = np.zeros(6)  # the kernel's per-tick values (server._fast_tick.SC_*)

    @property
    def fast_capable(self) -> bool:
        """Whether this experiment has the compiled tick (and so the compiled loop)."""
        return self._fast is not None and self.use_fast

    def fast_ready(self, t: float) -> bool:
        """Whether tick time t [s] can run as the compiled tick."""
        return self.fast_capable and not self.paused and not self.faults

    def _fast_argv(self) -> tuple[Any, ...]:
        raise NotImplementedError

    def fast_args(self) -> tuple[Any, ...]:
        """The compiled tick's arguments after ``sc``, built once and rebuilt after any change
        that may replace an array they hold (``_argv = None``)."""
        if self._argv is None:
            self._argv = self._fast_argv()
        return self._argv

    def fast_parts(self) -> tuple[list[Any], list[Safety]]:
        """The simulated devices and safety stages whose state the compiled tick advances."""
        return [], []

    def fast_status(self, status: int) -> None:
        """Latch what a compiled tick's status reports (0 nothing, 1 law, 2 plant)."""
        if status == 1:
            self.fault("law_nonfinite", f"t = {self.t_law:.4f} s: the law returned a non-finite {self.nonfinite_what}")
        elif status == 2:
            self.fault("device:sim_nonfinite", "the simulated plant's state became non-finite")

    def _fast_tick(self, k: int, t: float, dt: float, timing: tuple[float, float, int, int]) -> Array:
        """One compiled tick called from Python (the compiled loop does the same in itself)."""
        from . import _fast_tick as F

        devs, safes = self.fast_parts()
        sc = self._sc
        sc[F.SC_TL], sc[F.SC_DT] = self.t_law, dt
        sc[F.SC_SPAN1 : F.SC_SPAN2 + 1] = 0.0
        sc[F.SC_ALLOWED1 : F.SC_ALLOWED2 + 1] = np.inf
        for i, (d, sf) in enumerate(zip(devs, safes, strict=True)):
            sc[F.SC_SPAN1 + i] = t - d.t
            if sf.force_limit is not None:
                sc[F.SC_ALLOWED1 + i] = sf.force_limit.allowed
        status, *fms = getattr(F, self.fast_kernel)(sc, *self.fast_args())
        for d, sf, fm in zip(devs, safes, fms, strict=False):
            d.t = max(d.t, t)
            if sf.force_limit is not None and np.isfinite(fm):  # nan: no update (a fault tick)
                sf.force_limit.update(fm, dt)
        self.fast_status(status)
        late, wall, missed, run = timing
        self.rec[:10] = (t, k, wall, late * 1e6, 0.0, missed, run, self.fault_code, 0.0, 0.0)
        return self.rec

    def fault(self, key: str, message: str) -> None:
        if key not in self.faults:
            self.faults[key] = message
            self.events.append(("fault", {"fault": key, "message": message}))

    @property
    def fault_code(self) -> int:
        return sum(FAULT_BITS.get(k.split(":")[0], 8) for k in self.faults)

    def names(self) -> list[str]:
        out = []
        for name, w in self.columns:
            out += [name] if w == 1 else [f"{name}.{j}" for j in range(w)]
        return out

    def offsets(self) -> dict[str, int]:
        out, i = {}, 0
        for name, w in self.columns:
            out[name] = i
            i += w
        return out

    @property
    def width(self) -> int:
        return sum(w for _, w in self.columns)

    # -- commands ------------------------------------------------------------------------
    def command(self, cmd: dict[str, Any], now: float) -> None:
        typ = cmd.get("type")
        if typ == "pause":
            self.paused = True
            self._freeze(True)
        elif typ == "resume":
            self.paused = False
            self._freeze(False)
        elif typ == "stop":
            self.stop_requested = True
        elif typ == "reset_fault":
            for d in self.devices():
                d.clear_faults()
            self.faults.clear()
        elif typ == "heartbeat":
            self.last_heartbeat = now
        elif typ == "gains":
            self.set_gains(cmd.get("values", {}))
        elif typ in ("wall_add", "wall_update", "wall_remove"):
            self.walls(cmd)
        elif typ == "operator_target":
            self.operator_target(np.asarray(cmd.get("target"), float))
        else:
            raise ValueError(f"unknown command type {typ!r}")

    def _freeze(self, on: bool) -> None:
        for d in self.devices():
            if isinstance(d, SimDevice):
                d.frozen = on

    def devices(self) -> list[Device]:
        raise NotImplementedError

    def set_gains(self, values: dict[str, Any]) -> None:
        self.law = self.law.with_gains(values)  # validated again; all at once, between ticks

    def walls(self, cmd: dict[str, Any]) -> None:
        raise ValueError("this experiment has no environment")

    def operator_target(self, target: Array) -> None:
        raise ValueError("this experiment has no operator coupling")

    def close(self) -> None:
        for d in self.devices():
            try:
                d.close()
            except Exception:
                pass

    def zero(self) -> None:
        for d in self.devices():
            d.write(np.zeros(d.robot.n))

    def _safety(self, robot: Any, tau_max: Array | None = None) -> Safety:
        tmax = np.asarray(robot.limits.tau_max if tau_max is None else tau_max, float)
        rate = self.spec.torque_rate if self.spec.torque_rate is not None else tmax / 0.02
        flim = ForceLimit() if robot.name == "omni" else None
        return Safety(tmax, rate, flim, robot.jacobian if flim else None)


class ArmExperiment(_Base):
    """A single-arm law (Chapters 3-6, or joint PD) tracking its scenario's trajectory."""

    kind = "arm"
    fast_kernel = "arm_tick"
    nonfinite_what = "torque or state"

    def __init__(self, spec: ExperimentSpec, built: dict[str, Any]):
        super().__init__(spec)
        self.robot, self.law, self.traj = built["robot"], built["law"], built["trajectory"]
        opts = built["kwargs"]["options"]
        self.device = open_device(spec.device, self.robot, built["q0"], spec.libhd)
        self.safety = self._safety(self.robot, opts.tau_max)
        q, qd = self.device.read(0.0)
        self.z = np.asarray(self.law.initial_state(q, qd, self.traj(0.0)), float)
        out = self.law.compute(0.0, q, qd, self.traj(0.0), self.z)  # warm-up (compiles or loads)
        self.diag_cols = _diag_sizes(out.diag)
        n, m = self.robot.n, self.robot.m
        self.columns += [("q", n), ("qd", n), ("tau", n), ("tau_cmd", n), ("x", m), ("xd", m), ("z", self.law.n_z)]
        self.columns += [(f"diag.{k}", w) for k, w in self.diag_cols]
        self.rec = np.zeros(self.width)
        self._init_fast()
        self._fast = self._fast_args()

    def devices(self) -> list[Device]:
        return [self.device]

    # -- the compiled tick (server._fast_tick.arm_tick) --------------------------------------
    def _fast_args(self) -> dict[str, Any] | None:
        """The compiled tick's fixed parts, or None where this experiment needs the Python tick
        (the Omni, a law without a compiled kernel (Chapters 5-6, joint PD), a wrapped law,
        a trajectory without a compiled form)."""
        from controllers.null_space import CompiledTaskLaw
        from controllers.trajectories import Trajectory

        law, r = self.law, self.robot
        ok = (isinstance(self.device, SimDevice) and isinstance(law, CompiledTaskLaw) and law.compiled
              and type(law).compute is CompiledTaskLaw.compute and law.robot.model_id >= 0
              and isinstance(self.traj, Trajectory) and r.model_id >= 0)
        if not ok:
            return None
        names = ["q", "qd", "tau", "tau_cmd", "x", "xd", "z"]
        off = [self.offsets()[k] for k in names] + [self.offsets()["z"] + law.n_z]
        return {"off": np.array(off, dtype=np.int64), "info": np.full(1, -1, dtype=np.int64)}

    def _fast_argv(self) -> tuple[Any, ...]:
        f, law, d, sf = self._fast, self.law, self.device, self.safety
        assert f is not None and isinstance(d, SimDevice)
        d.tau = np.ascontiguousarray(d.tau, float).copy()
        sf.prev = np.ascontiguousarray(sf.prev).copy()
        self.z = np.ascontiguousarray(self.z, float).copy()
        return (
            d.max_step, self.robot.model_id, self.robot.P, d.plant._fd, d.y, d.tau, d.plant._qmin, d.plant._qmax,
            d.plant._stop, d.W, d.energy,
            law.law_id, law.robot.model_id, law.robot.P, law.G, law.cfg, law.S, law.lim,
            self.traj.kind, np.ascontiguousarray(self.traj.R, float), self.z,
            sf.tau_max, sf.rate, sf.force_limit is not None, sf.prev,
            self.rec, f["off"], f["info"],
        )

    def fast_parts(self) -> tuple[list[Any], list[Safety]]:
        return [self.device], [self.safety]

    def set_gains(self, values: dict[str, Any]) -> None:
        super().set_gains(values)
        self._argv = None

    def tick(self, k: int, t: float, dt: float, timing: tuple[float, float, int, int]) -> Array:
        d = self.device
        if not self.paused:
            self.t_law += dt
        if self.fast_ready(t):
            return self._fast_tick(k, t, dt, timing)
        self._argv = None  # the Python tick may replace the arrays the compiled tick holds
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
                    self.z = self.z + dt * np.asarray(out.zdot, float)
            except Exception as exc:
                self.fault("law_exception", f"t = {tl:.4f} s: {type(exc).__name__}: {exc}")
        for f in d.faults():
            self.fault(f"device:{f}", f"device fault {f}")
        if self.faults or self.paused:
            tau = self.safety.zero()
        else:
            tau = self.safety.apply(tau_cmd, q, dt)
        d.write(tau)
        return self._record(k, t, timing, q, qd, tau, tau_cmd, ref, diag)

    def _record(self, k, t, timing, q, qd, tau, tau_cmd, ref, diag) -> Array:
        r = self.rec
        late, wall, missed, run = timing
        n, m = self.robot.n, self.robot.m
        vals = [t, k, wall, late * 1e6, 0.0, missed, run, self.fault_code, float(self.paused), 0.0]
        r[: len(vals)] = vals
        i = len(vals) + 1  # busy_us is filled by the worker
        for v, w in ((q, n), (qd, n), (tau, n), (tau_cmd, n), (self.robot.fk(q), m), (ref[0], m), (self.z, self.law.n_z)):
            r[i : i + w] = np.nan_to_num(np.asarray(v, float)[:w], nan=np.nan) if w else 0
            i += w
        for key, w in self.diag_cols:
            v = diag.get(key)
            r[i : i + w] = np.atleast_1d(np.asarray(v, float)).ravel()[:w] if v is not None else np.nan
            i += w
        return r


class TeleopExperiment(_Base):
    """Chapters 7-8 in real time: master device (sim or omni), simulated slave, the scenario's
    operator (or the browser's handle, through ``operator_target``), walls, observer, channel."""

    kind = "teleop"
    fast_kernel = "teleop_tick"

    def __init__(self, spec: ExperimentSpec, built: dict[str, Any]):
        from sim.teleop import Sites

        super().__init__(spec)
        self.setup = st = built["setup"]
        self.pair, self.law = st.pair, st.law
        p = self.pair
        q0 = built["q0"]
        self.env = st.environment
        W1 = []
        if st.fixtures is not None:
            W1 += list(st.fixtures.pack())
        if st.coupling is not None:
            W1.append(st.coupling.row())
        self.W1 = np.array(W1, float).reshape(len(W1), _plant.ELEM_COLS)
        W2 = self.env.pack() if self.env is not None else np.zeros((0, _plant.ELEM_COLS))
        if spec.device == "sim":
            self.master: Device = SimDevice(p.master, q0[: p.n1], elements=self.W1, stops=st.stops)
        else:
            self.master = open_device(spec.device, p.master, q0[: p.n1], spec.libhd)
        self.slave = SimDevice(p.slave, q0[p.n1 :], elements=W2, stops=st.stops)
        self.safe = (self._safety(p.master), self._safety(p.slave))
        self.sites = Sites(st, q0, np.zeros(p.n))
        self.obs = st.observer
        self.w = self.obs.initial_state(np.zeros(p.n1)) if self.obs is not None else np.zeros(0)
        self.target_override: Array | None = None
        self.e_joint = np.zeros(2)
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
                         ("tau_f_hat", p.n1), ("E_op", 1), ("E_env", 1)]
        self.rec = np.zeros(self.width)
        self._off = self.offsets()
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
        names = ["q", "qd", "tau", "tau_cmd", "x", "xE", "xE_norm", "g", "f_env", "f_op", "tau_op", "tau_f_hat", "E_op", "E_env"]
        kf = np.broadcast_to(self.obs.gains["Kf"], (p.n1,)) if self.obs is not None else np.zeros(p.n1)
        kl = np.broadcast_to(self.obs.gains["Kl"], (p.n1,)) if self.obs is not None else np.zeros(p.n1)
        return {
            "op": sines(st.operator, p.n1), "sl": sines(st.slave_forces, p.n2),
            "traj": (traj.kind, np.ascontiguousarray(traj.R, float)) if traj is not None else (0, np.zeros(1)),
            "Kf": np.ascontiguousarray(kf, float), "Kl": np.ascontiguousarray(kl, float),
            "off": np.array([self._off[k] for k in names], dtype=np.int64), "info": np.full(1, -1, dtype=np.int64),
        }

    def _fast_argv(self) -> tuple[Any, ...]:
        """The compiled tick's arguments after the per-tick array ``sc``. Arrays are passed once
        and updated in place by the kernel. Rebuilt whenever an array may have been replaced
        (a Python tick, a gain, wall or target change)."""
        f, p, law, st = self._fast, self.pair, self.law, self.setup
        assert f is not None
        ma, sl = self.master, self.slave
        assert isinstance(ma, SimDevice) and isinstance(sl, SimDevice)
        ma.tau = np.ascontiguousarray(ma.tau, float).copy()
        sl.tau = np.ascontiguousarray(sl.tau, float).copy()
        s1, s2 = self.safe
        s1.prev, s2.prev = np.ascontiguousarray(s1.prev).copy(), np.ascontiguousarray(s2.prev).copy()
        cp_traj = st.coupling is not None and st.coupling_target is not None and self.target_override is None
        if st.coupling is not None and self.target_override is not None:
            ma.W[-1, 5 : 5 + p.master.m] = self.target_override
        op, so = f["op"], f["sl"]
        return (
            ma.max_step,
            p.master.model_id, p.master.P, ma.plant._fd, ma.y, ma.tau, ma.plant._qmin, ma.plant._qmax, ma.plant._stop,
            ma.W, ma.energy,
            p.slave.model_id, p.slave.P, sl.plant._fd, sl.y, sl.tau, sl.plant._qmin, sl.plant._qmax, sl.plant._stop,
            sl.W, sl.energy,
            op[0], op[1], op[2], op[3], so[0], so[1], so[2], so[3],
            cp_traj, f["traj"][0], f["traj"][1],
            law._Amap, law._xoff, law._G, law._cfg, law._sub, law._lim2,
            self.obs is not None, f["Kf"], f["Kl"], self.w,
            s1.tau_max, s1.rate, s1.force_limit is not None, s1.prev,
            s2.tau_max, s2.rate, s2.force_limit is not None, s2.prev,
            self.e_joint, self.rec, f["off"], f["info"],
        )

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

    def operator_target(self, target: Array) -> None:
        m = self.pair.master.m
        if self.setup.coupling is None:
            raise ValueError("this scenario's operator is not a virtual coupling; no target to move")
        if target.shape != (m,) or not np.all(np.isfinite(target)):
            raise ValueError(f"operator target must be {m} finite numbers [m], got {target.tolist()}")
        self.target_override = target.copy()
        self._argv = None

    def walls(self, cmd: dict[str, Any]) -> None:
        if self.env is None:
            from sim.environment import Environment

            self.env = Environment(self.pair.slave)
        typ, name = cmd["type"], str(cmd.get("name"))
        if isinstance(self.slave, SimDevice):
            self.env.unpack_armed(self.slave.W)  # the plant's arming of the walls as they are, before the change
        try:
            if typ == "wall_add":
                spec = dict(cmd.get("wall", {}))
                kind = spec.pop("type", "box")
                self.env.add(name, (Box if kind == "box" else HalfSpace)(**spec))
            elif typ == "wall_update":
                self.env.update(name, **cmd.get("fields", {}))
            else:
                self.env.remove(name)
        except (WallError, TypeError) as exc:
            raise ValueError(str(exc)) from None
        if isinstance(self.slave, SimDevice):
            self.slave.W = self.env.pack()
        self._argv = None

    def tick(self, k: int, t: float, dt: float, timing: tuple[float, float, int, int]) -> Array:
        p, st = self.pair, self.setup
        n1 = p.n1
        if not self.paused:
            self.t_law += dt
        tl = self.t_law
        hold_now = self.spec.heartbeat_timeout is not None and (t - self.last_heartbeat) > self.spec.heartbeat_timeout
        if self.fast_ready(t):
            return self._fast_tick(k, t, dt, timing)
        self._argv = None  # the Python tick may replace the arrays the compiled tick holds
        if st.coupling is not None and isinstance(self.master, SimDevice):
            tgt = self.target_override if self.target_override is not None else (
                st.coupling_target(tl) if st.coupling_target is not None else st.coupling.target)
            self.master.W[-1, 5 : 5 + p.master.m] = tgt
        q1, d1 = self.master.read(t)
        q2, d2 = self.slave.read(t)
        tau_op = np.asarray(st.operator(tl, q1, d1), float) if st.operator else np.zeros(n1)
        tau_sl = np.asarray(st.slave_forces(tl, q2, d2), float) if st.slave_forces else None
        te1, f1 = _forces(p.master, q1, d1, self.master)
        te2, f2 = _forces(p.slave, q2, d2, self.slave)
        tf1 = self.obs.estimate(q1, d1, self.w) if self.obs is not None else tau_op + te1
        tf2 = te2 if tau_sl is None else te2 + tau_sl
        tau_cmd = np.zeros(p.n)
        g = 0.0
        hold = hold_now
        if not self.paused and not hold:
            self.hold_q = None
            try:
                tau_cmd, out_m, _, _, _ = self.sites.torque(tl, q1, d1, q2, d2, tf1, tf2)
                g = float(out_m.diag.get("g", 0.0))
                if not np.all(np.isfinite(tau_cmd)):
                    self.fault("law_nonfinite", f"t = {tl:.4f} s: the law returned a non-finite torque")
            except Exception as exc:
                self.fault("law_exception", f"t = {tl:.4f} s: {type(exc).__name__}: {exc}")
        elif hold and not self.paused:
            if self.hold_q is None:
                self.hold_q = q2.copy()
                self.events.append(("hold", {"t": t, "q": self.hold_q.tolist()}))
            kp, kd = self.hold_gains
            tau_cmd = np.concatenate([np.zeros(n1), kp * (self.hold_q - q2) - kd * d2 + p.slave.gravity(q2)])
        for dev in self.devices():
            for f in dev.faults():
                self.fault(f"device:{f}", f"device fault {f}")
        if self.faults or self.paused:
            tau = np.concatenate([self.safe[0].zero(), self.safe[1].zero()])
        elif hold:  # the master goes limp at once (stopping is never rate-limited); the slave holds
            tau = np.concatenate([self.safe[0].zero(), self.safe[1].apply(tau_cmd[n1:], q2, dt)])
        else:
            tau = np.concatenate([self.safe[0].apply(tau_cmd[:n1], q1, dt), self.safe[1].apply(tau_cmd[n1:], q2, dt)])
        if isinstance(self.master, SimDevice) and st.operator:
            self.master.write(tau[:n1] + tau_op)  # the modelled human's joint torque acts on the sim master
        else:
            self.master.write(tau[:n1])
        self.slave.write(tau[n1:] if tau_sl is None else tau[n1:] + tau_sl)  # the modelled environment torque
        if self.obs is not None and not self.paused:
            self.w = self.w + dt * self.obs.derivative(q1, d1, tau[:n1], self.w)
        # energy of the joint-torque models: tau . theta-dot over the tick
        self.e_joint[0] += float(tau_op @ d1) * dt
        if tau_sl is not None:
            self.e_joint[1] += float(tau_sl @ d2) * dt
        return self._record(k, t, timing, q1, d1, q2, d2, tau, tau_cmd, f1, f2, tau_op, tf1, g, hold)

    def _record(self, k, t, timing, q1, d1, q2, d2, tau, tau_cmd, f1, f2, tau_op, tf1, g, hold) -> Array:
        p, r, o = self.pair, self.rec, self._off
        late, wall, missed, run = timing
        r[:10] = (t, k, wall, late * 1e6, 0.0, missed, run, self.fault_code, float(self.paused), float(hold))
        n1 = p.n1
        r[o["q"] : o["q"] + n1] = q1
        r[o["q"] + n1 : o["q"] + p.n] = q2
        r[o["qd"] : o["qd"] + n1] = d1
        r[o["qd"] + n1 : o["qd"] + p.n] = d2
        r[o["tau"] : o["tau"] + p.n] = tau
        r[o["tau_cmd"] : o["tau_cmd"] + p.n] = tau_cmd
        x1, x2 = p.master.fk(q1), p.slave.fk(q2)
        r[o["x"] : o["x"] + p.master.m] = x1
        r[o["x"] + p.master.m : o["x"] + p.m] = x2
        xE = self.law._xoff + self.law._Amap @ x1 - x2
        r[o["xE"] : o["xE"] + len(xE)] = xE
        r[o["xE_norm"]] = np.sqrt(xE @ xE)
        r[o["g"]] = g
        r[o["f_env"] : o["f_env"] + p.slave.m] = f2[0]
        r[o["f_op"] : o["f_op"] + p.master.m] = f1[1]
        top = tau_op + (p.master.jacobian(q1).T @ f1[1] if self.W1.shape[0] else 0.0)
        r[o["tau_op"] : o["tau_op"] + n1] = top
        r[o["tau_f_hat"] : o["tau_f_hat"] + n1] = tf1
        r[o["E_op"]] = (self.master.energy[1] if isinstance(self.master, SimDevice) else 0.0) + self.e_joint[0]
        r[o["E_env"]] = (self.slave.energy[0] if isinstance(self.slave, SimDevice) else 0.0) + self.e_joint[1]
        return r


def _forces(arm: Any, q: Array, qd: Array, dev: Device) -> tuple[Array, Array]:
    W = dev.W if isinstance(dev, SimDevice) else np.zeros((0, _plant.ELEM_COLS))
    if W.shape[0] == 0:
        return np.zeros(arm.n), np.zeros((2, arm.m))
    tau, f, _ = _plant.elements_torque(arm.model_id, arm.P, q, qd, W.copy(), 0)
    return tau, f


def build(spec: ExperimentSpec) -> _Base:
    """Build the experiment named by ``spec`` (scenario, overrides, law wrapper, device)."""
    from teletune.scenario import load

    sc = load(spec.scenario)
    if spec.sets:
        sc = sc.with_overrides(spec.sets)
    built = sc.build()
    if spec.law_wrapper:
        wrap_law(built, spec.law_wrapper)
    if built.get("kind") == "teleop":
        return TeleopExperiment(spec, built)
    return ArmExperiment(spec, built)


def probe(spec: ExperimentSpec) -> dict[str, Any]:
    """Width, columns, law and kind of ``spec``'s experiment, built on simulated devices (no
    hardware is opened): the parent's check before it starts a worker."""
    exp = build(spec.model_copy(update={"device": "sim"}))
    out = {"width": exp.width, "columns": exp.names(), "law": exp.law, "kind": exp.kind}
    exp.close()
    return out


def wrap_law(built: dict[str, Any], target: str) -> None:
    """Replace the built law by ``FUNCTION(law)`` of ``MODULE:FUNCTION``."""
    import importlib

    mod, _, fn = target.partition(":")
    if not mod or not fn:
        raise ValueError(f"law_wrapper = {target!r}: expected MODULE:FUNCTION")
    law = getattr(importlib.import_module(mod), fn)(built["law"])
    built["law"] = law
    if built.get("kind") == "teleop":
        built["setup"].law = law


__all__ = ["ExperimentSpec", "build", "probe"]
