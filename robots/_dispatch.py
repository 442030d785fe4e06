"""Compiled dispatch on a robot's integer model id.

Compiled code (the plant integrator, later the compiled laws) reaches a built-in robot's kernels
through these functions. Calling compiled code from Python with first-class function arguments
costs ~100-400 us per call in numba (it types the function objects on every call); an integer
id and arrays cost ~1 us, and the functions stay cached on disk. Each built-in closed-form robot
has a ``model_id``; adding one means adding a branch to each function here.

The fixed arms use the generated, unrolled kernels (robots/_gen_*.py); the N-link arm uses its
generic forms.
"""

from __future__ import annotations

import numba as nb

from . import _gen_omni, _gen_omni2d, _gen_rrr, omni, planar_nlink, planar_rrr
from . import _kernels as K

OMNI, OMNI_2D, PLANAR_RRR, PLANAR_NLINK = 0, 1, 2, 3



@nb.njit(cache=True, inline="always")
def fk(model, q, P):
    if model == OMNI:
        return _gen_omni.fk3(q, P)
    elif model == OMNI_2D:
        return _gen_omni2d.fk2(q, P)
    elif model == PLANAR_RRR:
        return _gen_rrr.fk(q, P)
    elif model == PLANAR_NLINK:
        return planar_nlink.fk(q, P)
    raise ValueError("unknown model id")


@nb.njit(cache=True, inline="always")
def jac(model, q, P):
    if model == OMNI:
        return _gen_omni.jac3(q, P)
    elif model == OMNI_2D:
        return _gen_omni2d.jac2(q, P)
    elif model == PLANAR_RRR:
        return _gen_rrr.jac(q, P)
    elif model == PLANAR_NLINK:
        return planar_nlink.jac(q, P)
    raise ValueError("unknown model id")


@nb.njit(cache=True)
def jdot(model, q, qd, P):
    if model == OMNI:
        return _gen_omni.jdot3(q, qd, P)
    elif model == OMNI_2D:
        return _gen_omni2d.jdot2(q, qd, P)
    elif model == PLANAR_RRR:
        return _gen_rrr.jdot(q, qd, P)
    elif model == PLANAR_NLINK:
        return planar_nlink.jdot(q, qd, P)
    raise ValueError("unknown model id")


@nb.njit(cache=True)
def mass(model, q, P):
    if model == OMNI:
        return _gen_omni.mass3(q, P)
    elif model == OMNI_2D:
        return _gen_omni2d.mass2(q, P)
    elif model == PLANAR_RRR:
        return _gen_rrr.mass(q, P)
    elif model == PLANAR_NLINK:
        return planar_nlink.mass(q, P)
    raise ValueError("unknown model id")


@nb.njit(cache=True)
def coriolis(model, q, qd, P):
    if model == OMNI:
        return _gen_omni.coriolis3(q, qd, P)
    elif model == OMNI_2D:
        return _gen_omni2d.coriolis2(q, qd, P)
    elif model == PLANAR_RRR:
        return _gen_rrr.coriolis(q, qd, P)
    elif model == PLANAR_NLINK:
        return planar_nlink.coriolis(q, qd, P)
    raise ValueError("unknown model id")


@nb.njit(cache=True)
def gravity(model, q, P):
    if model == OMNI:
        return _gen_omni.gravity3(q, P)
    elif model == OMNI_2D:
        return _gen_omni2d.gravity2(q, P)
    elif model == PLANAR_RRR:
        return _gen_rrr.gravity(q, P)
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


@nb.njit(cache=True, inline="always")
def regressor(model, q, qd, v, a, P):
    if model == OMNI:
        return _gen_omni.regressor3(q, qd, v, a, P)
    elif model == OMNI_2D:
        return _gen_omni2d.regressor2(q, qd, v, a, P)
    elif model == PLANAR_RRR:
        return _gen_rrr.regressor(q, qd, v, a, P)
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


@nb.njit(cache=True, inline="always")
def forward_dynamics(model, q, qd, tau, P, fd):
    """qdd = M^-1 (tau - C qd - G - F_d qd), (2.33)-(2.34); NaN where M is not positive-definite."""
    if model == OMNI:
        return _gen_omni.accel3(q, qd, tau, P, fd)
    elif model == OMNI_2D:
        return _gen_omni2d.accel2(q, qd, tau, P, fd)
    elif model == PLANAR_RRR:
        return _gen_rrr.accel(q, qd, tau, P, fd)
    rhs = tau - coriolis(model, q, qd, P) @ qd - gravity(model, q, P) - fd * qd
    return K.cholesky_solve(mass(model, q, P), rhs)



@nb.njit(cache=True, inline="always")
def fk_any(model, q, P):
    """f(q) for real or complex q (complex steps through the kinematics, for exact derivatives)."""
    if model == OMNI:
        return omni._fk3(q, P)
    elif model == OMNI_2D:
        return omni._fk2(q, P)
    elif model == PLANAR_RRR:
        return planar_rrr._fk(q, P)
    return planar_nlink._fk(q, P)


@nb.njit(cache=True, inline="always")
def jac_any(model, q, P):
    """J(q) for real or complex q."""
    if model == OMNI:
        return omni._jac3(q, P)
    elif model == OMNI_2D:
        return omni._jac2(q, P)
    elif model == PLANAR_RRR:
        return planar_rrr._jac(q, P)
    return planar_nlink._jac(q, P)


@nb.njit(cache=True)
def djac_any(model, q, P):
    """dJ/dtheta_k, shape (n, m, n) ([k] along joint k), for real or complex q."""
    if model == OMNI:
        return omni._djac3(q, P)
    elif model == OMNI_2D:
        return omni._djac2(q, P)
    elif model == PLANAR_RRR:
        return planar_nlink.planar_djac(q, P[7:10])
    n = q.shape[0]
    return planar_nlink.planar_djac(q, P[4 * n : 5 * n])
