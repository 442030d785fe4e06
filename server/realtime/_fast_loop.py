"""The realtime loop in compiled code, for the compiled ticks of ``server.realtime._fast_tick``.

:func:`run` (teleoperation) and :func:`run_arm` (one arm) repeat, without returning to
Python: the compiled clock's wait (:func:`server.realtime._rtclock.wait`), the compiled tick
(:func:`server.realtime._fast_tick.teleop_tick` or ``arm_tick``), the Omni force limits' update, the loop-timing columns and the telemetry write into the
shared ring. So from the wake to the torque written, and from there to the record published,
no interpreter runs, and between ticks the caches hold only the loop.

It returns to Python (``R_*``) when Python has to act:

* ``R_COMMANDS``: after a tick was written, the parent has sent commands the worker has not
  taken (``header[telemetry.SENT]`` > taken);
* ``R_STATUS``: a tick's law or plant output was not finite; its record is in ``rec`` but not
  written, the caller latches the fault, sets the fault column and writes it;
* ``R_HANDOVER``: the wake is for a tick Python must run (a heartbeat lost: the position hold;
  too many ticks missed in a row: the fault); the wake is in ``li``/``lf``;
* ``R_PARENT``: the parent process is gone; ``R_END``: the run's last deadline has passed;
* ``R_STOP``: the parent asked for a stop through the ring's header (``header[telemetry.STOP]``,
  read at every wake before the tick): the tick does not run, the caller zeroes the torque.

It releases the GIL: the worker's other threads (the event queue's feeder, which delivers
"started" and the faults to the parent) run while the loop sleeps.

The loop's state lives in two arrays (slots ``LI_*`` and ``LF_*``) that the caller syncs with
the Python loop and the experiment at every entry and return
(:class:`server.realtime.compiled_loop.CompiledLoop`, which calls the generated units).
"""

from __future__ import annotations

import numba as nb
import numpy as np

from . import _rtclock, telemetry
from ._fast_tick import (
    SC_ALLOWED1,
    SC_ALLOWED2,
    SC_DT,
    SC_RATE_DT,
    SC_SPAN1,
    SC_SPAN2,
    SC_TL,
    arm_tick,
    teleop_tick,
)

R_END, R_COMMANDS, R_STATUS, R_HANDOVER, R_PARENT, R_STOP = range(6)

# int64 state: clock origin [ns], last deadline index, last executed tick, missed total, number
# of ticks (-1: no end), commands taken, parent pid, miss limit, wake (k, missed, time [ns]),
# status, spin [ns], late limit [ns], law time in periods (server.realtime.experiment_base: t_law = n_law T)
(LI_T0, LI_K, LI_PREVK, LI_MISSED, LI_NTICKS, LI_TAKEN, LI_PARENT, LI_MISSLIMIT, LI_WK, LI_WMISSED,
 LI_WAKE, LI_STATUS, LI_SPIN, LI_LATE, LI_NLAW) = range(15)
# float64 state: period [s], law time [s], master and slave plant times [s], last heartbeat and
# its timeout [s] (inf: none), previous tick's busy time [us], wake (time since t0, lateness) [s],
# then per arm: force limit on (0/1), allowed, peak, continuous [N] and ramp [s]
(LF_T, LF_TLAW, LF_MAT, LF_SLT, LF_HB, LF_HBTIMEOUT, LF_BUSY, LF_NOW, LF_LATE) = range(9)
LF_FL1, LF_FL2 = 9, 14
#: the loop's columns in the order of ``hcol``, the offsets the caller takes from the
#: experiment's layout (server.realtime.telemetry.HEADER_NAMES)
(HC_T, HC_TICK, HC_WALL, HC_LATE, HC_COMPUTE, HC_MISSED, HC_RUN, HC_FAULT, HC_PAUSED, HC_HOLD,
 HC_BUSY) = range(len(telemetry.HEADER_NAMES))


@nb.njit(cache=True)
def _force_limit(lf, i, f_cmd, dt):
    """server.realtime.safety.ForceLimit.update on the slots at i: [on, allowed, peak, continuous, ramp]."""
    if lf[i] < 0.5:
        return
    peak, cont = lf[i + 2], lf[i + 3]
    rate = (peak - cont) / lf[i + 4]
    if f_cmd > cont:
        lf[i + 1] = max(cont, lf[i + 1] - rate * dt)
    else:
        lf[i + 1] = min(peak, lf[i + 1] + rate * dt)


@nb.njit(cache=True)
def _wake(sc, header, li, lf, buf):
    """Wait for the next tick and prepare ``sc``: returns -1 to run the tick, or the R_* to return."""
    T = lf[LF_T]
    t0 = li[LI_T0]
    if _rtclock.parent_pid() != li[LI_PARENT]:
        return R_PARENT
    k, wake, missed = _rtclock.wait(t0, li[LI_K], T, li[LI_SPIN], li[LI_LATE], buf)
    li[LI_K] = k
    n = li[LI_NTICKS]
    if n >= 0 and k >= n:  # ticks 0 .. n - 1
        li[LI_MISSED] += n - 1 - li[LI_PREVK]  # deadlines skipped before the end
        return R_END
    li[LI_MISSED] += missed
    if header[telemetry.STOP] != 0:  # a stop request, past the command queue: no more ticks
        return R_STOP
    t = k * T
    now = (wake - t0) * 1e-9
    li[LI_WK], li[LI_WMISSED], li[LI_WAKE] = k, missed, wake
    lf[LF_NOW], lf[LF_LATE] = now, now - t
    hb = header[telemetry.HEARTBEAT]  # the parent's last heartbeat [ns], 0: none yet
    if hb > 0:
        lf[LF_HB] = max(lf[LF_HB], (hb - t0) * 1e-9)
    if missed > li[LI_MISSLIMIT] or (t - lf[LF_HB]) > lf[LF_HBTIMEOUT]:
        return R_HANDOVER
    prev = li[LI_PREVK]
    dt = (k - prev) * T if prev >= 0 else 0.0
    if prev >= 0:
        li[LI_NLAW] += k - prev
    lf[LF_TLAW] = li[LI_NLAW] * T
    sc[SC_TL], sc[SC_DT], sc[SC_RATE_DT] = lf[LF_TLAW], dt, dt if dt > 0.0 else T
    sc[SC_SPAN1], sc[SC_SPAN2] = t - lf[LF_MAT], t - lf[LF_SLT]
    sc[SC_ALLOWED1] = lf[LF_FL1 + 1] if lf[LF_FL1] > 0.5 else np.inf
    sc[SC_ALLOWED2] = lf[LF_FL2 + 1] if lf[LF_FL2] > 0.5 else np.inf
    return -1


@nb.njit(cache=True)
def _publish(sc, rec, hcol, data, header, li, lf, buf, status, fm1, fm2):
    """After the tick: timing columns, force limits, the telemetry write; -1 to go on, or R_*."""
    compute = (_rtclock.now_ns(buf) - li[LI_WAKE]) * 1e-3  # wake to torque written [us]
    k = li[LI_WK]
    t = k * lf[LF_T]
    dt = sc[SC_DT]
    lf[LF_MAT], lf[LF_SLT] = max(lf[LF_MAT], t), max(lf[LF_SLT], t)
    if np.isfinite(fm1):  # nan: no update (a single arm's fault tick, as its Python tick)
        _force_limit(lf, LF_FL1, fm1, dt)
    if np.isfinite(fm2):
        _force_limit(lf, LF_FL2, fm2, dt)
    # the loop's columns, at the offsets the experiment's layout gives (HC_*)
    rec[hcol[HC_T]], rec[hcol[HC_TICK]], rec[hcol[HC_WALL]], rec[hcol[HC_LATE]] = t, k, lf[LF_NOW], lf[LF_LATE] * 1e6
    rec[hcol[HC_COMPUTE]], rec[hcol[HC_MISSED]], rec[hcol[HC_RUN]] = compute, li[LI_MISSED], li[LI_WMISSED]
    rec[hcol[HC_FAULT]], rec[hcol[HC_PAUSED]], rec[hcol[HC_HOLD]], rec[hcol[HC_BUSY]] = 0.0, 0.0, 0.0, lf[LF_BUSY]
    li[LI_PREVK] = k
    if status != 0:
        li[LI_STATUS] = status
        return R_STATUS
    # telemetry.Writer.write: the row, then the count. The external call between them
    # (clock_gettime may read any memory the caller can reach) keeps the compiler from
    # publishing the count before the row; x86 keeps the stores in order.
    cap = data.shape[0]
    c = header[telemetry.COUNT]
    slot = c % cap
    for j in range(data.shape[1]):
        data[slot, j] = rec[j]
    end = _rtclock.now_ns(buf)
    header[telemetry.COUNT] = c + 1
    lf[LF_BUSY] = (end - li[LI_WAKE]) * 1e-3
    if header[telemetry.SENT] != li[LI_TAKEN]:
        return R_COMMANDS
    return -1


# One loop per kernel, alike but for the tick they call: a loop that took its tick as an
# argument would not be served from numba's cache (it compiled anew in every process). Each
# unit of server.realtime.generated.units is a copy of one of them with its ids set, calling its own unit's tick.
# The tick's structures are passed one by one, not as ``*args``: numba types a call with a
# starred tuple with every literal argument made plain (int64), so the tick behind the loop
# was compiled a second time with run-time ids, every law on every robot compiled in (about
# half of a cold realtime start: benchmarks/compile_cost.py).


# The template of server/realtime/generated/units.py's run_teleop__* (copies with the ids set, teletune/units.py): after an
# edit, run `python -m teletune.units` (tests/test_units.py checks that they are current).
@nb.njit(cache=True, nogil=True)
def run(m1, m2, sc, args, rec, hcol, data, header, li, lf, buf):
    """The loop for :func:`server.realtime._fast_tick.teleop_tick` (models m1, m2)."""
    while True:
        r = _wake(sc, header, li, lf, buf)
        if r >= 0:
            return r
        status, fm1, fm2 = teleop_tick(m1, m2, sc, args[0], args[1], args[2], args[3], args[4], args[5], args[6],
                                        args[7], args[8])
        r = _publish(sc, rec, hcol, data, header, li, lf, buf, status, fm1, fm2)
        if r >= 0:
            return r


# The template of server/realtime/generated/units.py's run_arm__* (copies with the ids set, teletune/units.py): after an
# edit, run `python -m teletune.units` (tests/test_units.py checks that they are current).
@nb.njit(cache=True, nogil=True)
def run_arm(law_id, m, sc, args, rec, hcol, data, header, li, lf, buf):
    """The loop for :func:`server.realtime._fast_tick.arm_tick` (law law_id on model m)."""
    while True:
        r = _wake(sc, header, li, lf, buf)
        if r >= 0:
            return r
        status, fm1, fm2 = arm_tick(law_id, m, sc, args[0], args[1], args[2], args[3], args[4], args[5])
        r = _publish(sc, rec, hcol, data, header, li, lf, buf, status, fm1, fm2)
        if r >= 0:
            return r
