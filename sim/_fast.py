"""Compiled closed loop for the compiled laws (controllers.law_kernels) on the closed-form robots.

The whole run (trajectory, law, plant, saturation, hard stops, recording) stays in compiled
code; it is the same computation as ``sim.simulator.simulate`` without Python per stage.
Measurement noise and quantisation are not supported here (the Python path has them).
"""

from __future__ import annotations

import numba as nb
import numpy as np

from controllers import law_kernels as L
from controllers import traj_kernels as TR
from robots import dispatch as D

from . import plant_kernels as _plant

_C3 = _plant._C3
_A3 = _plant._A3
_B3 = _plant._B3
_C4 = _plant._C4
_A4 = _plant._A4
_B4 = _plant._B4


@nb.njit(cache=True)
def _stage(model, Pp, fdp, law, Pl, G, cfg, S, lim, tk, R, t, y, n, nz, sat, tau_max, qmin, qmax, stop):
    q = y[:n]  # views: the law and the plant read the state, never write it
    qd = y[n : 2 * n]
    z = y[2 * n :]
    ref = TR.traj_eval(tk, R, t)
    tau, zdot, diag = L.law_eval(law, model, Pl, t, q, qd, ref, z, G, cfg, S, lim)
    applied = tau
    if sat:
        applied = tau.copy()
        for i in range(n):
            applied[i] = min(max(applied[i], -tau_max[i]), tau_max[i])
    qdd = _plant.stop_torque_and_accel(model, Pp, fdp, q, qd, applied, qmin, qmax, stop)
    dy = np.empty(2 * n + nz)
    dy[:n] = qd
    dy[n : 2 * n] = qdd
    dy[2 * n :] = zdot
    return dy, tau, applied, diag, ref[0]


# The template of sim/generated/units.py's run__* (copies with the ids set, teletune/units.py): after an
# edit, run `python -m teletune.units` (tests/test_units.py checks that they are current).
@nb.njit(cache=True)
def run(model, Pp, fdp, law, Pl, G, cfg, S, lim, tk, R, y0, dt, nsteps, method, sampled, sub,
        sat, tau_max, qmin, qmax, stop, ndiag, every):
    """Integrate and record. Continuous (sampled = 0): y = [q, qd, z] with the law at every
    stage of ODE3 (method 0) or RK4 (1). Sampled (1): the law every ``sub`` steps with torque
    held and z advanced by forward Euler. Returns (t, q, qd, tau, tau_cmd, z, diag, x_d, x,
    status, fail_time,
    fail_index): status 0 ok, 1 non-finite torque, 2 non-finite state."""
    n = qmin.shape[0]
    nz = y0.shape[0] - 2 * n
    m = int(R[0])
    if method == 0:
        C, A, B = _C3, _A3, _B3
    else:
        C, A, B = _C4, _A4, _B4
    s = B.shape[0]
    nrec = nsteps // (sub * every) + 1 if sampled == 1 else nsteps // every + 1
    T = np.empty(nrec)
    Q = np.empty((nrec, n))
    QD = np.empty((nrec, n))
    TAU = np.empty((nrec, n))
    TAUC = np.empty((nrec, n))
    Z = np.empty((nrec, nz))
    DG = np.empty((nrec, ndiag))
    REF = np.empty((nrec, m))
    X = np.empty((nrec, D.fk(model, y0[:n].copy(), Pp).shape[0]))  # the task space (m may be the joints' n)
    y = y0.copy()
    K = np.empty((s, 2 * n + nz))
    yi = np.empty(2 * n + nz)
    k = 0
    status = 0
    fail_t = 0.0
    fail_i = -1
    if sampled == 0:
        for i in range(nsteps + 1):
            t = i * dt
            dy0, tau, applied, diag, xd = _stage(model, Pp, fdp, law, Pl, G, cfg, S, lim, tk, R, t, y, n, nz, sat, tau_max, qmin, qmax, stop)
            for j in range(n):
                if not np.isfinite(tau[j]):
                    return T[:k], Q[:k], QD[:k], TAU[:k], TAUC[:k], Z[:k], DG[:k], REF[:k], X[:k], 1, t, j
            if i % every == 0 and k < nrec:
                T[k] = t
                Q[k] = y[:n]
                QD[k] = y[n : 2 * n]
                TAU[k] = applied
                TAUC[k] = tau
                Z[k] = y[2 * n :]
                DG[k] = diag
                REF[k] = xd
                X[k] = D.fk(model, y[:n], Pp)
                k += 1
            if i == nsteps:
                break
            K[0] = dy0
            ny = 2 * n + nz
            for st in range(1, s):
                for r in range(ny):
                    acc = y[r]
                    for j in range(st):
                        acc += dt * A[st, j] * K[j, r]
                    yi[r] = acc
                K[st] = _stage(model, Pp, fdp, law, Pl, G, cfg, S, lim, tk, R, t + C[st] * dt, yi, n, nz, sat, tau_max, qmin, qmax, stop)[0]
            for r in range(ny):
                acc = 0.0
                for st in range(s):
                    acc += B[st] * K[st, r]
                y[r] += dt * acc
            for j in range(2 * n + nz):
                if not np.isfinite(y[j]):
                    return T[:k], Q[:k], QD[:k], TAU[:k], TAUC[:k], Z[:k], DG[:k], REF[:k], X[:k], 2, t + dt, j
    else:
        info = np.full(1, -1, dtype=np.int64)
        nsamp = nsteps // sub
        yp = y[: 2 * n].copy()
        z = y[2 * n :].copy()
        qv = yp[:n]  # views of the plant state, advanced in place
        qdv = yp[n:]
        for kk in range(nsamp + 1):
            t = kk * sub * dt
            ref = TR.traj_eval(tk, R, t)
            tau, zdot, diag = L.law_eval(law, model, Pl, t, qv, qdv, ref, z, G, cfg, S, lim)
            for j in range(n):
                if not np.isfinite(tau[j]):
                    return T[:k], Q[:k], QD[:k], TAU[:k], TAUC[:k], Z[:k], DG[:k], REF[:k], X[:k], 1, t, j
            applied = tau
            if sat:
                applied = tau.copy()
                for j in range(n):
                    applied[j] = min(max(applied[j], -tau_max[j]), tau_max[j])
            if kk % every == 0 and k < nrec:
                T[k] = t
                for j in range(n):  # element loops: no row views to count references of
                    Q[k, j] = yp[j]
                    QD[k, j] = yp[n + j]
                    TAU[k, j] = applied[j]
                    TAUC[k, j] = tau[j]
                Z[k] = z
                DG[k] = diag
                REF[k] = ref[0]
                X[k] = D.fk(model, qv, Pp)
                k += 1
            if kk == nsamp:
                break
            st = _plant.plant_steps(model, Pp, fdp, yp, applied, dt, sub, method, qmin, qmax, stop, info)
            if st != 0:
                return T[:k], Q[:k], QD[:k], TAU[:k], TAUC[:k], Z[:k], DG[:k], REF[:k], X[:k], 2, t + st * dt, info[0]
            for j in range(nz):  # forward Euler of the law's state over the sample
                z[j] += sub * dt * zdot[j]
    return T[:k], Q[:k], QD[:k], TAU[:k], TAUC[:k], Z[:k], DG[:k], REF[:k], X[:k], status, fail_t, fail_i
