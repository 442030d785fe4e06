"""One teleoperation tick in compiled code: the common case of :class:`server.experiment.TeleopExperiment`.

Two simulated arms, an ideal channel, the operator as joint sinusoids and/or a virtual
coupling whose target follows a compiled trajectory, optional slave sinusoids and force
observer: the same computation as ``TeleopExperiment.tick`` (which remains the general path
and the reference, tested equal), in one call. A Python tick of ~40 numpy operations costs
80 us with warm caches but 200-400 us in a loop that sleeps between ticks (cold caches);
this one costs a few tens of microseconds either way.

Returns status 0, or 1 when the law's torque was not finite (the devices then got zero
torque and the caller latches the fault), and the two end-effector force magnitudes that the
Omni's force limit needs.
"""

from __future__ import annotations

import numba as nb
import numpy as np

from controllers import _laws as L
from controllers import _teleop
from controllers import _traj as TR
from robots import _dispatch as D
from sim import _plant

from . import _safety

#: slots of the per-tick array ``sc``, the first argument of :func:`teleop_tick`
SC_TL, SC_DT, SC_SPAN1, SC_SPAN2, SC_ALLOWED1, SC_ALLOWED2 = range(6)


@nb.njit(cache=True)
def _read(model, P, fd, y, tau, qmin, qmax, stop, W, acc, span, max_step, info):
    if span <= 0.0:
        return 0
    k = max(1, int(np.ceil(span / max_step - 1e-9)))
    h = span / k
    if W.shape[0] > 0:
        return _plant.plant_steps_elements(model, P, fd, y, tau, h, k, 1, qmin, qmax, stop, info, W, acc)
    return _plant.plant_steps(model, P, fd, y, tau, h, k, 1, qmin, qmax, stop, info)


@nb.njit(cache=True)
def _sines(A, f, ph, t):
    out = np.empty(A.shape[0])
    for i in range(A.shape[0]):
        out[i] = A[i] * np.sin(2.0 * np.pi * f * t + ph[i])
    return out


@nb.njit(cache=True)
def _elements(model, P, q, qd, W, n, m):
    if W.shape[0] == 0:
        return np.zeros(n), np.zeros((2, m))
    tau, f, _ = _plant.elements_torque(model, P, q, qd, W.copy(), 0)
    return tau, f


@nb.njit(cache=True)
def teleop_tick(
    sc, max_step,
    m1, P1, fd1, y1, hold1, qmin1, qmax1, stop1, W1, acc1,
    m2, P2, fd2, y2, hold2, qmin2, qmax2, stop2, W2, acc2,
    op_on, opA, opf, opph, sl_on, slA, slf, slph,
    cp_traj, tk, R,
    Amap, xoff, G, cfg, Ssub, lim2,
    obs_on, Kf, Kl, w,
    tmax1, rate1, flim1, prev1,
    tmax2, rate2, flim2, prev2,
    e_joint, rec, off, info,
):
    # the per-tick values (SC_*): law time, dt, how far each plant must advance, the force
    # each arm may exert now (inf: no force limit)
    tl, dt, span1, span2, allowed1, allowed2 = sc[0], sc[1], sc[2], sc[3], sc[4], sc[5]
    n1 = hold1.shape[0]
    n2 = hold2.shape[0]
    k = Amap.shape[0]
    m2t = k  # the slave's task size equals the master's
    if cp_traj:
        x = TR.traj_eval(tk, R, tl)
        for r in range(k):
            W1[W1.shape[0] - 1, 5 + r] = x[0, r]
    s1 = _read(m1, P1, fd1, y1, hold1, qmin1, qmax1, stop1, W1, acc1, span1, max_step, info)
    s2 = _read(m2, P2, fd2, y2, hold2, qmin2, qmax2, stop2, W2, acc2, span2, max_step, info)
    q1 = y1[:n1].copy()
    d1 = y1[n1:].copy()
    q2 = y2[:n2].copy()
    d2 = y2[n2:].copy()
    tau_op = _sines(opA, opf, opph, tl) if op_on else np.zeros(n1)
    te1, f1 = _elements(m1, P1, q1, d1, W1, n1, k)
    te2, f2 = _elements(m2, P2, q2, d2, W2, n2, m2t)
    tf1 = np.empty(n1)
    if obs_on:
        ef = d1 - w[:n1]
        th = (Kf + 1.0) * (ef + w[n1 : 2 * n1]) + Kl * w[2 * n1 :]  # (8.24)
        M1 = D.mass(m1, q1, P1)
        for i in range(n1):
            s = 0.0
            for j in range(n1):
                s += M1[i, j] * th[j]
            tf1[i] = s
    else:
        for i in range(n1):
            tf1[i] = tau_op[i] + te1[i]
    tau_sl = _sines(slA, slf, slph, tl) if sl_on else np.zeros(n2)
    q = np.concatenate((q1, q2))
    qd = np.concatenate((d1, d2))
    tf = np.concatenate((tf1, te2 + tau_sl))
    tau_cmd, dg = _teleop.pd_eval(m1, P1, m2, P2, q, qd, tf, Amap, xoff, G, cfg, Ssub, lim2)
    status = 0
    for i in range(n1 + n2):
        if not np.isfinite(tau_cmd[i]):
            status = 1
    fm1 = 0.0
    fm2 = 0.0
    if status == 0:
        JT1 = np.ascontiguousarray(D.jac(m1, q1, P1).T) if flim1 else np.zeros((0, 0))
        JT2 = np.ascontiguousarray(D.jac(m2, q2, P2).T) if flim2 else np.zeros((0, 0))
        if JT1.shape[0] != JT1.shape[1]:
            JT1 = np.zeros((0, 0))
        if JT2.shape[0] != JT2.shape[1]:
            JT2 = np.zeros((0, 0))
        out1, fm1, _ = _safety.apply(tau_cmd[:n1].copy(), tmax1, prev1, rate1 * max(dt, 0.0), JT1, allowed1)
        out2, fm2, _ = _safety.apply(tau_cmd[n1:].copy(), tmax2, prev2, rate2 * max(dt, 0.0), JT2, allowed2)
    else:
        out1 = np.zeros(n1)
        out2 = np.zeros(n2)
    for i in range(n1):
        prev1[i] = out1[i]
        hold1[i] = out1[i] + tau_op[i]  # the modelled human's joint torque acts on the sim master
    for i in range(n2):
        prev2[i] = out2[i]
        hold2[i] = out2[i] + tau_sl[i]
    if obs_on:
        tau1 = out1
        ef = d1 - w[:n1]
        th = (Kf + 1.0) * (ef + w[n1 : 2 * n1]) + Kl * w[2 * n1 :]
        M1 = D.mass(m1, q1, P1)
        C1 = D.coriolis(m1, q1, d1, P1)
        G1 = D.gravity(m1, q1, P1)
        rhs = tau1 - G1
        for i in range(n1):
            s = fd1[i] * d1[i]
            for j in range(n1):
                s += C1[i, j] * d1[j]
            rhs[i] -= s
        model = np.linalg.solve(M1, rhs)  # (8.22): M^-1 (tau - C qd - G - F_d qd)
        for i in range(n1):
            w[i] += dt * (model[i] + th[i])
            w[n1 + i] += dt * ef[i]
            w[2 * n1 + i] += dt * np.tanh(ef[i])
    s = 0.0
    for i in range(n1):
        s += tau_op[i] * d1[i]
    e_joint[0] += s * dt
    s = 0.0
    for i in range(n2):
        s += tau_sl[i] * d2[i]
    e_joint[1] += s * dt
    # the record (offsets: q, qd, tau, tau_cmd, x, xE, xE_norm, g, f_env, f_op, tau_op, tau_f_hat, E_op, E_env)
    n = n1 + n2
    for i in range(n):
        rec[off[0] + i] = q[i]
        rec[off[1] + i] = qd[i]
        rec[off[3] + i] = tau_cmd[i]
    for i in range(n1):
        rec[off[2] + i] = out1[i]
    for i in range(n2):
        rec[off[2] + n1 + i] = out2[i]
    x1 = D.fk(m1, q1, P1)
    x2 = D.fk(m2, q2, P2)
    nrm = 0.0
    for r in range(k):
        rec[off[4] + r] = x1[r]
        rec[off[4] + k + r] = x2[r]
        xe = xoff[r] - x2[r]
        for c in range(k):
            xe += Amap[r, c] * x1[c]
        rec[off[5] + r] = xe
        nrm += xe * xe
        rec[off[8] + r] = f2[0, r]
        rec[off[9] + r] = f1[1, r]
    rec[off[6]] = np.sqrt(nrm)
    rec[off[7]] = dg[dg.shape[0] - 1]
    J1 = D.jac(m1, q1, P1)
    for i in range(n1):
        s = tau_op[i]
        for r in range(k):
            s += J1[r, i] * f1[1, r]
        rec[off[10] + i] = s
        rec[off[11] + i] = tf1[i]
    rec[off[12]] = acc1[1] + e_joint[0]
    rec[off[13]] = acc2[0] + e_joint[1]
    if s1 != 0 or s2 != 0:
        status = 2
    return status, fm1, fm2


@nb.njit(cache=True)
def arm_tick(
    sc, max_step,
    m, P, fd, y, hold, qmin, qmax, stop, W, acc,
    law, lm, Pl, G, cfg, S, lim, tk, R, z,
    tmax, rate, flim, prev,
    rec, off, info,
):
    """One tick of :class:`server.experiment.ArmExperiment` with a compiled law (Chapters 3-4,
    ``controllers._laws``) on a simulated arm: plant to now, trajectory, law, the state's
    forward-Euler step, safety, torque, record. The same computation as its Python tick
    (tested equal). ``sc`` as for :func:`teleop_tick` (the first arm's slots). Returns status
    (0, 1 law output not finite: zero torque, state kept; 2 plant not finite), the end-effector
    force magnitude for the force limit (nan: no update, as the Python tick on a fault) and 0."""
    tl, dt, span, allowed = sc[SC_TL], sc[SC_DT], sc[SC_SPAN1], sc[SC_ALLOWED1]
    n = hold.shape[0]
    s1 = _read(m, P, fd, y, hold, qmin, qmax, stop, W, acc, span, max_step, info)
    q = y[:n].copy()
    qd = y[n:].copy()
    ref = TR.traj_eval(tk, R, tl)
    tau_cmd, zdot, diag = L.law_eval(law, lm, Pl, tl, q, qd, ref, z, G, cfg, S, lim)
    status = 0
    for i in range(n):
        if not np.isfinite(tau_cmd[i]):
            status = 1
    for i in range(zdot.shape[0]):
        if not np.isfinite(zdot[i]):
            status = 1
    fm = np.nan
    if status == 0:
        for i in range(z.shape[0]):
            z[i] += dt * zdot[i]  # the law's state, forward Euler over the tick
        JT = np.ascontiguousarray(D.jac(m, q, P).T) if flim else np.zeros((0, 0))
        if JT.shape[0] != JT.shape[1]:
            JT = np.zeros((0, 0))
        out, fm, _ = _safety.apply(tau_cmd.copy(), tmax, prev, rate * max(dt, 0.0), JT, allowed)
    else:
        out = np.zeros(n)
    for i in range(n):
        prev[i] = out[i]
        hold[i] = out[i]
    # the record (offsets: q, qd, tau, tau_cmd, x, xd, z, diag)
    for i in range(n):
        rec[off[0] + i] = q[i]
        rec[off[1] + i] = qd[i]
        rec[off[2] + i] = out[i]
        rec[off[3] + i] = tau_cmd[i]
    x = D.fk(m, q, P)
    for r in range(ref.shape[1]):
        rec[off[4] + r] = x[r]
        rec[off[5] + r] = ref[0, r]
    for i in range(z.shape[0]):
        rec[off[6] + i] = z[i]
    for i in range(diag.shape[0]):
        rec[off[7] + i] = diag[i]
    if s1 != 0:
        status = 2
    return status, fm, 0.0
