"""Compiled core of :class:`server.realtime.safety.Safety` (one call per arm per tick)."""

from __future__ import annotations

import numba as nb
import numpy as np

from controllers.teleop_kernel import small_inv


@nb.njit(cache=True)
def apply(tau, tau_max, prev, step, JT, allowed):
    """Saturate at +-tau_max, scale so that |f| <= allowed where JT f = tau (JT empty: no force
    limit), then rate-limit to prev +- step. Returns (out, |f| of the saturated torque,
    flags [saturated, force_limited, rate_limited])."""
    n = tau.shape[0]
    out = np.empty(n)
    flags = np.zeros(3)
    for i in range(n):
        v = min(max(tau[i], -tau_max[i]), tau_max[i])
        if v != tau[i]:
            flags[0] = 1.0
        out[i] = v
    fmag = 0.0
    if JT.shape[0] == n and JT.shape[1] == n:
        Ji = small_inv(JT)  # tau = J^T f; a singular J^T gives a non-finite |f| and no scaling
        s = 0.0
        for i in range(n):
            fi = 0.0
            for j in range(n):
                fi += Ji[i, j] * out[j]
            s += fi * fi
        fmag = np.sqrt(s)
        if np.isfinite(fmag) and fmag > allowed and fmag > 0.0:
            c = allowed / fmag
            for i in range(n):
                out[i] *= c
            flags[1] = 1.0
    for i in range(n):
        lo = prev[i] - step[i]
        hi = prev[i] + step[i]
        v = min(max(out[i], lo), hi)
        if v != out[i]:
            flags[2] = 1.0
        out[i] = v
    return out, fmag, flags
