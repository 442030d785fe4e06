"""Compiled core of the passive-decomposition law, (7.1)-(7.17) and (8.1)-(8.20).

The same computation as :meth:`controllers.passive_decomposition.PassiveDecompositionLaw.reference_compute`
(plain NumPy, kept as the reference the tests compare against), written with small loop
products so that one evaluation costs a few microseconds instead of ~0.3 ms. The arms are
named by their model ids (``robots.dispatch``).

Arguments of :func:`pd_eval`:

* m1, P1, m2, P2: master and slave model ids and packed parameters;
* q, qd, tau_f: the pair's joints [theta_1; theta_2], rates, and measured external torques
  [tau_f1; tau_f2] (n1 + n2,) [rad, rad/s, N m];
* Amap (k, k), xoff (k,): the master-to-slave task mapping x_1' = xoff + Amap x_1 (Amap = scale R);
  identity and zero reproduce the thesis;
* G = [Kv (k), Kp (k), K_null, D_null]; cfg = [projector (0 thesis (8.19), 1 dynamically consistent),
  gravity compensation (0/1), has sub-task (0/1)];
* Ssub, lim2: the slave's packed sub-task row (``controllers.subtasks.pack``) and limits.

Returns tau (n1 + n2,) [N m] and the diagnostics vector
[x_E (k), xdot_E (k), xdot_L (k), Mbar_offdiag, tau_fL (k), tau_null (n2), g] (see
:data:`DIAG_LAYOUT`).
"""

from __future__ import annotations

import numba as nb
import numpy as np

from robots import dispatch as D

from .law_kernels import subtask_eval
from .matrix_kernels import mm, mmt, mtv, mv

#: (name, size key) of the diagnostics, in order; k = task size, n2 = slave joints
DIAG_LAYOUT = (("xE", "k"), ("xdot_E", "k"), ("xdot_L", "k"), ("Mbar_offdiag", 1), ("tau_fL", "k"),
               ("tau_null", "n2"), ("g", 1))


@nb.njit(cache=True)
def small_inv(A):
    """Inverse of a small square matrix by Gauss-Jordan elimination with partial pivoting
    (LAPACK through np.linalg.inv costs microseconds of setup at these sizes). A singular
    matrix gives inf/nan entries, which the caller's finiteness checks catch."""
    n = A.shape[0]
    M = np.empty((n, 2 * n))
    for i in range(n):
        for j in range(n):
            M[i, j] = A[i, j]
            M[i, n + j] = 1.0 if i == j else 0.0
    for c in range(n):
        p = c
        best = abs(M[c, c])
        for r in range(c + 1, n):
            if abs(M[r, c]) > best:
                best = abs(M[r, c])
                p = r
        if p != c:
            for j in range(2 * n):
                tmp = M[c, j]
                M[c, j] = M[p, j]
                M[p, j] = tmp
        piv = M[c, c]
        inv_piv = 1.0 / piv
        for j in range(2 * n):
            M[c, j] *= inv_piv
        for r in range(n):
            if r != c:
                f = M[r, c]
                if f != 0.0:
                    for j in range(2 * n):
                        M[r, j] -= f * M[c, j]
    out = np.empty((n, n))
    for i in range(n):
        for j in range(n):
            out[i, j] = M[i, n + j]
    return out


@nb.njit(cache=True)
def _t(A):
    return np.ascontiguousarray(A.T)


@nb.njit(cache=True)
def _pinv_and_dot(J, Jd):
    """J^+ = J^T (J J^T)^-1 and d(J^+)/dt = -J^+ Jd J^+ + (I - J^+ J) Jd^T (J J^T)^-1 (exact;
    the inverse and its derivative for a square J)."""
    Ainv = small_inv(mmt(J))
    Jp = mm(_t(J), Ainv)
    n = J.shape[1]
    N = -mm(Jp, J)
    for i in range(n):
        N[i, i] += 1.0
    Jpd = -mm(mm(Jp, Jd), Jp) + mm(mm(N, _t(Jd)), Ainv)
    return Jp, Jpd


@nb.njit(cache=True)
def pd_eval(m1, P1, m2, P2, q, qd, tau_f, Amap, xoff, G, cfg, Ssub, lim2):
    k = Amap.shape[0]
    n = q.shape[0]
    n1 = k  # the master is non-redundant: n1 = k
    n2 = n - n1
    q1 = q[:n1].copy()
    q2 = q[n1:].copy()
    d1 = qd[:n1].copy()
    d2 = qd[n1:].copy()
    # the master in the slave's task frame: x_1' = xoff + Amap x_1, J_1' = Amap J_1
    J1 = mm(Amap, D.jac(m1, q1, P1))
    Jd1 = mm(Amap, D.jdot(m1, q1, d1, P1))
    J2 = D.jac(m2, q2, P2)
    Jd2 = D.jdot(m2, q2, d2, P2)
    M1 = D.mass(m1, q1, P1)
    M2 = D.mass(m2, q2, P2)
    C1 = D.coriolis(m1, q1, d1, P1)
    C2 = D.coriolis(m2, q2, d2, P2)
    Jp1, Jpd1 = _pinv_and_dot(J1, Jd1)  # J_1^-1 (7.3)
    Jp2, Jpd2 = _pinv_and_dot(J2, Jd2)  # J_2^-1 (7.4) or J_2^+ (8.4)
    # task-space masses (7.3)-(7.4)/(8.4) and their derivatives, dM/dt = C + C^T
    Mb1 = mm(mm(_t(Jp1), M1), Jp1)
    Mb2 = mm(mm(_t(Jp2), M2), Jp2)
    Mbd1 = mm(mm(_t(Jpd1), M1), Jp1) + mm(mm(_t(Jp1), C1 + _t(C1)), Jp1) + mm(mm(_t(Jp1), M1), Jpd1)
    Mbd2 = mm(mm(_t(Jpd2), M2), Jp2) + mm(mm(_t(Jp2), C2 + _t(C2)), Jp2) + mm(mm(_t(Jp2), M2), Jpd2)
    M2i = small_inv(Mb2)
    A = mm(M2i, Mb1)
    for i in range(k):
        A[i, i] += 1.0
    Ad = -mm(mm(mm(M2i, Mbd2), M2i), Mb1) + mm(M2i, Mbd1)
    phi = small_inv(A)  # (7.2)
    phid = -mm(mm(phi, Ad), phi)
    Iphi = -phi.copy()
    for i in range(k):
        Iphi[i, i] += 1.0
    # S (7.1) / (8.5) and its exact derivative
    S = np.zeros((2 * k, n))
    Sd = np.zeros((2 * k, n))
    S[:k, :n1] = mm(Iphi, J1)
    S[:k, n1:] = mm(phi, J2)
    S[k:, :n1] = J1
    S[k:, n1:] = -J2
    Sd[:k, :n1] = -mm(phid, J1) + mm(Iphi, Jd1)
    Sd[:k, n1:] = mm(phid, J2) + mm(phi, Jd2)
    Sd[k:, :n1] = Jd1
    Sd[k:, n1:] = -Jd2
    St = _t(S)
    Si = mm(St, small_inv(mmt(S)))  # S^-1 (Ch7) or S^+ = S^T (S S^T)^-1 (8.6)
    Mf = np.zeros((n, n))
    Cf = np.zeros((n, n))
    Mf[:n1, :n1] = M1
    Mf[n1:, n1:] = M2
    Cf[:n1, :n1] = C1
    Cf[n1:, n1:] = C2
    Sit = _t(Si)
    Mbar = mm(mm(Sit, Mf), Si)  # (7.7) / (8.8)
    Cbar = mm(mm(Sit, Cf), Si) - mm(mm(Mbar, Sd), Si)  # (7.8)
    xdot = mv(S, qd)  # (7.5)
    x1 = xoff + mv(Amap, D.fk(m1, q1, P1))
    x2 = D.fk(m2, q2, P2)
    xE = x1 - x2  # (7.15)
    tf = mtv(Si, tau_f)  # (7.9): [tau_fL; tau_fE] = S^-T [tau_f1; tau_f2]
    Kv = G[:k]
    Kp = G[k : 2 * k]
    Knull = G[2 * k]
    Dnull = G[2 * k + 1]
    tauLE = np.zeros(2 * k)
    for i in range(k):
        sE = 0.0
        sL = 0.0
        for j in range(k):
            sE += Cbar[k + i, j] * xdot[j]
            sL += Cbar[i, k + j] * xdot[k + j]
        tauLE[k + i] = sE - Kv[i] * xdot[k + i] - Kp[i] * xE[i] - tf[k + i]  # (7.13)
        tauLE[i] = sL  # (7.16)
    tau = mtv(S, tauLE)  # (7.10): [tau_1; tau_2] = S^T [tau_L; tau_E]
    tau_null = np.zeros(n2)
    g = 0.0
    if n2 > k and cfg[2] > 0.5:
        y, Js = subtask_eval(Ssub, q2, lim2, m2, P2)
        g = y[0]
        grad = Js[0].copy()
        if cfg[0] < 0.5:
            Pn = -mm(Jp2, J2)  # (8.19): I - J_2^+ J_2
        else:
            M2inv = small_inv(M2)
            Jbar = mm(mm(M2inv, _t(J2)), small_inv(mm(mm(J2, M2inv), _t(J2))))
            Pn = -mm(_t(J2), _t(Jbar))  # I - J_2^T Jbar_2^T
        for i in range(n2):
            Pn[i, i] += 1.0
        # (8.20): tau_null = -K_null dg/dtheta_2, plus the optional (non-thesis) damping -D_null qd_2
        tau_null = mv(Pn, -Knull * grad - Dnull * d2)
        for i in range(n2):
            tau[n1 + i] += tau_null[i]
    if cfg[1] > 0.5:
        G1 = D.gravity(m1, q1, P1)
        G2 = D.gravity(m2, q2, P2)
        for i in range(n1):
            tau[i] += G1[i]
        for i in range(n2):
            tau[n1 + i] += G2[i]
    big = 0.0
    off = 0.0
    for i in range(2 * k):
        for j in range(2 * k):
            a = abs(Mbar[i, j])
            big = max(big, a)
            if (i < k) != (j < k):
                off = max(off, a)
    diag = np.zeros(4 * k + n2 + 2)
    diag[:k] = xE
    diag[k : 2 * k] = xdot[k:]
    diag[2 * k : 3 * k] = xdot[:k]
    diag[3 * k] = off / big
    diag[3 * k + 1 : 4 * k + 1] = tf[:k]
    diag[4 * k + 1 : 4 * k + 1 + n2] = tau_null
    diag[4 * k + 1 + n2] = g
    return tau, diag
