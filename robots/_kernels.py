"""Compiled building blocks shared by the closed-form robot models.

Every built-in robot is written once as a few *raw* closed forms that accept real or complex
joint vectors (forward kinematics, Jacobian, the mass-matrix basis, the gravity basis). All
derived quantities are built here from those forms, generically and exactly:

* the mass matrix :math:`M(\\theta) = \\sum_i \\phi_i B_i(\\theta)` is linear in the dynamic
  parameters :math:`\\phi` (Property 5, (2.38)), so a robot gives the basis
  :math:`B \\in \\mathbb{R}^{p \\times n \\times n}`;
* :math:`\\partial M / \\partial \\theta_k` comes from a complex-step derivative of the basis,
  which is exact to rounding (no subtractive cancellation), and the Coriolis matrix is built
  from it with Christoffel symbols of the first kind (see docs/model-notes.md: the printed
  Coriolis matrices (2.52) and (2.60) violate Property 4 (2.37); the Christoffel form satisfies
  it to rounding);
* :math:`\\dot J = \\sum_k \\partial J/\\partial\\theta_k \\dot\\theta_k` is the complex-step
  directional derivative of :math:`J` along :math:`\\dot\\theta`, exact to rounding;
* the dynamic regressor of (2.38)/(3.8) is assembled column by column from the bases.

The robot-level kernels take and return the types of the signatures defined below (documented
there; they are compiled lazily, at their first call, and cached on disk, so importing a robot
compiles and loads nothing; cheap to call from Python). Compiled code reaches them through
``robots.dispatch``, by the robot's integer model id. Conventions: SI units, joint vectors of shape (n,), task vectors (m,).
"""

from __future__ import annotations

import warnings

import numba as nb
import numpy as np
from numba import types as nt

warnings.filterwarnings("ignore", category=nb.NumbaExperimentalFeatureWarning)

#: Complex-step size. Any tiny value works: the derivative is Im f(x + i h) / h, exact to rounding.
H_CS = 1e-30

_V = nt.float64[::1]
_M = nt.float64[:, ::1]

#: Signatures of the robot kernels (P is the robot's packed parameter vector).
SIG_FK = _V(_V, _V)  # fk(q, P) -> x (m,)
SIG_JAC = _M(_V, _V)  # jac(q, P) -> J (m, n)
SIG_JDOT = _M(_V, _V, _V)  # jdot(q, qd, P) -> dJ/dt (m, n)
SIG_MASS = _M(_V, _V)  # mass(q, P) -> M (n, n)
SIG_COR = _M(_V, _V, _V)  # coriolis(q, qd, P) -> C (n, n)
SIG_GRAV = _V(_V, _V)  # gravity(q, P) -> G (n,)
SIG_POT = nt.float64(_V, _V)  # potential(q, P) -> U [J]
SIG_REG = _M(_V, _V, _V, _V, _V)  # regressor(q, qd, v, a, P) -> Y (n, p_dyn + n)
SIG_VREG = _M(_V, _V, _V)  # vel_regressor(q, qd, P) -> W_j (m, p_kin)

KERNEL_SIGNATURES = (SIG_FK, SIG_JAC, SIG_JDOT, SIG_MASS, SIG_COR, SIG_GRAV, SIG_POT, SIG_REG, SIG_VREG)


@nb.njit(cache=True)
def cstep(q, k):
    """Return q as complex with an imaginary perturbation H_CS on joint k."""
    qc = q.astype(np.complex128)
    qc[k] += 1j * H_CS
    return qc


@nb.njit(cache=True)
def cdir(q, qd):
    """Return q + i H_CS qd, for a complex-step directional derivative along qd."""
    return q.astype(np.complex128) + 1j * H_CS * qd


@nb.njit(cache=True)
def contract(basis, phi):
    """Sum_i phi_i basis[i]: basis (p, n, n) -> (n, n)."""
    p, n, _ = basis.shape
    out = np.zeros((n, n))
    for i in range(p):
        if phi[i] != 0.0:
            out += phi[i] * basis[i]
    return out


@nb.njit(cache=True)
def contract_vec(basis, phi):
    """Sum_i phi_i basis[i]: basis (p, n) -> (n,)."""
    p, n = basis.shape
    out = np.zeros(n)
    for i in range(p):
        out += phi[i] * basis[i]
    return out


@nb.njit(cache=True)
def christoffel(dM, qd):
    """Coriolis matrix from mass-matrix derivatives (Christoffel symbols of the first kind).

    C_ij = sum_k 1/2 (dM_ij/dq_k + dM_ik/dq_j - dM_jk/dq_i) qd_k.

    Parameters: dM, shape (n, n, n), dM[k] = dM/dq_k; qd, shape (n,) [rad/s].
    Returns C, shape (n, n) [kg m^2/s]. With it, dM/dt - 2C is skew-symmetric (2.37) and
    C(q, a) b = C(q, b) a (Property 7, (2.43)).
    """
    n = qd.shape[0]
    C = np.zeros((n, n))
    for i in range(n):
        for j in range(n):
            s = 0.0
            for k in range(n):
                s += (dM[k, i, j] + dM[j, i, k] - dM[i, j, k]) * qd[k]
            C[i, j] = 0.5 * s
    return C


@nb.njit(cache=True)
def regressor_from_bases(B, dB, Gb, qd, v, a):
    """Dynamic regressor, (2.38) and (3.8): Y phi = M a + C(q, qd) v + G + F_d qd.

    B (p, n, n) mass basis; dB (n, p, n, n) its joint derivatives; Gb (p, n) gravity basis.
    Returns Y of shape (n, p + n): the p dynamic columns, then n viscous-friction columns
    diag(qd) (used only when the friction coefficients are part of phi).
    """
    p, n, _ = B.shape
    Y = np.zeros((n, p + n))
    dMi = np.empty((n, n, n))
    for i in range(p):
        for k in range(n):
            dMi[k] = dB[k, i]
        Ci = christoffel(dMi, qd)
        Y[:, i] = B[i] @ a + Ci @ v + Gb[i]
    for j in range(n):
        Y[j, p + j] = qd[j]
    return Y


@nb.njit(cache=True)
def cross3(a, b):
    """a x b (3,) for 3-vectors of one dtype (real or complex-step)."""
    out = np.zeros(3, dtype=a.dtype)
    out[0] = a[1] * b[2] - a[2] * b[1]
    out[1] = a[2] * b[0] - a[0] * b[2]
    out[2] = a[0] * b[1] - a[1] * b[0]
    return out


@nb.njit(cache=True)
def dot3(a, b):
    """a . b of 3-vectors (no conjugate: complex-step safe)."""
    return a[0] * b[0] + a[1] * b[1] + a[2] * b[2]


@nb.njit(cache=True)
def cholesky_solve(A, b):
    """Solve A x = b for a small symmetric positive-definite A (n <= ~10); A and b unchanged.

    Returns x filled with NaN when A is not positive-definite, so that callers can report it
    (the Omni's mass matrix (2.49) is indefinite outside its workspace).
    """
    return spd_solve_inplace(A.copy(), b.copy())


@nb.njit(cache=True)
def spd_solve_inplace(A, b):
    """:func:`cholesky_solve` with no allocation, for callers that own A and b: A's lower
    triangle becomes the Cholesky factor L (A = L L^T) and b becomes x, which is returned
    (NaN-filled when A is not positive-definite)."""
    n = b.shape[0]
    for j in range(n):
        s = A[j, j]
        for k in range(j):
            s -= A[j, k] * A[j, k]
        if not s > 0.0:
            b[:] = np.nan
            return b
        d = np.sqrt(s)
        A[j, j] = d
        for i in range(j + 1, n):
            t = A[i, j]
            for k in range(j):
                t -= A[i, k] * A[j, k]
            A[i, j] = t / d
    for i in range(n):  # L y = b, y in b
        t = b[i]
        for k in range(i):
            t -= A[i, k] * b[k]
        b[i] = t / A[i, i]
    for i in range(n - 1, -1, -1):  # L^T x = y, x in b
        t = b[i]
        for k in range(i + 1, n):
            t -= A[k, i] * b[k]
        b[i] = t / A[i, i]
    return b


def sin_(x):
    """sin for real x, or for a complex-step argument a + i b with |b| tiny:
    sin a + i b cos a (exact: cosh b = 1 and sinh b = b in floating point for |b| <= 1e-20).
    Two real trig calls instead of libm's complex sine. Compiled code only (see overloads)."""
    return np.sin(x)


def cos_(x):
    """cos for real x, or cos a - i b sin a for a complex-step argument (see sin_)."""
    return np.cos(x)


def atan2_(y, x):
    """atan2 for real y, x, or for complex-step arguments a + i b (b tiny):
    atan2(a_y, a_x) + i (a_x b_y - a_y b_x) / (a_x^2 + a_y^2). Compiled code only."""
    return np.arctan2(y, x)


@nb.extending.overload(atan2_)
def _ov_atan2(y, x):
    if isinstance(y, nt.Complex) or isinstance(x, nt.Complex):
        def impl(y, x):
            yc, xc = complex(y), complex(x)
            d = xc.real * xc.real + yc.real * yc.real
            return complex(np.arctan2(yc.real, xc.real), (xc.real * yc.imag - yc.real * xc.imag) / d)
        return impl
    return lambda y, x: np.arctan2(y, x)


@nb.extending.overload(sin_)
def _ov_sin(x):
    if isinstance(x, nt.Complex):
        def impl(x):
            return complex(np.sin(x.real), x.imag * np.cos(x.real))
        return impl
    return lambda x: np.sin(x)


@nb.extending.overload(cos_)
def _ov_cos(x):
    if isinstance(x, nt.Complex):
        def impl(x):
            return complex(np.cos(x.real), -x.imag * np.sin(x.real))
        return impl
    return lambda x: np.cos(x)
