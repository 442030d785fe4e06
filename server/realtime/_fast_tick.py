"""One teleoperation tick in compiled code: the common case of :class:`server.realtime.experiment.TeleopExperiment`.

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

from controllers import force_observer_kernel as FO
from controllers import law_kernels as L
from controllers import teleop_kernel as _teleop
from controllers import traj_kernels as TR
from robots import dispatch as D
from sim import plant_kernels as _plant

from . import _safety

#: slots of the per-tick array ``sc``, the first argument of :func:`teleop_tick`
SC_TL, SC_DT, SC_SPAN1, SC_SPAN2, SC_ALLOWED1, SC_ALLOWED2, SC_RATE_DT = range(7)
SC_SIZE = 7


@nb.njit(cache=True)
def _read(model, P, fd, y, tau, qmin, qmax, stop, W, acc, span, max_step, method, info):
    """server.realtime.devices.SimDevice.read: the plant advanced by ``span`` [s] in equal steps of at
    most ``max_step`` with ``method`` (0 ODE3, 1 RK4)."""
    if span <= 0.0:
        return 0
    k = max(1, int(np.ceil(span / max_step - 1e-9)))
    h = span / k
    if W.shape[0] > 0:
        return _plant.plant_steps_elements(model, P, fd, y, tau, h, k, method, qmin, qmax, stop, info, W, acc)
    return _plant.plant_steps(model, P, fd, y, tau, h, k, method, qmin, qmax, stop, info)


@nb.njit(cache=True)
def _read_world(model, P, fd, y, tau, qmin, qmax, stop, W, acc, span, max_step, method, info,
                ext_on, A, f, ph, cp, tk, R, t0, work):
    """:meth:`server.realtime.devices.SimDevice.read` with the modelled world: in each plant step of the
    span (the law time t0 [s] at its start) the joint sinusoids (if ``ext_on``) are added to the
    held torque and the coupling's target (if ``cp``, the last element row) follows its
    trajectory, both evaluated at the step's start; ``work[0]`` gains the sinusoids' work."""
    if span <= 0.0:
        return 0
    if not ext_on and not cp:
        return _read(model, P, fd, y, tau, qmin, qmax, stop, W, acc, span, max_step, method, info)
    k = max(1, int(np.ceil(span / max_step - 1e-9)))
    h = span / k
    n = tau.shape[0]
    for s in range(k):
        ts = t0 + s * h
        if cp:
            x = TR.traj_eval(tk, R, ts)
            for r in range(x.shape[1]):
                W[W.shape[0] - 1, 5 + r] = x[0, r]
        ext = _sines(A, f, ph, ts) if ext_on else np.zeros(n)
        q_before = y[:n].copy()
        status = _plant.plant_steps_elements(model, P, fd, y, tau + ext, h, 1, method, qmin, qmax, stop, info, W, acc)
        if status != 0:
            return status
        for i in range(n):
            work[0] += ext[i] * (y[i] - q_before[i])  # held torque: exact work
    return 0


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


# The template of server/realtime/generated/units.py's teleop_tick__* (copies with the ids set, teletune/units.py): after an
# edit, run `python -m teletune.units` (tests/test_units.py checks that they are current).
@nb.njit(cache=True)
def teleop_tick(m1, m2, sc, dev1, dev2, world, law, model, obs, safe1, safe2, out):
    """One tick of :class:`server.realtime.experiment.TeleopExperiment`; ``m1``, ``m2``: the master's and
    the slave's model ids (literals from :mod:`server.realtime.generated.units`: only those robots are compiled in;
    the ids in the structures are the same and not read). The structures, each built by its owner:

    * ``dev1``, ``dev2``: the simulated master and slave (:meth:`server.realtime.devices.SimDevice.kernel_state`):
      (model, P, fd, y, held torque, q_min, q_max, stops, elements W, port energies, work,
      max step, method);
    * ``world``: the modelled operator and environment (``TeleopExperiment``): (operator on, A,
      f, phase, slave forces on, A, f, phase, coupling target on, trajectory kind, R);
    * ``law``: :meth:`controllers.passive_decomposition.PassiveDecompositionLaw.kernel_params`;
    * ``model``: the law's models of the arms (P master, F_d master, P slave), the same models
      as the devices' with the law's parameters: the law, the observer's model (8.22) and the
      safety's force limit use them; the plants, the walls' forces and the record use the
      devices' (the scenario's plant);
    * ``obs``: the force observer (on, K_f, K_l, state w, its last derivative);
    * ``safe1``, ``safe2``: :meth:`server.realtime.safety.Safety.kernel_state` (tau_max, rate, force limit on, previous torque);
    * ``out``: (the record, its offsets, the plant's info).
    """
    _id1, P1, fd1, y1, hold1, qmin1, qmax1, stop1, W1, acc1, work1, max_step, method = dev1
    _id2, P2, fd2, y2, hold2, qmin2, qmax2, stop2, W2, acc2, work2, _step2, _method2 = dev2
    op_on, opA, opf, opph, sl_on, slA, slf, slph, cp_traj, tk, R = world
    Amap, xoff, G, cfg, Ssub, lim2 = law
    Pl1, fdl1, Pl2 = model
    obs_on, Kf, Kl, w, wdot = obs
    tmax1, rate1, flim1, prev1 = safe1
    tmax2, rate2, flim2, prev2 = safe2
    rec, off, info = out
    # the per-tick values (SC_*): law time, dt, how far each plant must advance, the force
    # each arm may exert now (inf: no force limit), the time the rate limit allows for (dt, or T
    # on the first tick, whose dt is 0)
    tl, dt, span1, span2, allowed1, allowed2, rdt = sc[0], sc[1], sc[2], sc[3], sc[4], sc[5], sc[6]
    n1 = hold1.shape[0]
    n2 = hold2.shape[0]
    k = Amap.shape[0]
    m2t = k  # the slave's task size equals the master's
    # the plants from the previous tick's law time (tl - dt) to now, the modelled world at every step
    s1 = _read_world(m1, P1, fd1, y1, hold1, qmin1, qmax1, stop1, W1, acc1, span1, max_step, method, info,
                     op_on, opA, opf, opph, cp_traj, tk, R, tl - dt, work1)
    s2 = _read_world(m2, P2, fd2, y2, hold2, qmin2, qmax2, stop2, W2, acc2, span2, max_step, method, info,
                     sl_on, slA, slf, slph, False, tk, R, tl - dt, work2)
    if cp_traj:  # the coupling's target now: for this tick's forces and the next span's start
        x = TR.traj_eval(tk, R, tl)
        for r in range(k):
            W1[W1.shape[0] - 1, 5 + r] = x[0, r]
    q1 = y1[:n1].copy()
    d1 = y1[n1:].copy()
    q2 = y2[:n2].copy()
    d2 = y2[n2:].copy()
    tau_op = _sines(opA, opf, opph, tl) if op_on else np.zeros(n1)
    te1, f1 = _elements(m1, P1, q1, d1, W1, n1, k)
    te2, f2 = _elements(m2, P2, q2, d2, W2, n2, m2t)
    tf1 = np.empty(n1)
    if obs_on:
        for i in range(w.shape[0]):
            w[i] += dt * wdot[i]  # forward Euler: the previous tick's derivative over the time since it
        th, ef = FO.tau_hat(d1, w, Kf, Kl)  # (8.23)-(8.24)
        M1 = D.mass(m1, q1, Pl1)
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
    tau_cmd, dg = _teleop.pd_eval(m1, Pl1, m2, Pl2, q, qd, tf, Amap, xoff, G, cfg, Ssub, lim2)
    status = 0
    for i in range(n1 + n2):
        if not np.isfinite(tau_cmd[i]):
            status = 1
    fm1 = 0.0
    fm2 = 0.0
    if status == 0:
        JT1 = np.ascontiguousarray(D.jac(m1, q1, Pl1).T) if flim1 else np.zeros((0, 0))
        JT2 = np.ascontiguousarray(D.jac(m2, q2, Pl2).T) if flim2 else np.zeros((0, 0))
        if JT1.shape[0] != JT1.shape[1]:
            JT1 = np.zeros((0, 0))
        if JT2.shape[0] != JT2.shape[1]:
            JT2 = np.zeros((0, 0))
        out1, fm1, _flags1 = _safety.apply(tau_cmd[:n1].copy(), tmax1, prev1, rate1 * rdt, JT1, allowed1)
        out2, fm2, _flags2 = _safety.apply(tau_cmd[n1:].copy(), tmax2, prev2, rate2 * rdt, JT2, allowed2)
    else:
        out1 = np.zeros(n1)
        out2 = np.zeros(n2)
    for i in range(n1):  # the modelled human and environment act in the plants' steps (_read_world)
        prev1[i] = out1[i]
        hold1[i] = out1[i]
    for i in range(n2):
        prev2[i] = out2[i]
        hold2[i] = out2[i]
    if obs_on:
        tau1 = out1
        th, ef = FO.tau_hat(d1, w, Kf, Kl)  # (8.23)-(8.24)
        M1 = D.mass(m1, q1, Pl1)
        C1 = D.coriolis(m1, q1, d1, Pl1)
        G1 = D.gravity(m1, q1, Pl1)
        model = FO.model_term(M1, C1, G1, fdl1, d1, tau1)  # (8.22): M^-1 (tau - C qd - G - F_d qd)
        FO.derivative(model, th, ef, wdot)  # the observer's derivative, applied at the next tick (8.21)-(8.24)
    # the record (offsets: q, qd, tau, tau_cmd, x, xE, xE_norm, g, f_env, f_op, tau_op, tau_f_hat, E_op, E_env,
    # tau_f, z, f_fix, E_fix, Mbar_offdiag, tau_null)
    n = n1 + n2
    for i in range(n):
        rec[off[0] + i] = q[i]
        rec[off[1] + i] = qd[i]
        rec[off[3] + i] = tau_cmd[i]
        rec[off[14] + i] = tf[i]  # [tau_f1; tau_f2], the external torques the law used (7.9)
    for i in range(w.shape[0]):
        rec[off[15] + i] = w[i]  # the observer's state at this tick (8.21)
    rec[off[18]] = dg[3 * k]  # the law's diagnostics (controllers.teleop_kernel.DIAG_LAYOUT)
    for i in range(n2):
        rec[off[19] + i] = dg[4 * k + 1 + i]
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
        rec[off[16] + r] = f1[0, r]  # the master's virtual fixtures
    rec[off[6]] = np.sqrt(nrm)
    rec[off[7]] = dg[dg.shape[0] - 1]
    # the port energies before the J^T f loop below: written after it (as before the compiled
    # units), numba 0.68 dropped these two stores (the NumPy reference wrote them, py_func too);
    # tests/test_worker.py::test_compiled_tick_equals_the_python_tick checks every column
    rec[off[12]] = acc1[1] + work1[0]
    rec[off[13]] = acc2[0] + work2[0]
    rec[off[17]] = acc1[0]
    J1 = D.jac(m1, q1, P1)
    for i in range(n1):
        s = tau_op[i]
        for r in range(k):
            s += J1[r, i] * f1[1, r]
        rec[off[10] + i] = s
        rec[off[11] + i] = tf1[i]
    if s1 != 0 or s2 != 0:
        status = 2
    return status, fm1, fm2


# The template of server/realtime/generated/units.py's arm_tick__* (copies with the ids set, teletune/units.py): after an
# edit, run `python -m teletune.units` (tests/test_units.py checks that they are current).
@nb.njit(cache=True)
def arm_tick(law_id, m, sc, dev, lawp, traj, state, safe, out):
    """One tick of :class:`server.realtime.experiment.ArmExperiment` with a compiled law (Chapters 3-6 and
    joint PD, ``controllers.law_kernels``) on a simulated arm: plant to now, trajectory, law, the state's
    forward-Euler step, safety, torque, record. The same computation as its Python tick
    (tested equal). ``sc`` as for :func:`teleop_tick` (the first arm's slots). Returns status
    (0, 1 law output not finite: zero torque, state kept; 2 plant not finite), the end-effector
    force magnitude for the force limit (nan: no update, as the Python tick on a fault) and 0.

    ``dev``, ``safe``, ``out`` as for :func:`teleop_tick`; ``lawp``:
    :meth:`controllers.kernel.KernelLaw.kernel_params`; ``traj``:
    :meth:`controllers.trajectories.Trajectory.kernel_params`; ``state``: the law's state z and
    its last derivative. ``law_id``, ``m``: the law's id and the arm's model id (literals from
    :mod:`server.realtime.generated.units`: only that law and robot are compiled in; the ids in the structures are
    the same and not read; the law's model is the arm's)."""
    _id, P, fd, y, hold, qmin, qmax, stop, W, acc, _work, max_step, method = dev
    _law, _model, Pl, G, cfg, S, lim = lawp
    tk, R = traj
    z, zdot_prev = state
    tmax, rate, flim, prev = safe
    rec, off, info = out
    tl, dt, span, allowed, rdt = sc[SC_TL], sc[SC_DT], sc[SC_SPAN1], sc[SC_ALLOWED1], sc[SC_RATE_DT]
    n = hold.shape[0]
    for i in range(z.shape[0]):
        z[i] += dt * zdot_prev[i]  # the law's state, forward Euler: the previous derivative over the tick
    s1 = _read(m, P, fd, y, hold, qmin, qmax, stop, W, acc, span, max_step, method, info)
    q = y[:n].copy()
    qd = y[n:].copy()
    ref = TR.traj_eval(tk, R, tl)
    tau_cmd, zdot, diag = L.law_eval(law_id, m, Pl, tl, q, qd, ref, z, G, cfg, S, lim)
    status = 0
    for i in range(n):
        if not np.isfinite(tau_cmd[i]):
            status = 1
    for i in range(zdot.shape[0]):
        if not np.isfinite(zdot[i]):
            status = 1
    fm = np.nan
    for i in range(z.shape[0]):
        zdot_prev[i] = zdot[i] if status == 0 else 0.0  # for the next tick (none after a fault)
    if status == 0:
        JT = np.ascontiguousarray(D.jac(m, q, P).T) if flim else np.zeros((0, 0))
        if JT.shape[0] != JT.shape[1]:
            JT = np.zeros((0, 0))
        out, fm, _flags = _safety.apply(tau_cmd.copy(), tmax, prev, rate * rdt, JT, allowed)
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
    for r in range(x.shape[0]):
        rec[off[4] + r] = x[r]
    for r in range(min(ref.shape[1], off[6] - off[5])):  # a joint-space reference: its first m entries
        rec[off[5] + r] = ref[0, r]
    for i in range(z.shape[0]):
        rec[off[6] + i] = z[i]
    for i in range(diag.shape[0]):
        rec[off[7] + i] = diag[i]
    if s1 != 0:
        status = 2
    return status, fm, 0.0
