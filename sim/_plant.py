"""Compiled plant integration for robots with kernels (held torque between samples).

One plant step costs a few microseconds here, against tens of microseconds for the same step
through Python. The robot is named by its model id
(``robots._dispatch``), so the functions are cached on disk and cheap to call from Python.
"""

from __future__ import annotations

import numba as nb
import numpy as np
from numba import types as nt

from robots import _dispatch as D

_V = nt.float64[::1]
_I = nt.int64

# Butcher tableaux (same as sim.integrators.TABLEAUX), as module constants numba can read.
_C3 = np.array([0.0, 0.5, 0.75])
_A3 = np.array([[0.0, 0.0, 0.0], [0.5, 0.0, 0.0], [0.0, 0.75, 0.0]])
_B3 = np.array([2.0 / 9.0, 1.0 / 3.0, 4.0 / 9.0])
_C4 = np.array([0.0, 0.5, 0.5, 1.0])
_A4 = np.array([[0.0, 0.0, 0.0, 0.0], [0.5, 0.0, 0.0, 0.0], [0.0, 0.5, 0.0, 0.0], [0.0, 0.0, 1.0, 0.0]])
_B4 = np.array([1.0, 2.0, 2.0, 1.0]) / 6.0


@nb.njit(nt.float64(nt.float64, nt.float64, nt.float64, nt.float64, nt.float64), cache=True)
def stop_torque(pen, qd, k, b, delta):
    """Hard-stop torque for a penetration pen >= 0 [rad] into a stop, with qd [rad/s] the rate
    in the direction of penetration: -(k pen^2/(pen + delta) + b qd pen/(pen + delta)) with the
    damper only while moving further in.

    The spring is progressive (a bumper): its force and stiffness start at zero on contact and
    tend to k (pen - delta) for pen >> delta, so the force is C^1 across contact and the
    fixed-step integrators keep their accuracy through impacts. Its potential is
    k (pen^2/2 - delta pen + delta^2 ln(1 + pen/delta)).
    """
    w = pen / (pen + delta)
    t = k * pen * w
    if qd > 0.0:
        t += b * qd * w
    return -t


@nb.njit(_V(_I, _V, _V, _V, _V, _V, _V, _V, _V), cache=True)
def stop_torque_and_accel(model, P, fd, q, qd, tau, qmin, qmax, stop):
    """Joint acceleration with hard stops, shape (n,) [rad/s^2].

    stop = [k, b, delta]: stiffness [N m/rad], damping [N m s/rad], transition [rad] of
    :func:`stop_torque`; k = 0 disables the stops.
    """
    t = tau.copy()
    k, b, delta = stop[0], stop[1], stop[2]
    if k > 0.0:
        for i in range(q.shape[0]):
            if q[i] > qmax[i]:
                t[i] += stop_torque(q[i] - qmax[i], qd[i], k, b, delta)
            elif q[i] < qmin[i]:
                t[i] -= stop_torque(qmin[i] - q[i], -qd[i], k, b, delta)
    return D.forward_dynamics(model, q, qd, t, P, fd)


@nb.njit(_I(_I, _V, _V, _V, _V, nt.float64, _I, _I, _V, _V, _V, nt.int64[::1]), cache=True)
def plant_steps(model, P, fd, y, tau, h, nsub, method, qmin, qmax, stop, info):
    """Advance y = [q, qd] (shape (2n,), in place) by nsub steps of size h [s] with torque tau
    held. method 0 = ODE3, 1 = RK4. Returns 0, or the 1-based step at which the state stopped
    being finite (or M stopped being positive-definite); y then holds the last finite state and
    info[0] the index (0..2n-1) of the first non-finite entry of the new state."""
    n = tau.shape[0]
    if method == 0:
        _C, A, B = _C3, _A3, _B3
    else:
        _C, A, B = _C4, _A4, _B4
    s = B.shape[0]
    kq = np.empty((s, n))
    kv = np.empty((s, n))
    yi = np.empty(2 * n)
    for step in range(nsub):
        for i in range(s):
            for r in range(2 * n):
                yi[r] = y[r]
            for j in range(i):
                a = A[i, j]
                if a != 0.0:
                    for r in range(n):
                        yi[r] += h * a * kq[j, r]
                        yi[n + r] += h * a * kv[j, r]
            acc = stop_torque_and_accel(model, P, fd, yi[:n].copy(), yi[n:].copy(), tau, qmin, qmax, stop)
            for r in range(n):
                kq[i, r] = yi[n + r]
                kv[i, r] = acc[r]
        ok = True
        new = y.copy()
        for r in range(n):
            dq = 0.0
            dv = 0.0
            for i in range(s):
                dq += B[i] * kq[i, r]
                dv += B[i] * kv[i, r]
            new[r] = y[r] + h * dq
            new[n + r] = y[n + r] + h * dv
            if ok and not np.isfinite(new[r]):
                ok = False
                info[0] = r
            if ok and not np.isfinite(new[n + r]):
                ok = False
                info[0] = n + r
        if not ok:
            return step + 1
        for r in range(2 * n):
            y[r] = new[r]
    return 0
