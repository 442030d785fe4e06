"""Compiled evaluation of reference trajectories: the value and its first three time derivatives.

Two packed forms (``R``, float64 array), produced by ``controllers.trajectories``:

* kind 0, sums of ramped sines: per axis i,
  ``x_i(t) = c_i + sum_k a_k sin(w_k t + ph_k) g_k(t)`` with ``g_k = 1 - exp(-lam_k t)``
  (``lam_k = 0``: g = 1). Covers (3.40), (4.27), (5.39) and (6.11).
  R = [m, nterms, c (m), then per term: axis, a, w, ph, lam].
* kind 1, piecewise polynomials (min-jerk moves through waypoints, cubic splines of CSV samples):
  R = [m, nseg, deg, breaks (nseg + 1), coefficients (nseg, deg + 1, m), highest power first];
  held constant (zero derivatives) outside the breaks.
"""

from __future__ import annotations

import numba as nb
import numpy as np

SINES, PPOLY = 0, 1


@nb.njit(cache=True)
def traj_eval(kind, R, t):
    """Array (4, m): x_d(t), its first, second and third derivative [m, m/s, m/s^2, m/s^3]."""
    m = int(R[0])
    out = np.zeros((4, m))
    if kind == SINES:
        nterms = int(R[1])
        for i in range(m):
            out[0, i] = R[2 + i]
        base = 2 + m
        for k in range(nterms):
            o = base + 5 * k
            ax, a, w, ph, lam = int(R[o]), R[o + 1], R[o + 2], R[o + 3], R[o + 4]
            s0 = np.sin(w * t + ph)
            c0 = np.cos(w * t + ph)
            s = (s0, w * c0, -w * w * s0, -w * w * w * c0)
            if lam > 0.0:
                ex = np.exp(-lam * t)
                g = (1.0 - ex, lam * ex, -lam * lam * ex, lam * lam * lam * ex)
            else:
                g = (1.0, 0.0, 0.0, 0.0)
            out[0, ax] += a * s[0] * g[0]
            out[1, ax] += a * (s[1] * g[0] + s[0] * g[1])
            out[2, ax] += a * (s[2] * g[0] + 2.0 * s[1] * g[1] + s[0] * g[2])
            out[3, ax] += a * (s[3] * g[0] + 3.0 * s[2] * g[1] + 3.0 * s[1] * g[2] + s[0] * g[3])
    else:
        nseg, deg = int(R[1]), int(R[2])
        br = R[3 : 3 + nseg + 1]
        co = R[3 + nseg + 1 :]
        hold = False
        tt = t
        if t <= br[0]:
            tt = br[0]
            hold = True
        elif t >= br[nseg]:
            tt = br[nseg]
            hold = True
        seg = 0
        while seg < nseg - 1 and tt >= br[seg + 1]:
            seg += 1
        dtau = tt - br[seg]
        for i in range(m):
            # Horner for the value and derivatives
            vals = np.zeros(4)
            for j in range(deg + 1):
                c = co[(seg * (deg + 1) + j) * m + i]
                p = deg - j  # power
                for d in range(4):
                    if p >= d:
                        f = 1.0
                        for r in range(d):
                            f *= p - r
                        vals[d] += c * f * dtau ** (p - d)
            out[0, i] = vals[0]
            if not hold:
                for d in range(1, 4):
                    out[d, i] = vals[d]
    return out
