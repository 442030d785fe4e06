"""Compiled kinematics of a serial arm of revolute joints, from its URDF's numbers: the chain's
frames, the task (position on some axes, or the full pose with ``log3`` and ``Jlog3``), J and
dJ/dt, and the joints' origins (the elbow sub-task). :mod:`robots.serial` holds the dynamics
and the packing of P; its docstring describes the chain, the task and P's layout.

Everything here takes real or complex-step q (no absolute values or conjugates on the path of
q), so the compiled laws' complex steps pass through it.
"""

from __future__ import annotations

import numba as nb
import numpy as np
from numba import types as nt

from . import _kernels as K

JOINT_COLS = 19
TOOL_COLS = 16
SMALL = 1e-4  # 1 - cos(theta) below this: the series forms of log and Jlog (theta < 0.014 rad)


def acos_(x):
    """arccos for real x, or acos a - i b / sqrt(1 - a^2) for a complex-step argument a + i b
    (see robots._kernels.sin_). Compiled code only."""
    return np.arccos(x)


@nb.extending.overload(acos_)
def _ov_acos(x):
    if isinstance(x, nt.Complex):
        def impl(x):
            return complex(np.arccos(x.real), -x.imag / np.sqrt(1.0 - x.real * x.real))
        return impl
    return lambda x: np.arccos(x)


@nb.njit(cache=True)
def _offsets(n, P):
    """(start of the chain, of the task frame's block, of gravity, of the task) in P."""
    nk = int(P[P.shape[0] - 1])
    c = 10 * n + nk
    return c, c + JOINT_COLS * n, c + JOINT_COLS * n + TOOL_COLS, c + JOINT_COLS * n + TOOL_COLS + 3


@nb.njit(cache=True)
def _mat3(P, b, like):
    """The 3 x 3 matrix stored row-major at P[b:], with the dtype of ``like``."""
    R = np.zeros((3, 3), dtype=like.dtype)
    for i in range(3):
        for j in range(3):
            R[i, j] = P[b + 3 * i + j]
    return R


@nb.njit(cache=True)
def _mtm(A, B):
    """A^T B for 3 x 3 matrices of one dtype."""
    C = np.zeros((3, 3), dtype=A.dtype)
    for i in range(3):
        for j in range(3):
            s = A[0, i] * B[0, j]
            for k in range(1, 3):
                s += A[k, i] * B[k, j]
            C[i, j] = s
    return C


@nb.njit(cache=True)
def _mv(A, v):
    """A v for a 3 x 3 matrix and a 3-vector of one dtype."""
    out = np.zeros(3, dtype=A.dtype)
    for i in range(3):
        out[i] = A[i, 0] * v[0] + A[i, 1] * v[1] + A[i, 2] * v[2]
    return out


@nb.njit(cache=True)
def _mtv(A, v):
    """A^T v."""
    out = np.zeros(3, dtype=A.dtype)
    for i in range(3):
        out[i] = A[0, i] * v[0] + A[1, i] * v[1] + A[2, i] * v[2]
    return out


@nb.njit(cache=True)
def frames(q, P):
    """The chain at q (real or complex): R (n, 3, 3) and p (n, 3) of each joint frame in the
    world frame, its axis z (n, 3) in the world frame, and the task frame's Rt (3, 3), pt (3).
    Written element by element into its five arrays (this is every kernel's first step)."""
    n = q.shape[0]
    c, tb, _, _ = _offsets(n, P)
    R = np.zeros((n, 3, 3), dtype=q.dtype)
    p = np.zeros((n, 3), dtype=q.dtype)
    z = np.zeros((n, 3), dtype=q.dtype)
    A = np.zeros((3, 3), dtype=q.dtype)  # R_{j-1} R_pl,j
    Rt = np.zeros((3, 3), dtype=q.dtype)
    pt = np.zeros(3, dtype=q.dtype)
    for j in range(n + 1):  # the joints, then the task frame (j = n)
        b = c + JOINT_COLS * j if j < n else tb
        tk = b + 12 if j < n else b + 9  # t_fixed, then u, then the length's index
        k = int(P[tk + 6])
        length = P[10 * n + k] if k >= 0 else 0.0
        t0, t1, t2 = (P[tk] + length * P[tk + 3], P[tk + 1] + length * P[tk + 4], P[tk + 2] + length * P[tk + 5])
        for r in range(3):
            if j == 0:
                A[r, 0], A[r, 1], A[r, 2] = P[b + 3 * r], P[b + 3 * r + 1], P[b + 3 * r + 2]
                o = t0 if r == 0 else (t1 if r == 1 else t2)
            else:
                Rp = R[j - 1]
                for col in range(3):
                    A[r, col] = Rp[r, 0] * P[b + col] + Rp[r, 1] * P[b + 3 + col] + Rp[r, 2] * P[b + 6 + col]
                o = p[j - 1, r] + Rp[r, 0] * t0 + Rp[r, 1] * t1 + Rp[r, 2] * t2
            if j < n:
                p[j, r] = o
            else:
                pt[r] = o
        if j == n:
            Rt[:, :] = A
            break
        a0, a1, a2 = P[b + 9], P[b + 10], P[b + 11]
        cq, sq = K.cos_(q[j]), K.sin_(q[j])
        v = 1.0 - cq
        # Rot(a, q) = cos I + sin [a]x + (1 - cos) a a^T; R_j = A Rot
        r00, r01, r02 = cq + v * a0 * a0, -sq * a2 + v * a0 * a1, sq * a1 + v * a0 * a2
        r10, r11, r12 = sq * a2 + v * a1 * a0, cq + v * a1 * a1, -sq * a0 + v * a1 * a2
        r20, r21, r22 = -sq * a1 + v * a2 * a0, sq * a0 + v * a2 * a1, cq + v * a2 * a2
        for r in range(3):
            x0, x1, x2 = A[r, 0], A[r, 1], A[r, 2]
            R[j, r, 0] = x0 * r00 + x1 * r10 + x2 * r20
            R[j, r, 1] = x0 * r01 + x1 * r11 + x2 * r21
            R[j, r, 2] = x0 * r02 + x1 * r12 + x2 * r22
            z[j, r] = x0 * a0 + x1 * a1 + x2 * a2  # A Rot a = A a
    return R, p, z, Rt, pt


@nb.njit(cache=True)
def _theta_sq(s):
    """theta^2 from s = 1 - cos(theta), by its series (s small)."""
    return s * (2.0 + s * (1.0 / 3.0 + s * (8.0 / 45.0 + s * (4.0 / 35.0))))


@nb.njit(cache=True)
def log3(R):
    """The rotation vector phi = log(R) (3,), for real or complex-stepped R, |phi| < pi."""
    tr = R[0, 0] + R[1, 1] + R[2, 2]
    s = 0.5 * (3.0 - tr)  # 1 - cos(theta)
    if s.real < SMALL:
        t2 = _theta_sq(s)
        f = 0.5 + t2 * (1.0 / 12.0 + t2 * (7.0 / 720.0 + t2 * (31.0 / 30240.0)))  # theta / (2 sin theta)
    else:
        th = acos_(1.0 - s)
        f = th / (2.0 * K.sin_(th))
    out = np.empty(3, dtype=R.dtype)
    out[0] = f * (R[2, 1] - R[1, 2])
    out[1] = f * (R[0, 2] - R[2, 0])
    out[2] = f * (R[1, 0] - R[0, 1])
    return out


@nb.njit(cache=True)
def jlog3(R):
    """Jlog(R) (3, 3) with d/dt log(R) = Jlog(R) w for dR/dt = R [w]x (pinocchio's Jlog3):
    alpha phi phi^T + d I + [phi]x / 2, d = theta sin(theta) / (2 (1 - cos theta)),
    alpha = 1 / theta^2 - sin(theta) / (2 theta (1 - cos theta))."""
    phi = log3(R)
    tr = R[0, 0] + R[1, 1] + R[2, 2]
    s = 0.5 * (3.0 - tr)
    if s.real < SMALL:
        t2 = _theta_sq(s)
        d = 1.0 - t2 * (1.0 / 12.0 + t2 * (1.0 / 720.0 + t2 * (1.0 / 30240.0)))
        alpha = 1.0 / 12.0 + t2 * (1.0 / 720.0 + t2 * (1.0 / 30240.0 + t2 * (1.0 / 1209600.0)))
    else:
        th = acos_(1.0 - s)
        st = K.sin_(th)
        d = th * st / (2.0 * s)
        alpha = 1.0 / (th * th) - st / (2.0 * th * s)
    J = np.empty((3, 3), dtype=R.dtype)
    for i in range(3):
        for j in range(3):
            J[i, j] = alpha * phi[i] * phi[j]
        J[i, i] += d
    J[0, 1] -= 0.5 * phi[2]
    J[0, 2] += 0.5 * phi[1]
    J[1, 0] += 0.5 * phi[2]
    J[1, 2] -= 0.5 * phi[0]
    J[2, 0] -= 0.5 * phi[1]
    J[2, 1] += 0.5 * phi[0]
    return J


@nb.njit(cache=True)
def _task(n, P, like):
    """(pose, the axes (k,), R_0 (3, 3) with the dtype of ``like``) of the task."""
    _, _, _, o = _offsets(n, P)
    pose = P[o] > 0.5
    k = int(P[o + 1])
    axes = np.empty(k, dtype=np.int64)
    for i in range(k):
        axes[i] = int(P[o + 2 + i])
    return pose, axes, _mat3(P, o + 5, like)


@nb.njit(cache=True)
def fk_any(q, P):
    """x = f(q) (m,): the task frame's position on the axes [m], or [p; log(R_0^T R)] [m, rad]."""
    n = q.shape[0]
    _, _, _, Rt, pt = frames(q, P)
    pose, axes, R0 = _task(n, P, q)
    if pose:
        x = np.empty(6, dtype=q.dtype)
        x[:3] = pt
        x[3:] = log3(_mtm(R0, Rt))  # phi = log(R_0^T R)
        return x
    x = np.empty(axes.shape[0], dtype=q.dtype)
    for i in range(axes.shape[0]):
        x[i] = pt[axes[i]]
    return x


@nb.njit(cache=True)
def jac_any(q, P):
    """J = dx/dtheta (m, n): world-aligned [z_j x (p - p_j)] on the axes, or with ``pose``
    [J_v; Jlog(R_0^T R) R^T J_w] (robots.urdf's analytic pose Jacobian)."""
    n = q.shape[0]
    _, p, z, Rt, pt = frames(q, P)
    pose, axes, R0 = _task(n, P, q)
    Jv = np.empty((3, n), dtype=q.dtype)
    Jw = np.empty((3, n), dtype=q.dtype)
    for j in range(n):
        Jv[:, j] = K.cross3(z[j], pt - p[j])
        Jw[:, j] = z[j]
    if pose:
        J = np.empty((6, n), dtype=q.dtype)
        J[:3] = Jv
        L = jlog3(_mtm(R0, Rt))
        for j in range(n):  # Jlog(R_0^T R) R^T w_j: the body-frame rate of the rotation vector
            J[3:, j] = _mv(L, _mtv(Rt, Jw[:, j].copy()))
        return J
    J = np.empty((axes.shape[0], n), dtype=q.dtype)
    for i in range(axes.shape[0]):
        J[i] = Jv[axes[i]]
    return J


@nb.njit(cache=True)
def djac_any(q, P):
    """dJ/dtheta_k (n, m, n), [k] along joint k, real or complex q: position rows only (the
    orientation rows of a pose task are NaN; the one caller, the manipulability sub-task,
    refuses m > 3). For k <= j: (z_k x z_j) x (p - p_j) + z_j x (z_k x (p - p_j)); for k > j:
    z_j x (z_k x (p - p_k))."""
    n = q.shape[0]
    _, p, z, _, pt = frames(q, P)
    pose, axes, _ = _task(n, P, q)
    m = 6 if pose else axes.shape[0]
    H = np.zeros((n, m, n), dtype=q.dtype)
    if pose:
        H[:, 3:, :] = np.nan
    for k in range(n):
        for j in range(n):
            if k <= j:
                d = K.cross3(K.cross3(z[k], z[j]), pt - p[j]) + K.cross3(z[j], K.cross3(z[k], pt - p[j]))
            else:
                d = K.cross3(z[j], K.cross3(z[k], pt - p[k]))
            if pose:
                H[k, :3, j] = d
            else:
                for i in range(axes.shape[0]):
                    H[k, i, j] = d[axes[i]]
    return H


@nb.njit(cache=True)
def origins_any(q, P):
    """Each joint's origin p (n, 3) [m] and axis z (n, 3) in the world frame, real or complex q
    (the elbow sub-task's points: controllers.law_kernels)."""
    _, p, z, _, _ = frames(q, P)
    return p, z


@nb.njit(cache=True)
def fk(q, P):
    return fk_any(q, P)


@nb.njit(cache=True)
def jac(q, P):
    return jac_any(q, P)


@nb.njit(cache=True)
def jdot(q, qd, P):
    """dJ/dt along qd (m, n): the complex-step directional derivative of J (exact to rounding)."""
    return jac_any(K.cdir(q, qd), P).imag / K.H_CS
