"""Compiled kinematics and dynamics of a serial arm of revolute joints, from its URDF's numbers
(the kinematics in :mod:`robots.serial_kinematics`, imported here).

A URDF arm (:class:`robots.urdf.UrdfRobot`) whose joints are all revolute and form one chain
from the base to the task frame gets these kernels as its closed form (model id
``robots.dispatch.SERIAL``), so the compiled simulator, the compiled laws and the realtime ticks
run on it as on the built-in arms. pinocchio stays the reference: ``tests/test_serial.py``
checks every kernel here against it at random states, on every shipped arm.

**The chain.** Joint j (0-based) has a fixed placement in its parent's frame (rotation
``R_pl``, translation ``t``) and turns about a unit axis ``a_j`` of its own frame, as pinocchio
composes them: ``R_j = R_{j-1} R_pl,j Rot(a_j, theta_j)``, ``p_j = p_{j-1} + R_{j-1} t_j``
(p_j the joint's origin in the world frame). The task frame is fixed in the last joint's frame.
A translation that moves with a joint is a link length times a fixed direction, ``t = l u``
(the lengths are ``phi_kin``, :mod:`robots.urdf`), so a law's estimated lengths (Chapter 5's
J-hat (5.4)) change the kinematics here as they do there.

**The task.** The task frame's position on the chosen axes, or with ``pose`` its position and
the rotation vector ``log(R_0^T R)`` (m = 6). ``log`` and its Jacobian ``Jlog`` are written with
arithmetic that a complex step passes through (no absolute values or conjugates), with their
series near theta = 0, where the home pose is (robots.urdf's module docstring).

**Dynamics.** One recursive Newton-Euler pass (world frame) gives
``rnea(q, v, a) = M(q) a + C(q, v) v + G(q)``; M is n passes with unit accelerations, G one
with none, and the Christoffel C(q, qd) comes by polarization of the quadratic term
h(w) = C(q, w) w: ``C e_j = (h(qd + e_j) - h(qd - e_j)) / 4`` (exact: h is quadratic, and the
Christoffel form is its symmetric bilinear form, Property 7 (2.43)). The regressor of (2.38)
is the Newton-Euler regressor with the same polarization (robots.urdf's docstring):
``Y = Y_p(q, 0, a) + (Y_p(q, qd + v, 0) - Y_p(q, qd - v, 0)) / 4`` with pinocchio's 10
parameters per body (m, m c, the inertia about the joint origin in the joint frame).

**Packed parameters** ``P = [phi_dyn (10 n), phi_kin (n_k), the chain, n_k]``: the chain is 19
numbers per joint (R_pl row-major, a, t_fixed, u, the index of its length in phi_kin or -1),
16 for the task frame (the same less the axis), gravity (3, world frame [m/s^2]) and the task
(pose flag, number of axes, 3 axis indices, R_0 row-major). ``pack_chain`` builds it. Units SI.
"""

from __future__ import annotations

import numba as nb
import numpy as np

from . import _kernels as K
from .serial_kinematics import (  # noqa: F401  (fk ... origins_any, log3, jlog3: this module's kinematics)
    JOINT_COLS,
    TOOL_COLS,
    _mv,
    _offsets,
    _task,
    djac_any,
    fk,
    fk_any,
    frames,
    jac,
    jac_any,
    jdot,
    jlog3,
    log3,
    origins_any,
)


# -- dynamics ---------------------------------------------------------------------------------
# Scalar 3-vectors as tuples (no allocation in the inner loops).
@nb.njit(cache=True)
def _cx(a0, a1, a2, b0, b1, b2):
    return a1 * b2 - a2 * b1, a2 * b0 - a0 * b2, a0 * b1 - a1 * b0


@nb.njit(cache=True)
def _gravity_vec(n, P):
    _, _, g, _ = _offsets(n, P)
    return P[g : g + 3].copy()


@nb.njit(cache=True)
def _bodies(R, P):
    """Each body's mass m (n,), first moment m c (n, 3) and inertia about its joint's origin
    (n, 3, 3), in the world frame (P holds them in the joint's frame, pinocchio's order)."""
    n = R.shape[0]
    bm = np.empty(n)
    bc = np.empty((n, 3))
    bI = np.empty((n, 3, 3))
    Ib = np.empty((3, 3))
    T = np.empty((3, 3))
    for j in range(n):
        b = 10 * j
        bm[j] = P[b]
        for r in range(3):
            bc[j, r] = R[j, r, 0] * P[b + 1] + R[j, r, 1] * P[b + 2] + R[j, r, 2] * P[b + 3]
        Ib[0, 0], Ib[0, 1], Ib[1, 1] = P[b + 4], P[b + 5], P[b + 6]
        Ib[0, 2], Ib[1, 2], Ib[2, 2] = P[b + 7], P[b + 8], P[b + 9]
        Ib[1, 0], Ib[2, 0], Ib[2, 1] = Ib[0, 1], Ib[0, 2], Ib[1, 2]
        for r in range(3):  # R Ib R^T
            for col in range(3):
                T[r, col] = R[j, r, 0] * Ib[0, col] + R[j, r, 1] * Ib[1, col] + R[j, r, 2] * Ib[2, col]
        for r in range(3):
            for col in range(3):
                bI[j, r, col] = T[r, 0] * R[j, col, 0] + T[r, 1] * R[j, col, 1] + T[r, 2] * R[j, col, 2]
    return bm, bc, bI


@nb.njit(cache=True)
def _rnea_core(p, z, bm, bc, bI, v, a, g0, g1, g2, tau):
    """tau = M a + C(q, v) v, plus G when (g0, g1, g2) is the base's acceleration -g (zero:
    none): the recursive Newton-Euler pass in the world frame, from each joint's origin p and
    axis z and the bodies' world inertia (``_bodies``). Writes and returns tau (n,)."""
    n = v.shape[0]
    F = np.empty((n, 3))  # each body's own force, then (backward) the chain's from it out
    N = np.empty((n, 3))  # the same for the moment about its origin
    w0 = w1 = w2 = 0.0  # angular velocity, acceleration and origin acceleration of the previous body
    l0 = l1 = l2 = 0.0
    o0, o1, o2 = g0, g1, g2
    for j in range(n):
        if j > 0:
            d0, d1, d2 = p[j, 0] - p[j - 1, 0], p[j, 1] - p[j - 1, 1], p[j, 2] - p[j - 1, 2]
            x0, x1, x2 = _cx(l0, l1, l2, d0, d1, d2)
            y0, y1, y2 = _cx(w0, w1, w2, d0, d1, d2)
            u0, u1, u2 = _cx(w0, w1, w2, y0, y1, y2)
            o0, o1, o2 = o0 + x0 + u0, o1 + x1 + u1, o2 + x2 + u2
        zv0, zv1, zv2 = z[j, 0] * v[j], z[j, 1] * v[j], z[j, 2] * v[j]
        c0, c1, c2 = _cx(w0, w1, w2, zv0, zv1, zv2)
        l0, l1, l2 = l0 + z[j, 0] * a[j] + c0, l1 + z[j, 1] * a[j] + c1, l2 + z[j, 2] * a[j] + c2
        w0, w1, w2 = w0 + zv0, w1 + zv1, w2 + zv2
        m, h0, h1, h2 = bm[j], bc[j, 0], bc[j, 1], bc[j, 2]
        # f = m ao + al x mc + w x (w x mc);  n = I al + w x (I w) + mc x ao
        e0, e1, e2 = _cx(l0, l1, l2, h0, h1, h2)
        s0, s1, s2 = _cx(w0, w1, w2, h0, h1, h2)
        t0, t1, t2 = _cx(w0, w1, w2, s0, s1, s2)
        F[j, 0], F[j, 1], F[j, 2] = m * o0 + e0 + t0, m * o1 + e1 + t1, m * o2 + e2 + t2
        I = bI[j]
        iw0 = I[0, 0] * w0 + I[0, 1] * w1 + I[0, 2] * w2
        iw1 = I[1, 0] * w0 + I[1, 1] * w1 + I[1, 2] * w2
        iw2 = I[2, 0] * w0 + I[2, 1] * w1 + I[2, 2] * w2
        k0, k1, k2 = _cx(w0, w1, w2, iw0, iw1, iw2)
        q0, q1, q2 = _cx(h0, h1, h2, o0, o1, o2)
        N[j, 0] = I[0, 0] * l0 + I[0, 1] * l1 + I[0, 2] * l2 + k0 + q0
        N[j, 1] = I[1, 0] * l0 + I[1, 1] * l1 + I[1, 2] * l2 + k1 + q1
        N[j, 2] = I[2, 0] * l0 + I[2, 1] * l1 + I[2, 2] * l2 + k2 + q2
    for j in range(n - 1, -1, -1):
        if j < n - 1:
            d0, d1, d2 = p[j + 1, 0] - p[j, 0], p[j + 1, 1] - p[j, 1], p[j + 1, 2] - p[j, 2]
            m0, m1, m2 = _cx(d0, d1, d2, F[j + 1, 0], F[j + 1, 1], F[j + 1, 2])
            for r in range(3):
                F[j, r] += F[j + 1, r]
            N[j, 0] += N[j + 1, 0] + m0
            N[j, 1] += N[j + 1, 1] + m1
            N[j, 2] += N[j + 1, 2] + m2
        tau[j] = z[j, 0] * N[j, 0] + z[j, 1] * N[j, 1] + z[j, 2] * N[j, 2]
    return tau


@nb.njit(cache=True)
def rnea(q, v, a, P):
    """M(q) a + C(q, v) v + G(q) (n,) [N m]: recursive Newton-Euler, world frame."""
    n = q.shape[0]
    R, p, z, _, _ = frames(q, P)
    bm, bc, bI = _bodies(R, P)
    g = _gravity_vec(n, P)
    return _rnea_core(p, z, bm, bc, bI, v, a, -g[0], -g[1], -g[2], np.empty(n))


@nb.njit(cache=True)
def _mass_core(p, z, bm, bc, bI):
    """M(q) (n, n) = sum_b B_b(J_b, J_b), J_b the twist of body b's origin per joint rate
    (v_j = z_j x (p_b - p_j), w_j = z_j) and B_b its kinetic-energy form
    m v.v' + v.(w' x mc) + w.(I w') + w.(mc x v')."""
    n = z.shape[0]
    M = np.zeros((n, n))
    V = np.empty((n, 3))
    for b in range(n):
        m, h0, h1, h2 = bm[b], bc[b, 0], bc[b, 1], bc[b, 2]
        I = bI[b]
        for j in range(b + 1):
            V[j, 0], V[j, 1], V[j, 2] = _cx(z[j, 0], z[j, 1], z[j, 2],
                                            p[b, 0] - p[j, 0], p[b, 1] - p[j, 1], p[b, 2] - p[j, 2])
        for j in range(b + 1):
            vj0, vj1, vj2 = V[j, 0], V[j, 1], V[j, 2]
            wj0, wj1, wj2 = z[j, 0], z[j, 1], z[j, 2]
            for k in range(j + 1):
                vk0, vk1, vk2 = V[k, 0], V[k, 1], V[k, 2]
                wk0, wk1, wk2 = z[k, 0], z[k, 1], z[k, 2]
                a0, a1, a2 = _cx(wk0, wk1, wk2, h0, h1, h2)  # w_k x mc
                b0, b1, b2 = _cx(h0, h1, h2, vk0, vk1, vk2)  # mc x v_k
                i0 = I[0, 0] * wk0 + I[0, 1] * wk1 + I[0, 2] * wk2
                i1 = I[1, 0] * wk0 + I[1, 1] * wk1 + I[1, 2] * wk2
                i2 = I[2, 0] * wk0 + I[2, 1] * wk1 + I[2, 2] * wk2
                s = (m * (vj0 * vk0 + vj1 * vk1 + vj2 * vk2) + vj0 * a0 + vj1 * a1 + vj2 * a2
                     + wj0 * (i0 + b0) + wj1 * (i1 + b1) + wj2 * (i2 + b2))
                M[j, k] += s
    for j in range(n):
        for k in range(j + 1, n):
            M[j, k] = M[k, j]
    return M


@nb.njit(cache=True)
def mass(q, P):
    """M(q) (n, n) [kg m^2] (``_mass_core``)."""
    R, p, z, _, _ = frames(q, P)
    bm, bc, bI = _bodies(R, P)
    return _mass_core(p, z, bm, bc, bI)


@nb.njit(cache=True)
def gravity(q, P):
    """G(q) (n,) [N m]."""
    n = q.shape[0]
    R, p, z, _, _ = frames(q, P)
    bm, bc, bI = _bodies(R, P)
    g = _gravity_vec(n, P)
    zero = np.zeros(n)
    return _rnea_core(p, z, bm, bc, bI, zero, zero, -g[0], -g[1], -g[2], np.empty(n))


@nb.njit(cache=True)
def coriolis(q, qd, P):
    """The Christoffel C(q, qd) (n, n) by polarization of h(w) = C(q, w) w (module docstring)."""
    n = q.shape[0]
    R, p, z, _, _ = frames(q, P)
    bm, bc, bI = _bodies(R, P)
    zero = np.zeros(n)
    C = np.empty((n, n))
    hp, hm, w = np.empty(n), np.empty(n), qd.copy()
    for j in range(n):
        w[j] = qd[j] + 1.0
        _rnea_core(p, z, bm, bc, bI, w, zero, 0.0, 0.0, 0.0, hp)
        w[j] = qd[j] - 1.0
        _rnea_core(p, z, bm, bc, bI, w, zero, 0.0, 0.0, 0.0, hm)
        w[j] = qd[j]
        for i in range(n):
            C[i, j] = 0.25 * (hp[i] - hm[i])
    return C


@nb.njit(cache=True)
def potential(q, P):
    """U(q) = -sum_b g . (m_b p_b + R_b m c_b) [J]."""
    n = q.shape[0]
    R, p, _, _, _ = frames(q, P)
    bm, bc, _ = _bodies(R, P)
    g = _gravity_vec(n, P)
    U = 0.0
    for j in range(n):
        for r in range(3):
            U -= g[r] * (bm[j] * p[j, r] + bc[j, r])
    return U


@nb.njit(cache=True)
def forward_dynamics(q, qd, tau, P, fd):
    """qdd = M^-1 (tau - C qd - G - F_d qd), (2.33)-(2.34); NaN where M is not positive-definite."""
    n = q.shape[0]
    R, p, z, _, _ = frames(q, P)
    bm, bc, bI = _bodies(R, P)
    g = _gravity_vec(n, P)
    rhs = _rnea_core(p, z, bm, bc, bI, qd, np.zeros(n), -g[0], -g[1], -g[2], np.empty(n))  # C qd + G
    for i in range(n):
        rhs[i] = tau[i] - rhs[i] - fd[i] * qd[i]
    return K.spd_solve_inplace(_mass_core(p, z, bm, bc, bI), rhs)


@nb.njit(cache=True)
def _torque_regressor(R, p, z, v, a, g0, g1, g2, Y, scale):
    """Adds ``scale`` Y_p (n, 10 n) to Y, with Y_p phi_dyn the Newton-Euler torque (pinocchio's
    computeJointTorqueRegressor) for rates v, accelerations a and base acceleration (g0, g1,
    g2) (-g, or zero). Body b's wrench about its origin, in its own frame (rates w, al and
    origin acceleration ao there), is linear in its 10 parameters (m, m c, I about the origin):
    f = m ao + al x mc + w x (w x mc), n = I al + w x (I w) + mc x ao; joint i <= b feels
    (R_b^T z_i) . n + (R_b^T (z_i x (p_b - p_i))) . f."""
    n = v.shape[0]
    # the forward pass below is _rnea_core's, written out again on purpose: as one shared
    # helper returning its nine scalars, LLVM did not inline it and C(q, qd) (14 passes of
    # _rnea_core) took 13.1 us on the Panda instead of 5.7
    Yf = np.empty((3, 10))
    Yn = np.empty((3, 10))
    w0 = w1 = w2 = 0.0
    l0 = l1 = l2 = 0.0
    o0, o1, o2 = g0, g1, g2
    for b in range(n):
        if b > 0:
            d0, d1, d2 = p[b, 0] - p[b - 1, 0], p[b, 1] - p[b - 1, 1], p[b, 2] - p[b - 1, 2]
            x0, x1, x2 = _cx(l0, l1, l2, d0, d1, d2)
            y0, y1, y2 = _cx(w0, w1, w2, d0, d1, d2)
            u0, u1, u2 = _cx(w0, w1, w2, y0, y1, y2)
            o0, o1, o2 = o0 + x0 + u0, o1 + x1 + u1, o2 + x2 + u2
        zv0, zv1, zv2 = z[b, 0] * v[b], z[b, 1] * v[b], z[b, 2] * v[b]
        c0, c1, c2 = _cx(w0, w1, w2, zv0, zv1, zv2)
        l0, l1, l2 = l0 + z[b, 0] * a[b] + c0, l1 + z[b, 1] * a[b] + c1, l2 + z[b, 2] * a[b] + c2
        w0, w1, w2 = w0 + zv0, w1 + zv1, w2 + zv2
        Rb = R[b]
        # the motion in body b's frame (R_b^T x)
        W0 = Rb[0, 0] * w0 + Rb[1, 0] * w1 + Rb[2, 0] * w2
        W1 = Rb[0, 1] * w0 + Rb[1, 1] * w1 + Rb[2, 1] * w2
        W2 = Rb[0, 2] * w0 + Rb[1, 2] * w1 + Rb[2, 2] * w2
        L0 = Rb[0, 0] * l0 + Rb[1, 0] * l1 + Rb[2, 0] * l2
        L1 = Rb[0, 1] * l0 + Rb[1, 1] * l1 + Rb[2, 1] * l2
        L2 = Rb[0, 2] * l0 + Rb[1, 2] * l1 + Rb[2, 2] * l2
        A0 = Rb[0, 0] * o0 + Rb[1, 0] * o1 + Rb[2, 0] * o2
        A1 = Rb[0, 1] * o0 + Rb[1, 1] * o1 + Rb[2, 1] * o2
        A2 = Rb[0, 2] * o0 + Rb[1, 2] * o1 + Rb[2, 2] * o2
        Yf[:, :] = 0.0
        Yn[:, :] = 0.0
        Yf[0, 0], Yf[1, 0], Yf[2, 0] = A0, A1, A2
        for k in range(3):  # m c along e_k: f = al x e + w x (w x e), n = e x ao
            e0, e1, e2 = (1.0 if k == 0 else 0.0), (1.0 if k == 1 else 0.0), (1.0 if k == 2 else 0.0)
            f0, f1, f2 = _cx(L0, L1, L2, e0, e1, e2)
            s0, s1, s2 = _cx(W0, W1, W2, e0, e1, e2)
            t0, t1, t2 = _cx(W0, W1, W2, s0, s1, s2)
            Yf[0, 1 + k], Yf[1, 1 + k], Yf[2, 1 + k] = f0 + t0, f1 + t1, f2 + t2
            Yn[0, 1 + k], Yn[1, 1 + k], Yn[2, 1 + k] = _cx(e0, e1, e2, A0, A1, A2)
        for k in range(6):  # I = E_k (xx, xy, yy, xz, yz, zz): n = E al + w x (E w)
            r, c = ((0, 0), (0, 1), (1, 1), (0, 2), (1, 2), (2, 2))[k]
            Lv = (L0, L1, L2)
            Wv = (W0, W1, W2)
            ea = [0.0, 0.0, 0.0]
            ew = [0.0, 0.0, 0.0]
            ea[r] += Lv[c]
            ew[r] += Wv[c]
            if r != c:
                ea[c] += Lv[r]
                ew[c] += Wv[r]
            k0, k1, k2 = _cx(W0, W1, W2, ew[0], ew[1], ew[2])
            Yn[0, 4 + k], Yn[1, 4 + k], Yn[2, 4 + k] = ea[0] + k0, ea[1] + k1, ea[2] + k2
        for i in range(b + 1):
            zi0 = Rb[0, 0] * z[i, 0] + Rb[1, 0] * z[i, 1] + Rb[2, 0] * z[i, 2]
            zi1 = Rb[0, 1] * z[i, 0] + Rb[1, 1] * z[i, 1] + Rb[2, 1] * z[i, 2]
            zi2 = Rb[0, 2] * z[i, 0] + Rb[1, 2] * z[i, 1] + Rb[2, 2] * z[i, 2]
            c0, c1, c2 = _cx(z[i, 0], z[i, 1], z[i, 2], p[b, 0] - p[i, 0], p[b, 1] - p[i, 1], p[b, 2] - p[i, 2])
            li0 = Rb[0, 0] * c0 + Rb[1, 0] * c1 + Rb[2, 0] * c2
            li1 = Rb[0, 1] * c0 + Rb[1, 1] * c1 + Rb[2, 1] * c2
            li2 = Rb[0, 2] * c0 + Rb[1, 2] * c1 + Rb[2, 2] * c2
            for col in range(10):
                Y[i, 10 * b + col] += scale * (zi0 * Yn[0, col] + zi1 * Yn[1, col] + zi2 * Yn[2, col]
                                               + li0 * Yf[0, col] + li1 * Yf[1, col] + li2 * Yf[2, col])
    return Y


@nb.njit(cache=True)
def regressor(q, qd, v, a, P):
    """Y (n, 10 n + n) with Y phi = M a + C(q, qd) v + G + F_d qd (2.38), (3.8): the torque
    regressor with the polarization of the module docstring, then diag(qd)."""
    n = q.shape[0]
    R, p, z, _, _ = frames(q, P)
    g = _gravity_vec(n, P)
    zero = np.zeros(n)
    Y = np.zeros((n, 11 * n))
    _torque_regressor(R, p, z, zero, a, -g[0], -g[1], -g[2], Y, 1.0)
    _torque_regressor(R, p, z, qd + v, zero, 0.0, 0.0, 0.0, Y, 0.25)
    _torque_regressor(R, p, z, qd - v, zero, 0.0, 0.0, 0.0, Y, -0.25)
    for j in range(n):
        Y[j, 10 * n + j] = qd[j]
    return Y


@nb.njit(cache=True)
def vel_regressor(q, qd, P):
    """W_j (m, n_k) with W_j phi_kin = the part of J qd linear in the lengths: column k is
    w x (R u_k) for the frame that carries length k (its angular velocity w); zero rows for the
    orientation of a pose task (robots.urdf's docstring)."""
    n = q.shape[0]
    c, tb, _, _ = _offsets(n, P)
    nk = int(P[P.shape[0] - 1])
    R, _, z, _, _ = frames(q, P)
    pose, axes, _ = _task(n, P, qd)
    W3 = np.zeros((3, nk))
    w = np.zeros(3)
    for j in range(n):
        w = w + z[j] * qd[j]
        # the length that joint j's frame carries: the next joint's offset, or the task frame's
        b = c + JOINT_COLS * (j + 1) + 12 if j + 1 < n else tb + 9
        k = int(P[b + 6])
        if k >= 0:
            W3[:, k] = K.cross3(w, _mv(R[j], P[b + 3 : b + 6].copy()))
    if pose:
        W = np.zeros((6, nk))
        W[:3] = W3
        return W
    W = np.empty((axes.shape[0], nk))
    for i in range(axes.shape[0]):
        W[i] = W3[axes[i]]
    return W


def pack_chain(model, chain, fid, lengths_at, gravity, pose, axes, R0) -> np.ndarray:
    """The chain's numbers for P (after phi_dyn and phi_kin; the module docstring's layout) from
    a pinocchio ``model``: ``chain`` its joint ids from the base out, ``fid`` the task frame,
    ``lengths_at`` {joint id whose placement carries a length, or "task"} -> (index in phi_kin,
    direction u); ``gravity`` (3,) [m/s^2]; ``axes`` the task's axis indices; R_0 (3, 3)."""
    unit = {"JointModelRX": (1.0, 0.0, 0.0), "JointModelRY": (0.0, 1.0, 0.0), "JointModelRZ": (0.0, 0.0, 1.0)}
    out: list[float] = []
    for jid in chain:
        joint = model.joints[jid]
        name = joint.shortname()
        axis = np.array(unit[name] if name in unit else joint.extract().axis, float)
        R, t_u_k = _placement_block(model.jointPlacements[jid], lengths_at.get(jid))
        out += R + list(axis / np.linalg.norm(axis)) + t_u_k
    R, t_u_k = _placement_block(model.frames[fid].placement, lengths_at.get("task"))
    out += R + t_u_k
    out += list(np.asarray(gravity, float))
    ax = list(axes) + [0] * (3 - len(axes))
    out += [1.0 if pose else 0.0, float(len(axes))] + [float(a) for a in ax] + list(np.asarray(R0, float).ravel())
    return np.array(out, float)


def _placement_block(placement, length) -> tuple[list[float], list[float]]:
    """(R row-major (9), [t_fixed (3), u (3), k]): a placement whose translation is length k of
    phi_kin along u, or fixed (k = -1)."""
    R = np.array(placement.rotation, float)
    t = np.array(placement.translation, float)
    if length is None:
        return list(R.ravel()), [*t.tolist(), 0.0, 0.0, 0.0, -1.0]
    k, u = length
    return list(R.ravel()), [0.0, 0.0, 0.0, *np.asarray(u, float).tolist(), float(k)]


__all__ = ["coriolis", "djac_any", "fk", "fk_any", "forward_dynamics", "frames", "gravity", "jac", "jac_any",
           "jdot", "jlog3", "log3", "mass", "origins_any", "pack_chain", "potential", "regressor", "rnea",
           "vel_regressor"]
