"""Compiled dispatch on a robot's integer model id.

Compiled code (the plant integrator, later the compiled laws) reaches a built-in robot's kernels
through these functions. Calling compiled code from Python with first-class function arguments
costs ~100-400 us per call in numba (it types the function objects on every call); an integer
id and arrays cost ~1 us, and the functions stay cached on disk. Each built-in closed-form robot
has a ``model_id``; adding one means adding a branch to each function here.
"""

from __future__ import annotations

import numba as nb

from . import _kernels as K
from . import omni, planar_nlink, planar_rrr

OMNI, OMNI_2D, PLANAR_RRR, PLANAR_NLINK = 0, 1, 2, 3



@nb.njit(cache=True)
def fk(model, q, P):
    if model == OMNI:
        return omni.fk3(q, P)
    elif model == OMNI_2D:
        return omni.fk2(q, P)
    elif model == PLANAR_RRR:
        return planar_rrr.fk(q, P)
    elif model == PLANAR_NLINK:
        return planar_nlink.fk(q, P)
    raise ValueError("unknown model id")


@nb.njit(cache=True)
def jac(model, q, P):
    if model == OMNI:
        return omni.jac3(q, P)
    elif model == OMNI_2D:
        return omni.jac2(q, P)
    elif model == PLANAR_RRR:
        return planar_rrr.jac(q, P)
    elif model == PLANAR_NLINK:
        return planar_nlink.jac(q, P)
    raise ValueError("unknown model id")


@nb.njit(cache=True)
def jdot(model, q, qd, P):
    if model == OMNI:
        return omni.jdot3(q, qd, P)
    elif model == OMNI_2D:
        return omni.jdot2(q, qd, P)
    elif model == PLANAR_RRR:
        return planar_rrr.jdot(q, qd, P)
    elif model == PLANAR_NLINK:
        return planar_nlink.jdot(q, qd, P)
    raise ValueError("unknown model id")


@nb.njit(cache=True)
def mass(model, q, P):
    if model == OMNI:
        return omni.mass3(q, P)
    elif model == OMNI_2D:
        return omni.mass2(q, P)
    elif model == PLANAR_RRR:
        return planar_rrr.mass(q, P)
    elif model == PLANAR_NLINK:
        return planar_nlink.mass(q, P)
    raise ValueError("unknown model id")


@nb.njit(cache=True)
def coriolis(model, q, qd, P):
    if model == OMNI:
        return omni.coriolis3(q, qd, P)
    elif model == OMNI_2D:
        return omni.coriolis2(q, qd, P)
    elif model == PLANAR_RRR:
        return planar_rrr.coriolis(q, qd, P)
    elif model == PLANAR_NLINK:
        return planar_nlink.coriolis(q, qd, P)
    raise ValueError("unknown model id")


@nb.njit(cache=True)
def gravity(model, q, P):
    if model == OMNI:
        return omni.gravity3(q, P)
    elif model == OMNI_2D:
        return omni.gravity2(q, P)
    elif model == PLANAR_RRR:
        return planar_rrr.gravity(q, P)
    elif model == PLANAR_NLINK:
        return planar_nlink.gravity(q, P)
    raise ValueError("unknown model id")


@nb.njit(cache=True)
def potential(model, q, P):
    if model == OMNI:
        return omni.potential3(q, P)
    elif model == OMNI_2D:
        return omni.potential2(q, P)
    elif model == PLANAR_RRR:
        return planar_rrr.potential(q, P)
    elif model == PLANAR_NLINK:
        return planar_nlink.potential(q, P)
    raise ValueError("unknown model id")


@nb.njit(cache=True)
def regressor(model, q, qd, v, a, P):
    if model == OMNI:
        return omni.regressor3(q, qd, v, a, P)
    elif model == OMNI_2D:
        return omni.regressor2(q, qd, v, a, P)
    elif model == PLANAR_RRR:
        return planar_rrr.regressor(q, qd, v, a, P)
    elif model == PLANAR_NLINK:
        return planar_nlink.regressor(q, qd, v, a, P)
    raise ValueError("unknown model id")


@nb.njit(cache=True)
def vel_regressor(model, q, qd, P):
    if model == OMNI:
        return omni.vel_regressor3(q, qd, P)
    elif model == OMNI_2D:
        return omni.vel_regressor2(q, qd, P)
    elif model == PLANAR_RRR:
        return planar_rrr.vel_regressor(q, qd, P)
    elif model == PLANAR_NLINK:
        return planar_nlink.vel_regressor(q, qd, P)
    raise ValueError("unknown model id")



@nb.njit(cache=True)
def forward_dynamics(model, q, qd, tau, P, fd):
    """qdd = M^-1 (tau - C qd - G - F_d qd), (2.33)-(2.34); NaN where M is not positive-definite."""
    rhs = tau - coriolis(model, q, qd, P) @ qd - gravity(model, q, P) - fd * qd
    return K.cholesky_solve(mass(model, q, P), rhs)

