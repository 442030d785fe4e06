"""Small dense linear algebra for the compiled laws, by loops: numba's ``@`` and ``np.linalg``
go through BLAS and LAPACK, slow at the sizes here (n <= 7 joints, m <= 6 task coordinates).

Every function works on real arrays and, without conjugation or absolute values of complex
numbers, on complex ones: the laws of Chapters 3-4 differentiate through them by complex step
(:mod:`controllers.law_kernels`).
"""

from __future__ import annotations

import numba as nb
import numpy as np

from robots import H_CS


@nb.njit(cache=True)
def mv(A, x):
    """A x for small matrices, by loops (numba's @ goes through BLAS, slow at this size).
    Same dtype for A and x (real, or complex under complex step)."""
    r, c = A.shape
    out = np.zeros(r, dtype=A.dtype)
    for i in range(r):
        s = out[i]
        for j in range(c):
            s += A[i, j] * x[j]
        out[i] = s
    return out


@nb.njit(cache=True)
def mtv(A, x):
    """A^T x for small matrices, by loops."""
    r, c = A.shape
    out = np.zeros(c, dtype=A.dtype)
    for i in range(r):
        for j in range(c):
            out[j] += A[i, j] * x[i]
    return out


@nb.njit(cache=True)
def mm(A, B):
    """A B for small matrices, by loops."""
    r, k = A.shape
    c = B.shape[1]
    out = np.zeros((r, c), dtype=A.dtype)
    for i in range(r):
        for j in range(c):
            s = out[i, j]
            for t in range(k):
                s += A[i, t] * B[t, j]
            out[i, j] = s
    return out


@nb.njit(cache=True)
def mmt(A):
    """A A^T (plain transpose, no conjugation), by loops."""
    r, k = A.shape
    out = np.zeros((r, r), dtype=A.dtype)
    for i in range(r):
        for j in range(i, r):
            s = out[i, j]
            for t in range(k):
                s += A[i, t] * A[j, t]
            out[i, j] = s
            out[j, i] = s
    return out


@nb.njit(cache=True)
def solve_sym(A, B):
    """X = A^-1 B for a small symmetric A with positive-definite real part (LDL^T, no
    conjugation: valid under complex step). B is (k, c)."""
    k = A.shape[0]
    L = np.zeros((k, k), dtype=A.dtype)
    d = np.zeros(k, dtype=A.dtype)
    for j in range(k):
        s = A[j, j]
        for r in range(j):
            s = s - L[j, r] * L[j, r] * d[r]
        d[j] = s
        L[j, j] = 1.0
        for i in range(j + 1, k):
            t = A[i, j]
            for r in range(j):
                t = t - L[i, r] * L[j, r] * d[r]
            L[i, j] = t / d[j]
    X = B.copy()
    c = B.shape[1]
    for col in range(c):
        for i in range(k):
            for r in range(i):
                X[i, col] = X[i, col] - L[i, r] * X[r, col]
        for i in range(k):
            X[i, col] = X[i, col] / d[i]
        for i in range(k - 1, -1, -1):
            for r in range(i + 1, k):
                X[i, col] = X[i, col] - L[r, i] * X[r, col]
    return X


@nb.njit(cache=True)
def cstep_vec(a, b):
    """a + i H_CS b (one allocation): a point advanced along b by a complex step."""
    out = np.empty(a.shape[0], dtype=np.complex128)
    for i in range(a.shape[0]):
        out[i] = complex(a[i], H_CS * b[i])
    return out


@nb.njit(cache=True)
def right_pinv(J):
    """J^+ = J^T (J J^T)^-1 (n, m) for full row rank J (m, n), m <= 3 by the adjugate of
    J J^T, larger m by LDL^T. No conjugation: valid under complex step."""
    m = J.shape[0]
    A = mmt(J)
    Ai = np.empty((m, m), dtype=J.dtype)
    if m == 1:
        Ai[0, 0] = 1.0 / A[0, 0]
    elif m == 2:
        inv = 1.0 / (A[0, 0] * A[1, 1] - A[0, 1] * A[0, 1])  # one (complex) division, not three
        Ai[0, 0] = A[1, 1] * inv
        Ai[1, 1] = A[0, 0] * inv
        Ai[0, 1] = -A[0, 1] * inv
        Ai[1, 0] = Ai[0, 1]
    elif m == 3:
        c00 = A[1, 1] * A[2, 2] - A[1, 2] * A[1, 2]
        c01 = A[0, 2] * A[1, 2] - A[0, 1] * A[2, 2]
        c02 = A[0, 1] * A[1, 2] - A[0, 2] * A[1, 1]
        c11 = A[0, 0] * A[2, 2] - A[0, 2] * A[0, 2]
        c12 = A[0, 1] * A[0, 2] - A[0, 0] * A[1, 2]
        c22 = A[0, 0] * A[1, 1] - A[0, 1] * A[0, 1]
        inv = 1.0 / (A[0, 0] * c00 + A[0, 1] * c01 + A[0, 2] * c02)  # 1 / det
        Ai[0, 0], Ai[0, 1], Ai[0, 2] = c00 * inv, c01 * inv, c02 * inv
        Ai[1, 0], Ai[1, 1], Ai[1, 2] = Ai[0, 1], c11 * inv, c12 * inv
        Ai[2, 0], Ai[2, 1], Ai[2, 2] = Ai[0, 2], Ai[1, 2], c22 * inv
    else:
        Ai = solve_sym(A, np.eye(m).astype(J.dtype))
    return mm(J.T, Ai)


@nb.njit(cache=True)
def solve_general(A, b):
    """x = A^-1 b (Gaussian elimination, pivoting on the real parts) and the smallest pivot's
    real magnitude, a singularity measure of A."""
    n = A.shape[0]
    M = A.copy()
    x = b.copy()
    smallest = np.inf
    for j in range(n):
        p = j
        for i in range(j + 1, n):
            if abs(M[i, j].real) > abs(M[p, j].real):
                p = i
        if p != j:
            for c in range(n):
                tmp = M[j, c]
                M[j, c] = M[p, c]
                M[p, c] = tmp
            tmp2 = x[j]
            x[j] = x[p]
            x[p] = tmp2
        piv = M[j, j]
        smallest = min(smallest, abs(piv.real))
        if piv.real == 0.0:
            return x * np.nan, 0.0
        for i in range(j + 1, n):
            f = M[i, j] / piv
            for c in range(j, n):
                M[i, c] = M[i, c] - f * M[j, c]
            x[i] = x[i] - f * x[j]
    for i in range(n - 1, -1, -1):
        s = x[i]
        for c in range(i + 1, n):
            s = s - M[i, c] * x[c]
        x[i] = s / M[i, i]
    return x, smallest
