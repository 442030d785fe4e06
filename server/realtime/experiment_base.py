"""The part every experiment in the realtime worker shares: telemetry layout, faults, commands.

An experiment is one run inside the worker: its devices, its law, the safety stages, one tick
at a time. ``tick(k, t, dt, timing)`` is everything one loop tick does after waking: read the
devices, evaluate the law, check it, pass it through :class:`server.realtime.safety.Safety`, write the
devices, advance the law's state by forward Euler over the measured dt, and return the
telemetry record. :mod:`server.realtime.arm_experiment` and :mod:`server.realtime.teleop_experiment` are the two
kinds; :func:`server.realtime.experiment.build` makes one from an :class:`server.realtime.spec.ExperimentSpec`.

Faults latch until a ``reset_fault`` command: a non-finite torque (``law_nonfinite``), a law
that raises (``law_exception``), a device error (its name, e.g. ``HD_COMM_ERROR``), more than
20 missed ticks in a row (``missed_ticks``, which also stops the run; on the simulator by
default a stall is reported instead, see :attr:`server.realtime.spec.ExperimentSpec.stops_on_missed`). While a fault is
latched the devices get zero torque and the loop keeps running.

Every record starts with the loop's own columns (:data:`server.realtime.telemetry.HEADER_COLUMNS`);
each kind appends its own, and the whole record is addressed by name through ``layout``.
"""

from __future__ import annotations

from functools import cached_property
from typing import Any

import numpy as np

from . import messages as msg
from .devices import Device, SimDevice
from .safety import ForceLimit, Safety
from .spec import ExperimentSpec, WorkerConfig
from .telemetry import HEADER_COLUMNS, Layout

Array = np.ndarray

FAULT_BITS = {"law_nonfinite": 1, "law_exception": 2, "missed_ticks": 4, "device": 8}


def diag_sizes(diag: dict[str, Any]) -> list[tuple[str, int]]:
    """(name, number of values) of a law's diagnostics: their telemetry columns."""
    return [(key, np.asarray(v, float).size) for key, v in diag.items()]


class ExperimentBase:
    """Common parts: the telemetry layout, faults, commands, the compiled tick's plumbing."""

    kind = "base"
    law: Any
    rec: Array

    def tick(self, k: int, t: float, dt: float, timing: tuple[float, float, int, int]) -> Array:
        """One tick at deadline k, time t [s], dt [s] since the previous executed tick;
        timing = (wake lateness [s], wake time [s], missed ticks so far, missed just before)."""
        raise NotImplementedError

    def __init__(self, spec: ExperimentSpec, config: WorkerConfig | None = None):
        self.spec = spec
        self.config = config or WorkerConfig()
        self.faults: dict[str, str] = {}
        self.paused = False
        self.stop_requested = False
        self.columns: list[tuple[str, int]] = list(HEADER_COLUMNS)  # each kind appends its own
        self.events: list[Any] = []  # server.realtime.messages events for the parent, sent between ticks
        #: law time [s] = n_law T: counted in loop periods (an integer; paused ticks do not
        #: count), so it is exactly the offline simulator's k T and never rounds just under it
        #: as a running sum of dt would
        self.n_law = 0
        self.t_law = 0.0
        self.last_heartbeat = 0.0  # [s] on the loop's clock; the worker updates it from the ring's header

    # -- the compiled tick and loop (server.realtime._fast_tick, server.realtime._fast_loop) ---------------
    # A subclass that has a compiled tick sets ``_fast`` (its fixed parts, None where it needs
    # the Python tick), ``fast_kernel`` (the kernel's name in server.realtime._fast_tick) and
    # ``nonfinite_what``, and implements ``_fast_argv`` and ``fast_parts``.
    _fast: dict[str, Any] | None = None
    fast_kernel = ""
    nonfinite_what = "torque"

    def _init_fast(self) -> None:
        self.use_fast = True  # the compiled tick where it applies (False: always the Python tick)
        self._argv: tuple[Any, ...] | None = None
        from . import _fast_tick as F

        self._sc = np.zeros(F.SC_SIZE)  # the kernel's per-tick values (server.realtime._fast_tick.SC_*)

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

    @property
    def fast_ids(self) -> tuple[int, int]:
        """The ids the compiled tick's unit is chosen by (server.realtime.generated.units): (law id, model id) of
        a single arm, (master, slave) model ids of teleoperation."""
        raise NotImplementedError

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
        from .generated import units as _units

        devs, safes = self.fast_parts()
        sc = self._sc
        sc[F.SC_TL], sc[F.SC_DT], sc[F.SC_RATE_DT] = self.t_law, dt, self.rate_dt(dt)
        sc[F.SC_SPAN1 : F.SC_SPAN2 + 1] = 0.0
        sc[F.SC_ALLOWED1 : F.SC_ALLOWED2 + 1] = np.inf
        for i, (d, sf) in enumerate(zip(devs, safes, strict=True)):
            sc[F.SC_SPAN1 + i] = t - d.t
            if sf.force_limit is not None:
                sc[F.SC_ALLOWED1 + i] = sf.force_limit.allowed
        status, *fms = getattr(_units, self.fast_kernel.upper())[self.fast_ids](sc, *self.fast_args())
        for d, sf, fm in zip(devs, safes, fms, strict=False):
            d.t = max(d.t, t)
            if sf.force_limit is not None and np.isfinite(fm):  # nan: no update (a fault tick)
                sf.force_limit.update(fm, dt)
        self.fast_status(status)
        self.write_header(k, t, timing, paused=False, hold=False)
        return self.rec

    def write_header(self, k: int, t: float, timing: tuple[float, float, int, int], paused: bool, hold: bool) -> None:
        """The loop's columns of this tick's record (compute_us and busy_us: the worker's)."""
        late, wall, missed, run = timing
        r, c = self.rec, self._hcol
        r[c["t"]], r[c["tick"]], r[c["wall"]], r[c["late_us"]] = t, k, wall, late * 1e6
        r[c["compute_us"]], r[c["missed"]], r[c["miss_run"]], r[c["fault"]] = 0.0, missed, run, self.fault_code
        r[c["paused"]], r[c["hold"]] = float(paused), float(hold)

    @cached_property
    def _hcol(self) -> dict[str, int]:
        return {name: self.layout.index(name) for name, _ in HEADER_COLUMNS}

    def after_warm_up(self) -> None:
        """Undo what warm-up ticks at t = 0 with dt = 0 leave behind: they move no plant and no
        law state, but the first tick's rate limit allows one period of change, so the held
        torques and the rate limiters start again from zero; their events are dropped, but for
        a fault: a device error latched while the worker was starting (an Omni that fails in
        its first frames) is reported like any other."""
        for sf in self.fast_parts()[1]:
            sf.zero()
        self.zero()
        self.events[:] = [e for e in self.events if isinstance(e, msg.Fault)]
        self._argv = None

    def advance_law_time(self, dt: float) -> float:
        """Count the ticks of law time a tick dt [s] after the previous one adds (none while
        paused); returns the law's dt [s] (0 while paused)."""
        if self.paused:
            return 0.0
        T = 1.0 / self.spec.rate
        steps = round(dt / T)
        self.n_law += steps
        self.t_law = self.n_law * T
        return dt

    def rate_dt(self, dt: float) -> float:
        """The time the torque rate limit allows for at a tick dt [s] after the previous one:
        dt, and one period on the first tick (dt = 0), so the torque ramps from the very first
        tick at the limit's slope instead of staying zero for a tick."""
        return dt if dt > 0.0 else 1.0 / self.spec.rate

    def fault(self, key: str, message: str) -> None:
        if key not in self.faults:
            self.faults[key] = message
            self.events.append(msg.Fault(fault=key, message=message))

    @property
    def fault_code(self) -> int:
        return sum(FAULT_BITS.get(k.split(":")[0], 8) for k in self.faults)

    @cached_property
    def layout(self) -> Layout:
        """The record's named columns (fixed once the experiment is built)."""
        return Layout(self.columns)

    def names(self) -> list[str]:
        return self.layout.names()

    def offsets(self) -> dict[str, int]:
        return {name: self.layout.slice(name).start for name, _ in self.columns}

    @property
    def width(self) -> int:
        return self.layout.width

    # -- commands ------------------------------------------------------------------------
    def command(self, cmd: msg.Command | dict[str, Any], now: float) -> None:
        """Apply a command (a :mod:`server.realtime.messages` model, or its dict) between two ticks at
        time ``now`` [s]. A command that does not fit this experiment raises ValueError and
        changes nothing."""
        if isinstance(cmd, dict):
            cmd = msg.COMMAND.validate_python(cmd)
        if isinstance(cmd, msg.Pause):
            self.paused = True
            self._freeze(True)
        elif isinstance(cmd, msg.Resume):
            self.paused = False
            self._freeze(False)
        elif isinstance(cmd, msg.Stop):
            self.stop_requested = True
        elif isinstance(cmd, msg.ResetFault):
            for d in self.devices():
                d.clear_faults()
            self.faults.clear()
        elif isinstance(cmd, msg.SetGains):
            self.set_gains({k: (list(v) if isinstance(v, tuple) else v) for k, v in cmd.values.items()})
        elif isinstance(cmd, msg.WallAdd | msg.WallUpdate | msg.WallRemove):
            self.walls(cmd)
        elif isinstance(cmd, msg.OperatorTarget):
            self.operator_target(np.asarray(cmd.target, float))
        else:  # pragma: no cover - the union is closed
            raise ValueError(f"unknown command {cmd!r}")

    def _freeze(self, on: bool) -> None:
        for d in self.devices():
            if isinstance(d, SimDevice):
                d.frozen = on

    def devices(self) -> list[Device]:
        raise NotImplementedError

    def set_gains(self, values: dict[str, Any]) -> None:
        self.law = self.law.with_gains(values)  # validated again; all at once, between ticks

    def walls(self, cmd: msg.WallAdd | msg.WallUpdate | msg.WallRemove) -> None:
        raise msg.CommandError("this experiment has no environment")

    def operator_target(self, target: Array) -> None:
        raise msg.CommandError("this experiment has no operator coupling")

    def close(self) -> None:
        for d in self.devices():
            try:
                d.close()
            except Exception:
                pass

    def zero(self) -> None:
        for d in self.devices():
            d.write(np.zeros(d.robot.n))

    def _safety(self, robot: Any, device: Device, tau_max: Any = None) -> Safety:
        """Saturation, rate limit and, for the Omni, its end-effector force limit. The force
        limit models the real device's motors: by default it applies to the Omni device, not
        to a simulated Omni (whose thesis model (2.51) needs more continuous force than the
        device's 0.88 N to hold itself up in parts of the workspace: ch5-robust asks 1.6 N)."""
        tmax = np.asarray(robot.limits.tau_max if tau_max is None else tau_max, float)
        rate = self.spec.torque_rate if self.spec.torque_rate is not None else tmax / 0.02
        on = self.spec.force_limit if self.spec.force_limit is not None else not isinstance(device, SimDevice)
        flim = ForceLimit() if robot.name == "omni" and on else None
        return Safety(tmax, rate, flim, robot.jacobian if flim else None)


