"""The worker's side of the compiled loop (:mod:`server.realtime._fast_loop`): its state
arrays, synced with the Python loop and the experiment at every entry and return, and the
call of the experiment's generated unit (:mod:`server.realtime.generated.units`). Loaded by the worker
process only when it runs a compiled loop."""

from __future__ import annotations

from typing import Any

import numpy as np

from . import telemetry
from ._fast_loop import (
    LF_BUSY,
    LF_FL1,
    LF_FL2,
    LF_HB,
    LF_HBTIMEOUT,
    LF_LATE,
    LF_MAT,
    LF_NOW,
    LF_SLT,
    LF_T,
    LF_TLAW,
    LI_K,
    LI_LATE,
    LI_MISSED,
    LI_MISSLIMIT,
    LI_NLAW,
    LI_NTICKS,
    LI_PARENT,
    LI_PREVK,
    LI_SPIN,
    LI_STATUS,
    LI_T0,
    LI_TAKEN,
    LI_WAKE,
    LI_WK,
    LI_WMISSED,
    R_COMMANDS,
    R_END,
    R_HANDOVER,
    R_PARENT,
    R_STATUS,
    R_STOP,
)
from ._fast_tick import SC_SIZE


class CompiledLoop:
    """The state arrays of :func:`server.realtime._fast_loop.run` and their sync with the worker's Python loop."""

    def __init__(self, clock: Any, ring: telemetry.Ring, n_ticks: int | None, parent_pid: int, miss_limit: int):
        self.clock, self.ring = clock, ring
        self.li = np.zeros(15, dtype=np.int64)
        self.lf = np.zeros(19)
        self.sc = np.zeros(SC_SIZE)
        self.buf = np.zeros(2, dtype=np.int64)
        li = self.li
        li[LI_NTICKS] = -1 if n_ticks is None else n_ticks
        li[LI_PARENT], li[LI_MISSLIMIT] = parent_pid, miss_limit
        li[LI_SPIN], li[LI_LATE] = clock.spin_ns, clock.late_limit_ns
        self.lf[LF_T] = clock.T

    def warm_up(self, exp: Any, state: Any) -> None:
        """Load the compiled loop for this experiment's argument types without running a tick
        (a parent pid that cannot match returns at once)."""
        pid = int(self.li[LI_PARENT])
        self.li[LI_PARENT] = -1
        try:
            self.run(exp, state)
        finally:
            self.li[LI_PARENT] = pid

    def run(self, exp: Any, state: Any) -> int:
        """Run compiled ticks from the Python loop's ``state`` (prev_k, missed_total,
        busy_prev, taken) until Python must act; returns the reason and updates ``state``,
        the clock, the experiment and ``state.wake`` (a server.realtime.rt.Wake, for R_HANDOVER/R_STATUS/R_COMMANDS)."""
        from .rt import Wake

        li, lf = self.li, self.lf
        devs, safes = exp.fast_parts()
        devs = [*devs, None][:2]
        fls = [s.force_limit for s in safes] + [None]
        li[LI_T0], li[LI_K], li[LI_PREVK] = self.clock.t0_ns, self.clock.k, state.prev_k
        li[LI_MISSED], li[LI_TAKEN] = state.missed_total, state.taken
        lf[LF_TLAW], li[LI_NLAW] = exp.t_law, exp.n_law
        lf[LF_MAT], lf[LF_SLT] = (d.t if d is not None else 0.0 for d in devs)
        lf[LF_HB] = exp.last_heartbeat
        lf[LF_HBTIMEOUT] = np.inf if exp.spec.heartbeat_timeout is None else exp.spec.heartbeat_timeout
        lf[LF_BUSY] = state.busy_prev
        for i, fl in ((LF_FL1, fls[0]), (LF_FL2, fls[1])):
            if fl is not None:
                lf[i : i + 5] = (1.0, fl.allowed, fl.peak, fl.continuous, fl.ramp_s)
            else:
                lf[i] = 0.0
        from .generated import units as _units

        args = exp.fast_args()
        fn = {"teleop_tick": _units.RUN_TELEOP, "arm_tick": _units.RUN_ARM}[exp.fast_kernel][exp.fast_ids]
        hcol = exp.layout.offsets(*telemetry.HEADER_NAMES)
        reason = int(fn(self.sc, args, exp.rec, hcol, self.ring.data, self.ring.header, li, lf, self.buf))
        self.clock.k = int(li[LI_K])
        state.prev_k, state.missed_total, state.busy_prev = int(li[LI_PREVK]), int(li[LI_MISSED]), float(lf[LF_BUSY])
        exp.t_law, exp.n_law = float(lf[LF_TLAW]), int(li[LI_NLAW])
        exp.last_heartbeat = float(lf[LF_HB])
        for d, slot in zip(devs, (LF_MAT, LF_SLT), strict=True):
            if d is not None:
                d.t = float(lf[slot])
        for i, fl in ((LF_FL1, fls[0]), (LF_FL2, fls[1])):
            if fl is not None:
                fl.allowed = float(lf[i + 1])
        k = int(li[LI_WK])
        state.wake = Wake(k, k * self.clock.T, float(lf[LF_NOW]), float(lf[LF_LATE]), int(li[LI_WMISSED]))
        state.wake_ns = int(li[LI_WAKE])
        state.status = int(li[LI_STATUS])
        li[LI_STATUS] = 0
        return reason


__all__ = ["R_COMMANDS", "R_END", "R_HANDOVER", "R_PARENT", "R_STATUS", "R_STOP", "CompiledLoop"]
