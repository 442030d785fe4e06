"""Compiled cores of the single-arm laws (Chapters 3-6 and joint PD), and the sub-task functions.

Chapters 3-4: exact time derivatives by complex step. The auxiliary signal r_a of (3.5) and
J̄^-1 (x̄̇_d + alpha e) of (4.10) depend only on theta and t. With q_c = q + i h qd and the
reference advanced along its derivatives (x_d + i h ẋ_d, ẋ_d + i h ẍ_d), one evaluation in
complex arithmetic gives r_a (real part) and dr_a/dt (imaginary part / h) exactly to rounding:
no backward differences of past samples, no truncation error. Everything in this path is
therefore written without conjugation or absolute values of complex numbers.

Sub-tasks (packed rows S[k] = [kind, p0, ..., p5, target], one row per sub-task):

* 1 joint target (3.39): y = theta_j - target (p0 = j);
* 2 laser/camera tracer (4.28): y = l1/2 + l2 cos theta2 + l3 cos(theta2 + theta3) - target
  (p0..p2 = l1, l2, l3; the planar RRR arm);
* 3 joint equalisation (Section 8.4): y = (theta_a - theta_b)^2 - target (p0 = a, p1 = b);
* 4 joint-limit avoidance: y = sum_i w_i ((theta_i - mid_i) / half_i)^2 - target with
  mid, half the centre and half-range of the limits, on joints p0..p0+p1-1 (w_i = 1/count);
  the limits are passed in the law's extra parameters;
* 5 manipulability: y = w(theta) - target with w = sqrt(det(J J^T)) (Yoshikawa);
  dw/dtheta_k = w tr(J+ dJ/dtheta_k), from the analytic dJ/dtheta of the robot;
* 6 elbow (swivel) angle of a URDF chain: y = psi - target [rad], psi the angle of the elbow's
  origin about the shoulder-wrist line (p0, p1, p2 = the joints whose origins are the shoulder,
  the elbow and the wrist; p3 = the world's up axis), from the plane through that line and the
  up axis, positive about the line: a = (p_w - p_s)/|p_w - p_s|, d = the elbow's offset from the
  line, v = up's, psi = atan2(a . (v x d), v . d). dpsi/dtheta_j is its derivative along the
  points' motion for a unit rate of joint j (dp_i = z_j x (p_i - p_j) for j < i), by the
  product rule through each step (controllers.subtasks.ElbowAngle is the NumPy reference).

Packed gains G and configuration cfg are documented at each law.
"""

from __future__ import annotations

import numba as nb
import numpy as np

from robots import H_CS, atan2_, cross3, dot3
from robots import dispatch as D
from robots.literal import define

from .matrix_kernels import cstep_vec, mm, mmt, mtv, mv, right_pinv, solve_general, solve_sym

JOINT_TARGET, TRACER, JOINT_EQUALISATION, JOINT_LIMITS, MANIPULABILITY, ELBOW = 1, 2, 3, 4, 5, 6
SUB_COLS = 8


@nb.njit(cache=True)
def subtask_eval(S, q, lim, model, P):
    """y_s (k,) and J_s = dy_s/dtheta (k, n) for real or complex q; lim = [q_min, q_max] (2, n);
    model, P: the robot, for the sub-tasks that need its kinematics (manipulability)."""
    k = S.shape[0]
    n = q.shape[0]
    ys = np.zeros(k, dtype=q.dtype)
    Js = np.zeros((k, n), dtype=q.dtype)
    for r in range(k):
        kind = int(S[r, 0])
        target = S[r, SUB_COLS - 1]
        if kind == JOINT_TARGET:
            j = int(S[r, 1])
            ys[r] = q[j] - target  # (3.39)
            Js[r, j] = 1.0
        elif kind == TRACER:
            l1, l2, l3 = S[r, 1], S[r, 2], S[r, 3]
            ys[r] = 0.5 * l1 + l2 * np.cos(q[1]) + l3 * np.cos(q[1] + q[2]) - target  # (4.28)
            Js[r, 1] = -l2 * np.sin(q[1]) - l3 * np.sin(q[1] + q[2])
            Js[r, 2] = -l3 * np.sin(q[1] + q[2])
        elif kind == JOINT_EQUALISATION:
            a, b = int(S[r, 1]), int(S[r, 2])
            d = q[a] - q[b]
            ys[r] = d * d - target  # g = (theta2 - theta3)^2, Section 8.4
            Js[r, a] = 2.0 * d
            Js[r, b] = -2.0 * d
        elif kind == JOINT_LIMITS:
            j0, cnt = int(S[r, 1]), int(S[r, 2])
            acc = q[0] * 0.0
            for i in range(j0, j0 + cnt):
                mid = 0.5 * (lim[0, i] + lim[1, i])
                half = 0.5 * (lim[1, i] - lim[0, i])
                u = (q[i] - mid) / half
                acc = acc + u * u / cnt
                Js[r, i] = 2.0 * u / (half * cnt)
            ys[r] = acc - target
        elif kind == MANIPULABILITY:
            J = D.jac_any(model, q, P)
            Hk = D.djac_any(model, q, P)
            A = mmt(J)
            m = A.shape[0]
            det = A[0, 0]
            if m == 2:
                det = A[0, 0] * A[1, 1] - A[0, 1] * A[0, 1]
            elif m == 3:
                det = (A[0, 0] * (A[1, 1] * A[2, 2] - A[1, 2] * A[1, 2])
                       - A[0, 1] * (A[0, 1] * A[2, 2] - A[1, 2] * A[0, 2])
                       + A[0, 2] * (A[0, 1] * A[1, 2] - A[1, 1] * A[0, 2]))
            w = np.sqrt(det)
            Jp = right_pinv(J)
            for k2 in range(n):
                tr = q[0] * 0.0
                for i in range(n):
                    for a in range(m):
                        tr = tr + Jp[i, a] * Hk[k2, a, i]
                Js[r, k2] = w * tr
            ys[r] = w - target
        elif kind == ELBOW:
            ys[r], row = _elbow(q, model, P, int(S[r, 1]), int(S[r, 2]), int(S[r, 3]), int(S[r, 4]))
            ys[r] = ys[r] - target
            for j in range(n):
                Js[r, j] = row[j]
    return ys, Js


@nb.njit(cache=True)
def _point_rate(p, z, i, j):
    """d p_i / d theta_j = z_j x (p_i - p_j) for j < i (joint i's origin moves with the joints
    before it), else 0."""
    if j < i:
        return cross3(z[j], p[i] - p[j])
    return np.zeros(3, dtype=p.dtype)


@nb.njit(cache=True)
def _elbow(q, model, P, i_s, i_e, i_w, up_axis):
    """(psi, dpsi/dtheta (n,)) of sub-task kind 6 (module docstring), real or complex q."""
    p, z = D.origins_any(model, q, P)
    n = q.shape[0]
    up = np.zeros(3, dtype=q.dtype)
    up[up_axis] = 1.0
    s = p[i_w] - p[i_s]
    L = np.sqrt(dot3(s, s))
    a = s / L
    d0 = p[i_e] - p[i_s]
    c = dot3(d0, a)
    d = d0 - c * a
    ua = dot3(up, a)
    v = up - ua * a
    X = dot3(v, d)
    w = cross3(v, d)
    Y = dot3(a, w)
    psi = atan2_(Y, X)
    J = np.zeros(n, dtype=q.dtype)
    for j in range(n):
        dps, dpe, dpw = _point_rate(p, z, i_s, j), _point_rate(p, z, i_e, j), _point_rate(p, z, i_w, j)
        ds = dpw - dps
        da = (ds - a * dot3(a, ds)) / L
        dd0 = dpe - dps
        dc = dot3(dd0, a) + dot3(d0, da)
        dd = dd0 - dc * a - c * da
        dv = -dot3(up, da) * a - ua * da
        dX = dot3(dv, d) + dot3(v, dd)
        dw = cross3(dv, d) + cross3(v, dd)
        dY = dot3(da, w) + dot3(a, dw)
        J[j] = (X * dY - Y * dX) / (X * X + Y * Y)
    return psi, J


@nb.njit(cache=True)
def _model_term(model, P, q, qd, ra, ra_dot, z, phi, Gam, r, adaptive, p):
    """Y(q, qd, r_a, r_a_dot) phi of (3.8)/(4.13) and the update Gamma Y^T r of (3.28)/(4.15).

    Adaptive: Y phi_hat with phi_hat = z. Exact model: Y phi with phi the law robot's parameter
    vector (passed at the end of the packed gains; it includes the friction coefficients when
    they are regressed). Loops over the first p columns of Y (no slice copy)."""
    n = q.shape[0]
    Y = D.regressor(model, q, qd, ra, ra_dot, P)
    if adaptive == 1:
        tau = np.zeros(n)
        zdot = np.zeros(p)
        for i in range(n):
            s = 0.0
            for j in range(p):
                s += Y[i, j] * z[j]
                zdot[j] += Y[i, j] * r[i]
            tau[i] = s
        return tau, Gam * zdot
    tau = np.zeros(n)
    for i in range(n):
        s = 0.0
        for j in range(p):
            s += Y[i, j] * phi[j]
        tau[i] = s
    return tau, np.zeros(0)


# --------------------------------------------------------------------------------------------
# Chapter 3: null-space control for one redundant DOF
# --------------------------------------------------------------------------------------------
@nb.njit(cache=True)
def ch3_ra(model, P, q, xd, xd_dot, alpha, ks, null_mode, S, lim, eps):
    """r_a of (3.5) with the null-space controller h of (3.15) (null_mode 1), (3.17) (2) or
    none (0). Real or complex inputs. Returns r_a, e, y_s, J_s, J, ||J_s (I - J+ J)||^2."""
    n = q.shape[0]
    m = xd.shape[0]
    x = D.fk_any(model, q, P)
    J = D.jac_any(model, q, P)
    e = xd - x  # (3.1)
    u = np.empty(m, dtype=q.dtype)
    for i in range(m):
        u[i] = xd_dot[i] + alpha[i] * e[i]
    Jp = right_pinv(J)  # J+ = J^T (J J^T)^-1, (n, m)
    N = mm(Jp, J)
    for i in range(n):  # I_n - J+ J, in place
        for j in range(n):
            N[i, j] = -N[i, j]
        N[i, i] += 1.0
    ys, Js = subtask_eval(S, q, lim, model, P)
    Jpu = mv(Jp, u)
    h = np.zeros(n, dtype=q.dtype)
    w = mtv(N, Js[0])  # J_s (I - J+ J) = ((I - J+J) J_s^T)^T, shape (n,)
    den = w[0] * 0.0
    jsj = w[0] * 0.0
    for i in range(n):
        den += w[i] * w[i]
        jsj += Js[0, i] * Jpu[i]
    if null_mode == 1:
        if den.real > eps * eps:  # singularity condition (3.16)
            gain = (ks * ys[0] + jsj) / den
            for i in range(n):
                h[i] = -w[i] * gain  # (3.15): (I - J+J) J_s^T = w^T since I - J+J is symmetric
    elif null_mode == 2:
        for i in range(n):
            h[i] = -ks * w[i] * ys[0]  # (3.17)
    ra = Jpu  # (3.5): r_a = J+ u + (I - J+J) h, accumulated in place
    for i in range(n):
        acc = ra[i]
        for j in range(n):
            acc += N[i, j] * h[j]
        ra[i] = acc
    return ra, e, ys, Js, J, den


@nb.njit(cache=True)
def ch3_eval(model, P, t, q, qd, ref, z, G, cfg, S, lim):
    """Chapter 3 laws.

    G = [alpha (m), K_r (n), k_s, Gamma (p), eps, phi (p)]; cfg = [adaptive, null_mode, ys_term, p].
    Torque (3.9) (ys_term = 1) or (3.10) (0), with phi (exact model, the law robot's
    parameters) or the estimate phi_hat = z (adaptive, (3.27)-(3.28)).
    diag = [e (m), y_s, r (n), ||J_s (I - J+J)||^2, singular flag].
    """
    n = q.shape[0]
    m = ref.shape[1]
    adaptive, null_mode, ys_term, p = cfg[0], cfg[1], cfg[2], cfg[3]
    alpha = G[:m]
    Kr = G[m : m + n]
    ks = G[m + n]
    Gam = G[m + n + 1 : m + n + 1 + p]
    eps = G[m + n + 1 + p]
    phi = G[m + n + 2 + p : m + n + 2 + 2 * p]
    qc = cstep_vec(q, qd)  # along (qd, t): theta + i h thetadot, x_d + i h xdot_d, ...
    xdc = cstep_vec(ref[0], ref[1])
    xddc = cstep_vec(ref[1], ref[2])
    rac, ec, ysc, Jsc, Jc, den = ch3_ra(model, P, qc, xdc, xddc, alpha, ks, null_mode, S, lim, eps)
    ys = ysc[0].real
    ra = np.empty(n)
    ra_dot = np.empty(n)
    r = np.empty(n)
    diag = np.empty(m + n + 3)  # [e (m), y_s, r (n), ||J_s (I - J+J)||^2, singular]
    for i in range(n):
        ra[i] = rac[i].real
        ra_dot[i] = rac[i].imag / H_CS  # dr_a/dt along (qd, t), exact: (3.8)
        r[i] = ra[i] - qd[i]  # (3.6)
        diag[m + 1 + i] = r[i]
    for a in range(m):
        diag[a] = ec[a].real
    tau, zdot = _model_term(model, P, q, qd, ra, ra_dot, z, phi, Gam, r, adaptive, p)  # (3.8)
    sub = ys_term == 1 and null_mode != 0
    for i in range(n):
        t_i = tau[i] + Kr[i] * r[i]  # (3.9)/(3.10)/(3.27): + K_r r
        for a in range(m):
            t_i += Jc[a, i].real * diag[a]  # + J^T e
        if sub:
            t_i -= ys * Jsc[0, i].real  # - y_s J_s^T of (3.9)
        tau[i] = t_i
    diag[m] = ys
    diag[m + 1 + n] = den.real
    diag[m + 2 + n] = 1.0 if (null_mode == 1 and den.real <= eps * eps) else 0.0
    return tau, zdot, diag


# --------------------------------------------------------------------------------------------
# Chapter 4: extended-Jacobian adaptive control
# --------------------------------------------------------------------------------------------
@nb.njit(cache=True)
def ch4_ra(model, P, q, xd, xd_dot, alpha, S, lim):
    """J̄^-1 (x̄̇_d + alpha e) of (4.10) with x̄ = [f(q); y_s(q)] (4.4), x̄_d = [x_d; 0] (4.7)
    (the sub-task targets are inside y_s). Returns it, e (n,), J̄, the smallest pivot of J̄."""
    n = q.shape[0]
    m = xd.shape[0]
    x = D.fk_any(model, q, P)
    J = D.jac_any(model, q, P)
    ys, Js = subtask_eval(S, q, lim, model, P)
    Jb = np.empty((n, n), dtype=q.dtype)  # (4.6)
    Jb[:m] = J
    Jb[m:] = Js
    e = np.empty(n, dtype=q.dtype)  # (4.8)
    e[:m] = xd - x
    e[m:] = -ys
    u = np.empty(n, dtype=q.dtype)
    u[:m] = xd_dot
    u[m:] = 0.0
    u = u + alpha * e
    ra, piv = solve_general(Jb, u)
    if not piv > 0.0:
        ra = np.zeros(n, dtype=q.dtype)  # singular J-bar: see ch4_eval
    return ra, e, Jb, piv


@nb.njit(cache=True)
def ch4_eval(model, P, t, q, qd, ref, z, G, cfg, S, lim):
    """Chapter 4 law (4.14)-(4.15).

    G = [alpha (n), K_r (n), Gamma (p), eps, phi (p)]; cfg = [adaptive, p].
    diag = [x_d - x (m), y_s (n - m), r (n), smallest pivot of J̄, singular flag] (the last n - m
    entries of e of (4.8) are -y_s).
    """
    n = q.shape[0]
    m = ref.shape[1]
    adaptive, p = cfg[0], cfg[1]
    alpha = G[:n]
    Kr = G[n : 2 * n]
    Gam = G[2 * n : 2 * n + p]
    eps = G[2 * n + p]
    phi = G[2 * n + p + 1 : 2 * n + 2 * p + 1]
    qc = cstep_vec(q, qd)  # along (qd, t): theta + i h thetadot, x_d + i h xdot_d, ...
    xdc = cstep_vec(ref[0], ref[1])
    xddc = cstep_vec(ref[1], ref[2])
    rac, ec, Jbc, piv = ch4_ra(model, P, qc, xdc, xddc, alpha, S, lim)
    if piv <= eps:
        # J-bar singular (4.6): no J-bar^-1. Fall back to r_a = 0 (pure damping, tau = Y phi - K_r qd
        # + J-bar^T e) for this evaluation and report singular = 1, rather than divide by ~0.
        rac = np.zeros(n, dtype=np.complex128)
    ra = rac.real.copy()
    ra_dot = rac.imag / H_CS  # d/dt of J̄^-1 (x̄̇_d + alpha e), exact: (4.13)
    e = ec.real.copy()
    Jb = Jbc.real.copy()
    r = ra - qd  # (4.10)
    tau, zdot = _model_term(model, P, q, qd, ra, ra_dot, z, phi, Gam, r, adaptive, p)  # (4.13)
    tau += Kr * r + mtv(Jb, e)  # (4.14)
    diag = np.empty(2 * n + 2)
    diag[:m] = e[:m]
    for i in range(m, n):
        diag[i] = -e[i]  # y_s
    diag[n : 2 * n] = r
    diag[2 * n] = piv
    diag[2 * n + 1] = 1.0 if piv <= eps else 0.0
    return tau, zdot, diag


# --------------------------------------------------------------------------------------------
# Chapter 5: continuous robust control with an uncertain Jacobian
# --------------------------------------------------------------------------------------------
@nb.njit(cache=True)
def ch5_eval(model, P, t, q, qd, ref, z, G, cfg, S, lim):
    """Chapter 5 law (5.14)-(5.18) (see controllers.robust).

    G = [alpha (n), K (n), Gamma (n), beta (n), Gamma_j (pk), phi_j_min (pk), phi_j_max (pk)];
    cfg = [pk, index of the link lengths in P]. z = [int r (n), Pi (n), phi_j_hat (pk), r(0) (n)].
    diag = [e (n), r (n), phi_j_hat (pk)]. A singular J-hat gives a non-finite torque."""
    n = q.shape[0]
    pk, k0 = cfg[0], cfg[1]
    alpha = G[:n]
    K = G[n : 2 * n]
    Gam = G[2 * n : 3 * n]
    beta = G[3 * n : 4 * n]
    Gj = G[4 * n : 4 * n + pk]
    lo = G[4 * n + pk : 4 * n + 2 * pk]
    hi = G[4 * n + 2 * pk : 4 * n + 3 * pk]
    x = D.fk(model, q, P)
    e = ref[0] - x  # (5.1)
    Ph = P.copy()
    for j in range(pk):
        Ph[k0 + j] = z[2 * n + j]
    Jh = D.jac(model, q, Ph)  # J-hat: J at the estimated link lengths (5.4)
    u = ref[1] + alpha * e
    sol, _ = solve_general(Jh, u)
    r = sol - qd  # (5.3)
    tau = np.empty(n)
    zdot = np.zeros(3 * n + pk)
    for i in range(n):
        tau[i] = (K[i] + 1.0) * (r[i] - z[2 * n + pk + i] + Gam[i] * z[i]) + z[n + i]  # (5.14)
        zdot[i] = r[i]
        zdot[n + i] = beta[i] * np.sign(r[i])  # (5.15)
    W = D.vel_regressor(model, q, qd, P)
    mu = Gj * mtv(W, e)  # (5.17)
    for j in range(pk):
        ph = z[2 * n + j]
        blocked = (ph <= lo[j] and mu[j] < 0.0) or (ph >= hi[j] and mu[j] > 0.0)
        zdot[2 * n + j] = 0.0 if blocked else mu[j]  # proj{mu}, (5.18)
    diag = np.empty(2 * n + pk)
    diag[:n] = e
    diag[n : 2 * n] = r
    diag[2 * n :] = z[2 * n : 2 * n + pk]
    return tau, zdot, diag


# --------------------------------------------------------------------------------------------
# Chapter 6: robust output feedback with a high-gain observer
# --------------------------------------------------------------------------------------------
@nb.njit(cache=True)
def sdu_signs(A):
    """D of the SDU decomposition A = S D U (6.3): the signs of the pivots of A's LDU
    factorisation without pivoting (controllers.output_feedback.sdu). A zero leading principal
    minor gives NaN (the decomposition does not exist)."""
    n = A.shape[0]
    U = A.copy()
    d = np.empty(n)
    for j in range(n):
        piv = U[j, j]
        if abs(piv) < 1e-300:
            d[:] = np.nan
            return d
        d[j] = 1.0 if piv > 0.0 else -1.0
        for i in range(j + 1, n):
            f = U[i, j] / piv
            for c in range(j, n):
                U[i, c] -= f * U[j, c]
    return d


@nb.njit(cache=True)
def ch6_eval(model, P, t, q, qd, ref, z, G, cfg, S, lim):
    """Chapter 6 law (6.5)-(6.9) (see controllers.output_feedback): position only, qd unused.

    G = [K (n), alpha_1 (n), alpha_2 (n), epsilon, tau_sat]; z = [e_hat (n), r_hat (n)].
    diag = [e (n), e_hat (n), r_hat (n), D (n)]."""
    n = q.shape[0]
    K = G[:n]
    a1 = G[n : 2 * n]
    a2 = G[2 * n : 3 * n]
    eps, sat = G[3 * n], G[3 * n + 1]
    x = D.fk(model, q, P)
    J = D.jac(model, q, P)
    M = D.mass(model, q, P)
    At = solve_sym(M, np.ascontiguousarray(J.T))  # M^-1 J^T = (J M^-1)^T, M symmetric
    d = sdu_signs(np.ascontiguousarray(At.T))  # (6.3)
    tau = np.empty(n)
    zdot = np.empty(2 * n)
    diag = np.empty(4 * n)
    for i in range(n):
        e = ref[0, i] - x[i]  # (6.5)
        eh, rh = z[i], z[n + i]
        tau[i] = d[i] * min(max(K[i] * rh, -sat), sat)  # (6.7), tau_ff = 0
        de = e - eh
        zdot[i] = rh - 2.0 * eh + a1[i] / eps * de  # (6.9)
        zdot[n + i] = a2[i] / (eps * eps) * de  # (6.8)
        diag[i], diag[n + i], diag[2 * n + i], diag[3 * n + i] = e, eh, rh, d[i]
    return tau, zdot, diag


# --------------------------------------------------------------------------------------------
# Joint PD with gravity compensation (the loop's test law)
# --------------------------------------------------------------------------------------------
@nb.njit(cache=True)
def pd_eval(model, P, t, q, qd, ref, z, G, cfg, S, lim):
    """tau = G(theta) + K_p e + K_d e-dot (controllers.joint_pd). G = [K_p (n), K_d (n)];
    cfg = [gravity compensation]. diag = [e (n)]."""
    n = q.shape[0]
    tau = np.empty(n)
    diag = np.empty(n)
    for i in range(n):
        e = ref[0, i] - q[i]
        tau[i] = G[i] * e + G[n + i] * (ref[1, i] - qd[i])
        diag[i] = e
    if cfg[0] == 1:
        tau += D.gravity(model, q, P)
    return tau, np.zeros(0), diag


CH3, CH4, CH5, CH6, PD = 1, 2, 3, 4, 5


#: the compiled laws by id: (tau, zdot, diag) = law_eval(law, model, P, t, q, qd, ref, z, G, cfg, S, lim);
#: a literal law id (and model id) compiles that law (on that model) only (robots.literal)
law_eval = define("law_eval", "model, P, t, q, qd, ref, z, G, cfg, S, lim",
                  {CH3: ch3_eval, CH4: ch4_eval, CH5: ch5_eval, CH6: ch6_eval, PD: pd_eval},
                  "Dispatch on the law id (CH3, CH4, CH5, CH6, PD): (tau, zdot, diag)", __name__, id_name="law")
