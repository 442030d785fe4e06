"""Compiled clock primitives on CLOCK_MONOTONIC (the clock of ``time.monotonic_ns``).

libc's clock_gettime, clock_nanosleep and getppid are declared as numba external functions,
resolved by name in the process (libc is always loaded), so everything here is cached like
the rest of the compiled code: no compilation when a worker starts.

:func:`wait` is the deadline logic of :class:`server.realtime.rt.DeadlineClock` (the one
implementation, used by its ``wait`` and by the compiled loop of ``server.realtime._fast_loop``):
sleep to ``spin`` before the deadline on an absolute-time sleep, then spin; a wake more
than ``late_limit`` after its deadline misses that tick, and every deadline already past is
counted and skipped.

``wait`` releases the GIL, so the process's other threads (a queue's feeder thread, which
delivers the worker's messages) run while it sleeps.

Why compiled: a Python spin runs the interpreter for the whole spin and leaves the caches
and branch predictors trained on itself, so the tick after it runs about 3x slower.
"""

from __future__ import annotations

import numba as nb
from numba import types

CLOCK_MONOTONIC = 1
TIMER_ABSTIME = 1

_clock_gettime = types.ExternalFunction("clock_gettime", types.intc(types.intc, types.voidptr))
_clock_nanosleep = types.ExternalFunction("clock_nanosleep", types.intc(types.intc, types.intc, types.voidptr, types.voidptr))
_getppid = types.ExternalFunction("getppid", types.intc())


@nb.njit(cache=True)
def now_ns(buf):
    """Monotonic time [ns]; ``buf`` is an int64 (2,) scratch timespec."""
    _clock_gettime(CLOCK_MONOTONIC, buf.ctypes.data)
    return buf[0] * 1000000000 + buf[1]


@nb.njit(cache=True)
def sleep_until(t_ns, buf):
    """Absolute-time sleep to t_ns [ns] (returns early on a signal; callers re-check)."""
    buf[0] = t_ns // 1000000000
    buf[1] = t_ns % 1000000000
    _clock_nanosleep(CLOCK_MONOTONIC, TIMER_ABSTIME, buf.ctypes.data, 0)


@nb.njit(cache=True)
def parent_pid():
    return _getppid()


@nb.njit(cache=True)
def deadline_ns(t0_ns, k, T):
    return t0_ns + round(k * T * 1e9)


@nb.njit(cache=True, nogil=True)
def wait(t0_ns, k_last, T, spin_ns, late_limit_ns, buf):
    """Wait for the deadline after tick ``k_last``: returns (k, wake time [ns], missed), where k
    is the deadline index of the tick to run and ``missed`` the deadlines skipped before it."""
    missed = 0
    k = k_last + 1
    while True:
        d = deadline_ns(t0_ns, k, T)
        if d - now_ns(buf) > spin_ns:
            sleep_until(d - spin_ns, buf)
        now = now_ns(buf)
        while now < d:
            now = now_ns(buf)
        if now - d <= late_limit_ns:
            return k, now, missed
        # too late for this deadline: skip it, and every other one already past
        missed += 1
        k += 1
        now = now_ns(buf)
        while deadline_ns(t0_ns, k, T) + late_limit_ns < now:
            missed += 1
            k += 1
