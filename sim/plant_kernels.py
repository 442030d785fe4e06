"""Compiled plant integration for robots with kernels (held torque between samples).

One plant step costs a few microseconds here, against tens of microseconds for the same step
through Python. The robot is named by its model id
(``robots.dispatch``), so the functions are cached on disk and cheap to call from Python.
"""

from __future__ import annotations

import numba as nb
import numpy as np

from robots import dispatch as D

from .integrators import TABLEAUX

# the Butcher tableaux of sim.integrators (their one home), as module constants numba reads when
# it compiles (their values are frozen into the compiled code: sim/integrators.py is therefore
# part of the kernel cache's key, robots/_cache.py)
_C3, _A3, _B3 = TABLEAUX["ode3"]
_C4, _A4, _B4 = TABLEAUX["rk4"]


@nb.njit(cache=True)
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


@nb.njit(cache=True)
def stop_torque_and_accel(model, P, fd, q, qd, tau, qmin, qmax, stop):
    """Joint acceleration with hard stops, shape (n,) [rad/s^2].

    stop = [k, b, delta]: stiffness [N m/rad], damping [N m s/rad], transition [rad] of
    :func:`stop_torque`; k = 0 disables the stops.
    """
    t = tau  # copied only when a stop adds torque (tau is the caller's)
    copied = False
    k, b, delta = stop[0], stop[1], stop[2]
    if k > 0.0:
        for i in range(q.shape[0]):
            if q[i] > qmax[i] or q[i] < qmin[i]:
                if not copied:
                    t = tau.copy()
                    copied = True
                if q[i] > qmax[i]:
                    t[i] += stop_torque(q[i] - qmax[i], qd[i], k, b, delta)
                else:
                    t[i] -= stop_torque(qmin[i] - q[i], -qd[i], k, b, delta)
    return D.forward_dynamics(model, q, qd, t, P, fd)


# ---- task-space elements at the plant step (walls (8.25)-(8.26), the operator's coupling) ----
#: element kinds: half-space wall, box wall, spring-damper coupling to a target
HALF_SPACE, BOX, COUPLING = 1, 2, 3
#: row layout: [kind, enabled, armed, K, D, a0, a1, a2, b0, b1, b2, port]
#: half-space: a = point on the surface, b = outward unit normal; box: a = centre, b = half
#: extents; coupling: a = target. port 0 = environment, 1 = operator (energy bookkeeping).
ELEM_COLS = 12


@nb.njit(cache=True)
def elements_force(x, xd, W, update):
    """Task-space forces [N] of the elements W (k, ELEM_COLS) at (x, xd) [m, m/s], summed per
    port: f (2, m). Walls push along their outward normal on penetration only and never pull
    (8.25); a wall arms (W[i, 2] = 1) once x is outside it, and only an armed, enabled wall
    pushes. ``update`` = 1 lets this call arm walls (at accepted states, not at RK stages)."""
    m = x.shape[0]
    f = np.zeros((2, m))
    for i in range(W.shape[0]):
        kind = int(W[i, 0])
        port = int(W[i, 11])
        if kind == COUPLING:
            if W[i, 1] > 0.5:
                for r in range(m):
                    f[port, r] += W[i, 3] * (W[i, 5 + r] - x[r]) - W[i, 4] * xd[r]
            continue
        p = 0.0
        nrm = np.zeros(m)
        if kind == HALF_SPACE:
            s = 0.0
            for r in range(m):
                s += (x[r] - W[i, 5 + r]) * W[i, 8 + r]
                nrm[r] = W[i, 8 + r]
            p = max(-s, 0.0)
        elif kind == BOX:
            inside = True
            best = 1e300
            kbest = 0
            for r in range(m):
                d = x[r] - W[i, 5 + r]
                gap = W[i, 8 + r] - abs(d)
                if gap <= 0.0:
                    inside = False
                if gap < best:
                    best = gap
                    kbest = r
            if inside:
                p = best
                nrm[kbest] = 1.0 if x[kbest] - W[i, 5 + kbest] >= 0.0 else -1.0
        if p <= 0.0:
            if update:
                W[i, 2] = 1.0
            continue
        if W[i, 1] < 0.5 or W[i, 2] < 0.5:
            continue
        pdot = 0.0
        for r in range(m):
            pdot -= xd[r] * nrm[r]
        mag = max(W[i, 3] * p + W[i, 4] * pdot, 0.0)  # (8.25), never pulls
        for r in range(m):
            f[port, r] += mag * nrm[r]
    return f


@nb.njit(cache=True)
def elements_torque(model, P, q, qd, W, update):
    """Joint torque J^T f (8.26) [N m] of all elements, the per-port task forces f (2, m) and
    the per-port power f . xdot [W]."""
    x = D.fk(model, q, P)
    J = D.jac(model, q, P)
    m, n = J.shape
    xd = np.zeros(m)
    for r in range(m):
        for c in range(n):
            xd[r] += J[r, c] * qd[c]
    f = elements_force(x, xd, W, update)
    tau = np.zeros(n)
    power = np.zeros(2)
    for port in range(2):
        for r in range(m):
            power[port] += f[port, r] * xd[r]
            for c in range(n):
                tau[c] += J[r, c] * f[port, r]
    return tau, f, power


@nb.njit(cache=True)
def plant_steps_elements(model, P, fd, y, tau, h, nsub, method, qmin, qmax, stop, info, W, acc):
    """:func:`plant_steps` with the task-space elements W evaluated at every solver stage, so
    walls and couplings act on the continuous plant, not held over a sample.

    acc (2,) accumulates [E_env, E_op] += the RK quadrature of the port powers f . xdot [J]
    over the steps (energy into the arm through that port). Walls arm at the accepted states."""
    n = tau.shape[0]
    if method == 0:
        _C, A, B = _C3, _A3, _B3
    else:
        _C, A, B = _C4, _A4, _B4
    s = B.shape[0]
    kq = np.empty((s, n))
    kv = np.empty((s, n))
    kp = np.empty((s, 2))
    yi = np.empty(2 * n)
    new = np.empty(2 * n)
    qi = yi[:n]  # views of the stage state (the kernels read them, never write)
    qdi = yi[n:]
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
            if W.shape[0] > 0:
                te, _, pw = elements_torque(model, P, qi, qdi, W, 1 if i == 0 else 0)
                acc_i = stop_torque_and_accel(model, P, fd, qi, qdi, tau + te, qmin, qmax, stop)
                kp[i, 0] = pw[0]
                kp[i, 1] = pw[1]
            else:
                acc_i = stop_torque_and_accel(model, P, fd, qi, qdi, tau, qmin, qmax, stop)
                kp[i, 0] = 0.0
                kp[i, 1] = 0.0
            for r in range(n):
                kq[i, r] = yi[n + r]
                kv[i, r] = acc_i[r]
        ok = True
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
        for i in range(s):
            acc[0] += h * B[i] * kp[i, 0]
            acc[1] += h * B[i] * kp[i, 1]
        for r in range(2 * n):
            y[r] = new[r]
    return 0


@nb.njit(cache=True)
def plant_steps(model, P, fd, y, tau, h, nsub, method, qmin, qmax, stop, info):
    """Advance y = [q, qd] (shape (2n,), in place) by nsub steps of size h [s] with torque tau
    held. method 0 = ODE3, 1 = RK4. Returns 0, or the 1-based step at which the state stopped
    being finite (or M stopped being positive-definite); y then holds the last finite state and
    info[0] the index (0..2n-1) of the first non-finite entry of the new state.
    (:func:`plant_steps_elements` with no elements.)"""
    return plant_steps_elements(model, P, fd, y, tau, h, nsub, method, qmin, qmax, stop, info,
                                np.zeros((0, ELEM_COLS)), np.zeros(2))
