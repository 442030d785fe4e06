"""Planar 3-DOF RRR arm of Section 2.2.2, (2.54)-(2.61).

Moves in a horizontal plane (no gravity, as in the thesis); task x = [X, Y] end-effector
position [m], so the arm is redundant by one DOF. Joint order theta1..theta3 from the base,
relative angles.

Model corrections (docs/model-notes.md):

* M13 is printed ``p7 (c3 + c23)`` in (2.59); the physical lumped form is
  ``M13 = p5 + p7 (c3 + c23)``. We use the corrected entry.
* The printed Coriolis matrix (2.60) breaks Property 4; C comes from Christoffel symbols of the
  corrected M (``robots._kernels.christoffel``). It stays linear in p1..p7.

Dynamic parameters phi = [p1..p7] of (2.61) [kg m^2]; kinematic parameters [l1, l2, l3] [m].
Packed kernel parameters P = [p1..p7, l1, l2, l3].
"""

from __future__ import annotations

import numba as nb
import numpy as np

from . import _kernels as K
from .base import Limits, Robot, kernels_of
from .generated import rrr as G

NP = 7  # dynamic parameters
NQ = 3

#: (2.61) [kg m^2]
P_THESIS = (21.3e-3, 2.9e-3, 43.3e-3, 17.7e-3, 1.7e-3, 10.6e-3, 1.5e-3)
#: (2.54): l1 = l2 = l3 = 0.127 m
L_THESIS = (0.127, 0.127, 0.127)


@nb.njit(cache=True)
def _fk(q, P):
    l1, l2, l3 = P[NP], P[NP + 1], P[NP + 2]
    a1 = q[0]
    a12 = q[0] + q[1]
    a123 = a12 + q[2]
    x = np.empty(2, dtype=q.dtype)
    x[0] = l1 * K.cos_(a1) + l2 * K.cos_(a12) + l3 * K.cos_(a123)  # (2.54)
    x[1] = l1 * K.sin_(a1) + l2 * K.sin_(a12) + l3 * K.sin_(a123)
    return x


@nb.njit(cache=True)
def _jac(q, P):
    l1, l2, l3 = P[NP], P[NP + 1], P[NP + 2]
    a1 = q[0]
    a12 = q[0] + q[1]
    a123 = a12 + q[2]
    s1, s12, s123 = K.sin_(a1), K.sin_(a12), K.sin_(a123)
    c1, c12, c123 = K.cos_(a1), K.cos_(a12), K.cos_(a123)
    J = np.empty((2, 3), dtype=q.dtype)  # (2.55)
    J[0, 0] = -l1 * s1 - l2 * s12 - l3 * s123
    J[0, 1] = -l2 * s12 - l3 * s123
    J[0, 2] = -l3 * s123
    J[1, 0] = l1 * c1 + l2 * c12 + l3 * c123
    J[1, 1] = l2 * c12 + l3 * c123
    J[1, 2] = l3 * c123
    return J


@nb.njit(cache=True)
def _mass_basis(q, P):
    """B (7, 3, 3) with M = sum_i p_i B_i, (2.59) with the M13 correction."""
    c2 = K.cos_(q[1])
    c3 = K.cos_(q[2])
    c23 = K.cos_(q[1] + q[2])
    B = np.zeros((NP, 3, 3), dtype=q.dtype)
    # p1: M11 = p1 c2
    B[0, 0, 0] = c2
    # p2: M11 += p2 (c3 + c23); M12 += p2 c3; M22 += p2 c3
    B[1, 0, 0] = c3 + c23
    B[1, 0, 1] = c3
    B[1, 1, 0] = c3
    B[1, 1, 1] = c3
    # p3: M11 += p3
    B[2, 0, 0] = 1.0
    # p4: M12 += p4; M22 += p4
    B[3, 0, 1] = 1.0
    B[3, 1, 0] = 1.0
    B[3, 1, 1] = 1.0
    # p5: M23 += p5; M33 = p5; M13 += p5 (the correction in docs/model-notes.md)
    B[4, 1, 2] = 1.0
    B[4, 2, 1] = 1.0
    B[4, 2, 2] = 1.0
    B[4, 0, 2] = 1.0
    B[4, 2, 0] = 1.0
    # p6: M12 += p6 c2
    B[5, 0, 1] = c2
    B[5, 1, 0] = c2
    # p7: M12 += p7 c23; M23 += p7 c3; M13 += p7 (c3 + c23)
    B[6, 0, 1] = c23
    B[6, 1, 0] = c23
    B[6, 1, 2] = c3
    B[6, 2, 1] = c3
    B[6, 0, 2] = c3 + c23
    B[6, 2, 0] = c3 + c23
    return B


@nb.njit(cache=True)
def _dmass_basis(q, P):
    dB = np.empty((NQ, NP, NQ, NQ))
    for k in range(NQ):
        dB[k] = _mass_basis(K.cstep(q, k), P).imag / K.H_CS
    return dB


@nb.njit(cache=True)
def fk(q, P):
    return _fk(q, P)


@nb.njit(cache=True)
def jac(q, P):
    return _jac(q, P)


@nb.njit(cache=True)
def jdot(q, qd, P):
    return _jac(K.cdir(q, qd), P).imag / K.H_CS


@nb.njit(cache=True)
def mass(q, P):
    return K.contract(_mass_basis(q, P), P[:NP])


@nb.njit(cache=True)
def coriolis(q, qd, P):
    dM = np.empty((NQ, NQ, NQ))
    dB = _dmass_basis(q, P)
    for k in range(NQ):
        dM[k] = K.contract(dB[k], P[:NP])
    return K.christoffel(dM, qd)


@nb.njit(cache=True)
def gravity(q, P):
    return np.zeros(NQ)  # horizontal plane (Section 2.2.2)


@nb.njit(cache=True)
def potential(q, P):
    return 0.0


@nb.njit(cache=True)
def regressor(q, qd, v, a, P):
    return K.regressor_from_bases(_mass_basis(q, P), _dmass_basis(q, P), np.zeros((NP, NQ)), qd, v, a)


@nb.njit(cache=True)
def vel_regressor(q, qd, P):
    """W_j with W_j [l1, l2, l3] = J qd (Property 1, (2.29))."""
    w1 = qd[0]
    w12 = qd[0] + qd[1]
    w123 = w12 + qd[2]
    a1 = q[0]
    a12 = q[0] + q[1]
    a123 = a12 + q[2]
    W = np.empty((2, 3))
    W[0, 0] = -np.sin(a1) * w1
    W[0, 1] = -np.sin(a12) * w12
    W[0, 2] = -np.sin(a123) * w123
    W[1, 0] = np.cos(a1) * w1
    W[1, 1] = np.cos(a12) * w12
    W[1, 2] = np.cos(a123) * w123
    return W


class PlanarRRR(Robot):
    """Planar 3-DOF RRR arm of Section 2.2.2 (redundant for the 2-D position task)."""

    model_id = 2  # robots.dispatch.PLANAR_RRR
    name = "planar_rrr"
    description = "Planar 3-DOF RRR arm, Section 2.2.2, (2.54)-(2.61), M13 corrected"
    n = 3
    m = 2
    joint_names = ("theta1", "theta2", "theta3")
    task_names = ("X", "Y")
    phi_dyn_names = ("p1", "p2", "p3", "p4", "p5", "p6", "p7")
    kin_names = ("l1", "l2", "l3")
    #: Joint ranges of a physical planar arm (links may not fold onto each other); torque limit
    #: 0.3 N m, the saturation with which docs/model-notes.md shows the Ch4 gains still converge (the
    #: motors' nominal continuous torque is 78.2 mN m, Section 2.2.2).
    limits = Limits(
        q_min=np.array([-np.pi, -2.8, -2.8]),
        q_max=np.array([np.pi, 2.8, 2.8]),
        tau_max=np.array([0.3, 0.3, 0.3]),
    )
    #: generated, unrolled kernels; ``reference_kernels`` are the generic forms they are tested against
    kernels = kernels_of(G.fk, G.jac, G.jdot, G.mass, G.coriolis, G.gravity, potential, G.regressor, vel_regressor)
    reference_kernels = kernels_of(fk, jac, jdot, mass, coriolis, gravity, potential, regressor, vel_regressor)
    urdf_path = "planar_rrr.urdf"

    def __init__(self, phi_dyn=P_THESIS, phi_kin=L_THESIS, fd=None, regress_friction=False, limits=None):
        super().__init__(phi_dyn, phi_kin, fd, regress_friction, limits)


# -- A physical arm close to the lumped model, for the URDF and the 3D view --------------------
# A physical arm with equal links needs p1 = 2 p6 and p2 = 2 p7; the printed (rounded) values
# miss these by 0.5 % and 3 % (docs/model-notes.md), so a URDF matches (2.59) only to a few percent.
def physical_parameters(p=P_THESIS, l=0.127, m=(0.5, 0.6, 0.1), lc1=0.0635):
    """Masses, centre-of-mass distances and inertias (about the COM) of a physical planar 3R arm
    with equal links l [m] reproducing p3..p7 exactly (p1 and p2 then follow as 2 p6 and 2 p7).

    Returns dict with keys m (3,), lc (3,), I (3,) in [kg], [m], [kg m^2].
    """
    _p1, _p2, p3, p4, p5, p6, p7 = p
    m1, m2, m3 = m
    lc3 = p7 / (m3 * l)
    I3 = p5 - m3 * lc3**2
    A2 = p4 - p5 - m3 * l**2
    lc2 = (p6 - m3 * l**2) / (m2 * l)
    I2 = A2 - m2 * lc2**2
    A1 = p3 - A2 - p5 - m2 * l**2 - 2 * m3 * l**2
    I1 = A1 - m1 * lc1**2
    out = {"m": np.array(m, float), "lc": np.array([lc1, lc2, lc3]), "I": np.array([I1, I2, I3])}
    if np.any(out["I"] <= 0) or np.any(out["lc"] <= 0):
        raise ValueError(f"no physical arm for these choices: {out}")
    return out


def lumped_from_physical(mass_, lc, inertia, l=0.127):
    """The lumped p1..p7 of (2.59) for a physical planar 3R arm with equal links l."""
    _m1, m2, m3 = mass_
    a1, a2, a3 = (inertia[i] + mass_[i] * lc[i] ** 2 for i in range(3))
    p5 = a3
    p7 = m3 * l * lc[2]
    p6 = m2 * l * lc[1] + m3 * l**2
    p4 = a2 + a3 + m3 * l**2
    p3 = a1 + a2 + a3 + m2 * l**2 + 2 * m3 * l**2
    return np.array([2 * p6, 2 * p7, p3, p4, p5, p6, p7])
