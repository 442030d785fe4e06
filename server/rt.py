"""Realtime means of the OS, and the absolute-deadline loop clock.

:func:`realtime_setup` asks for SCHED_FIFO, a CPU and a small timer slack, and quietly keeps
going where the OS refuses (no privilege, no such CPU, not Linux): it returns what it got.

:class:`DeadlineClock` schedules tick k at t0 + k T on the monotonic clock. ``wait`` sleeps to
``spin`` before the deadline, then spins. A wake more than ``late_limit`` (0.1 T) after its
deadline misses that tick: the tick is not run (no control update, no sample), it is counted,
and the clock moves on to the next deadline. So the samples are always within 0.1 T of their
deadlines, and the number of samples equals the deadlines passed minus the missed ticks.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import dataclasses
import os
import time
from typing import Any

PR_SET_TIMERSLACK = 29
CLOCK_MONOTONIC = 1

_spin = None


def compiled_spin():
    """A spin-wait in compiled code, ``spin(deadline_ns, buf) -> now_ns``, on
    clock_gettime(CLOCK_MONOTONIC) (the clock of time.monotonic_ns). A Python spin loop
    runs the interpreter for the whole spin and leaves the caches and branch predictors
    trained on itself: the tick after it runs about 3x slower than with warm caches. The
    compiled loop is a few instructions. Compiled once per process (about 0.5 s; it calls
    libc through ctypes, which numba cannot cache); None where that is not possible."""
    global _spin
    if _spin is not None:
        return _spin
    try:
        import numba as nb
        import numpy as np

        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
        cg = libc.clock_gettime
        cg.argtypes = [ctypes.c_int, ctypes.c_void_p]
        cg.restype = ctypes.c_int

        @nb.njit
        def spin(deadline_ns, buf):  # pragma: no cover - compiled
            while True:
                cg(CLOCK_MONOTONIC, buf.ctypes.data)
                now = buf[0] * 1000000000 + buf[1]
                if now >= deadline_ns:
                    return now

        buf = np.zeros(2, dtype=np.int64)
        spin(0, buf)
        if abs(spin(0, buf) - time.monotonic_ns()) > 10_000_000:  # not the same clock: do not use it
            return None
        _spin = (spin, buf)
    except Exception:
        _spin = None
    return _spin


def realtime_setup(priority: int | None = 50, cpu: int | None = -1, timer_slack_ns: int = 1000) -> dict[str, Any]:
    """Apply what the OS allows; returns {"sched": ..., "cpu": ..., "timer_slack_ns": ...}.

    priority None keeps the normal scheduler; cpu -1 means the last CPU, None no pinning.
    """
    got: dict[str, Any] = {"sched": "other", "cpu": None, "timer_slack_ns": None}
    if priority is not None and hasattr(os, "sched_setscheduler"):
        try:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(int(priority)))
            got["sched"] = f"fifo:{priority}"
        except (PermissionError, OSError):
            pass
    if cpu is not None and hasattr(os, "sched_setaffinity"):
        try:
            cpus = sorted(os.sched_getaffinity(0))
            c = cpus[cpu] if -len(cpus) <= cpu < len(cpus) else None
            if c is not None:
                os.sched_setaffinity(0, {c})
                got["cpu"] = c
        except (OSError, IndexError):
            pass
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6", use_errno=True)
        if libc.prctl(PR_SET_TIMERSLACK, ctypes.c_ulong(timer_slack_ns), 0, 0, 0) == 0:
            got["timer_slack_ns"] = timer_slack_ns
    except (OSError, AttributeError):
        pass
    return got


@dataclasses.dataclass
class Wake:
    k: int  # deadline index of the tick to run
    deadline: float  # [s] since t0
    now: float  # [s] since t0, when the loop woke
    late: float  # now - deadline [s]
    missed: int  # deadlines missed just before this one (0 normally)


class DeadlineClock:
    """Absolute deadlines t0 + k T (time.monotonic_ns)."""

    def __init__(self, rate: float, spin: float = 2e-4, late_limit: float | None = None, compiled: bool = True):
        if not rate > 0:
            raise ValueError(f"rate must be > 0 [Hz], got {rate!r}")
        self.T = 1.0 / rate
        self.spin = min(spin, 0.5 * self.T)
        self.late_limit = 0.1 * self.T if late_limit is None else late_limit
        self.t0_ns = time.monotonic_ns()
        self.k = -1
        self._spin = compiled_spin() if compiled else None
        self.t0_ns = time.monotonic_ns()  # after the spin's compilation

    def now(self) -> float:
        return (time.monotonic_ns() - self.t0_ns) * 1e-9

    def restart(self) -> None:
        self.t0_ns = time.monotonic_ns()
        self.k = -1

    def wait(self) -> Wake:
        missed = 0
        k = self.k + 1
        while True:
            deadline = k * self.T
            remaining = deadline - self.now()
            if remaining > self.spin:
                time.sleep(remaining - self.spin)
            if self._spin is not None:
                fn, buf = self._spin
                now = (fn(self.t0_ns + round(deadline * 1e9), buf) - self.t0_ns) * 1e-9
            else:
                while self.now() < deadline:
                    pass
                now = self.now()
            late = now - deadline
            if late <= self.late_limit:
                self.k = k
                return Wake(k, deadline, now, late, missed)
            # too late for this deadline: skip it (and any others already past)
            missed += 1
            k += 1
            while k * self.T + self.late_limit < self.now():
                missed += 1
                k += 1
