"""Realtime means of the OS, and the absolute-deadline loop clock.

:func:`realtime_setup` asks for SCHED_FIFO, a CPU and a small timer slack, and quietly keeps
going where the OS refuses (no privilege, no such CPU, not Linux): it returns what it got.

:class:`DeadlineClock` schedules tick k at t0 + k T on the monotonic clock. ``wait`` sleeps to
``spin`` before the deadline, then spins (compiled: :mod:`server.realtime._rtclock`). A wake more than ``late_limit`` (0.1 T) after its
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

import numpy as np

from . import _rtclock
from .cpus import usable_cpus

PR_SET_TIMERSLACK = 29


def realtime_setup(priority: int | None = 50, cpu: int | None = -1, timer_slack_ns: int = 1000) -> dict[str, Any]:
    """Apply what the OS allows; returns {"sched": ..., "cpu": ..., "timer_slack_ns": ...}.

    priority None keeps the normal scheduler; cpu -1 means the last CPU, None no pinning. The
    CPU is picked among the server's CPUs (:func:`usable_cpus`), not the parent's current set:
    the parent moves itself off a worker's CPU (``WorkerHandle._leave_cpu``), and a second
    worker that inherited that narrowed set pinned itself to the parent's one CPU, beside the
    server and its other threads, with the worker's CPU left idle.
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
            for cpus in (usable_cpus(), sorted(os.sched_getaffinity(0))):
                c = cpus[cpu] if -len(cpus) <= cpu < len(cpus) else None
                if c is None:
                    continue
                try:
                    os.sched_setaffinity(0, {c})
                except OSError:  # not ours now (a cgroup changed): the current set's instead
                    continue
                got["cpu"] = c
                break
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
    """Absolute deadlines t0 + k T (time.monotonic_ns); the waiting is compiled
    (:func:`server.realtime._rtclock.wait`)."""

    def __init__(self, rate: float, spin: float = 2e-4, late_limit: float | None = None):
        if not rate > 0:
            raise ValueError(f"rate must be > 0 [Hz], got {rate!r}")
        self.T = 1.0 / rate
        self.spin = min(spin, 0.5 * self.T)
        self.late_limit = 0.1 * self.T if late_limit is None else late_limit
        self.spin_ns, self.late_limit_ns = round(self.spin * 1e9), round(self.late_limit * 1e9)
        self.buf = np.zeros(2, dtype=np.int64)
        _rtclock.wait(time.monotonic_ns(), -1, self.T, 0, 10**9, self.buf)  # load the compiled code
        self.t0_ns = time.monotonic_ns()
        self.k = -1

    def now(self) -> float:
        return (time.monotonic_ns() - self.t0_ns) * 1e-9

    def restart(self, lead: float | None = None) -> None:
        """Start the deadlines again: tick 0 is due ``lead`` [s] from now (default one period),
        so the caller's set-up before its first wait cannot make tick 0 late."""
        self.t0_ns = time.monotonic_ns() + round((self.T if lead is None else lead) * 1e9)
        self.k = -1

    def wait(self) -> Wake:
        k, now_ns, missed = _rtclock.wait(self.t0_ns, self.k, self.T, self.spin_ns, self.late_limit_ns, self.buf)
        self.k = k
        deadline = k * self.T
        now = (now_ns - self.t0_ns) * 1e-9
        return Wake(k, deadline, now, now - deadline, missed)
