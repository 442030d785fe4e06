"""A planar N-link revolute arm built from physical link parameters.

For the hyper-redundant arms named as future work in Section 9.1. Joint i rotates about the
plane normal; angles are relative (phi_i = theta_1 + ... + theta_i is link i's absolute angle).
Task x = [X, Y] end-effector position [m]. Gravity g [m/s^2] acts along -Y of the plane
(g = 0: the arm moves in a horizontal plane, like the thesis's RRR arm).

Per link i the dynamic parameters, linear in the model (Property 5), are
``[m_i, m_i c_x,i, m_i c_y,i, I_o,i]``: mass [kg], first moments of mass in the link frame
[kg m] (the centre of mass at (c_x, c_y) from joint i, c_x along the link) and the inertia
about joint i's axis [kg m^2]. phi = those 4 N values; kinematic parameters = the N link
lengths [m]. Packed P = [phi (4N), l (N), g].

With link frame origin o_i (joint i), u(a) = [cos a, sin a], u'(a) = [-sin a, cos a],
J_o,i the Jacobian of o_i and a_i = [1..1, 0..0] (ones up to joint i), the kinetic energy
``1/2 m |v_o|^2 + w (v_o . R[-mc_y, mc_x]) + 1/2 I_o w^2`` gives the mass-matrix basis

* m_i: J_o^T J_o;  I_o,i: a a^T;
* m c_x,i: a u^T + u a^T with u = J_o^T u'(phi_i);
* m c_y,i: -(a w^T + w a^T) with w = J_o^T u(phi_i).
"""

from __future__ import annotations

from collections.abc import Sequence

import numba as nb
import numpy as np

from . import _kernels as K
from .base import Limits, Robot, RobotError, kernels_of


@nb.njit(cache=True)
def _abs_angles(q):
    phi = np.empty(q.shape[0], dtype=q.dtype)
    acc = q[0] * 0.0
    for i in range(q.shape[0]):
        acc = acc + q[i]
        phi[i] = acc
    return phi


@nb.njit(cache=True)
def _fk(q, P):
    n = q.shape[0]
    L = P[4 * n : 5 * n]
    phi = _abs_angles(q)
    x = np.zeros(2, dtype=q.dtype)
    for j in range(n):
        x[0] += L[j] * K.cos_(phi[j])
        x[1] += L[j] * K.sin_(phi[j])
    return x


@nb.njit(cache=True)
def _point_jac(q, P, i, phi):
    """Jacobian (2, n) of joint i's position o_i (o_0 = base): columns k < i non-zero."""
    n = q.shape[0]
    L = P[4 * n : 5 * n]
    J = np.zeros((2, n), dtype=q.dtype)
    for k in range(i):
        for j in range(k, i):
            J[0, k] -= L[j] * K.sin_(phi[j])
            J[1, k] += L[j] * K.cos_(phi[j])
    return J


@nb.njit(cache=True)
def _jac(q, P):
    return _point_jac(q, P, q.shape[0], _abs_angles(q))


@nb.njit(cache=True)
def planar_djac(q, L):
    """dJ/dtheta_r of a planar chain's end-effector Jacobian, shape (n, 2, n), link lengths L:
    column k of J is sum_{j>=k} l_j u'(phi_j), so its derivative along r is
    sum_{j>=max(k,r)} l_j [-cos phi_j, -sin phi_j]."""
    n = q.shape[0]
    phi = _abs_angles(q)
    H = np.zeros((n, 2, n), dtype=q.dtype)
    for r in range(n):
        for k in range(n):
            for j in range(max(k, r), n):
                H[r, 0, k] -= L[j] * K.cos_(phi[j])
                H[r, 1, k] -= L[j] * K.sin_(phi[j])
    return H


@nb.njit(cache=True)
def _mass_basis(q, P):
    n = q.shape[0]
    phi = _abs_angles(q)
    B = np.zeros((4 * n, n, n), dtype=q.dtype)
    for i in range(n):
        Jo = _point_jac(q, P, i, phi)
        a = np.zeros(n, dtype=q.dtype)
        a[: i + 1] = 1.0
        ci, si = K.cos_(phi[i]), K.sin_(phi[i])
        u = -si * Jo[0] + ci * Jo[1]  # J_o^T u'(phi_i)
        w = ci * Jo[0] + si * Jo[1]  # J_o^T u(phi_i)
        B[4 * i] = Jo.T @ Jo
        B[4 * i + 1] = np.outer(a, u) + np.outer(u, a)
        B[4 * i + 2] = -(np.outer(a, w) + np.outer(w, a))
        B[4 * i + 3] = np.outer(a, a)
    return B


@nb.njit(cache=True)
def _grav_basis(q, P):
    n = q.shape[0]
    g = P[5 * n]
    phi = _abs_angles(q)
    Gb = np.zeros((4 * n, n))
    for i in range(n):
        Jo = _point_jac(q, P, i, phi)
        for k in range(i + 1):
            Gb[4 * i, k] = g * Jo[1, k]
            Gb[4 * i + 1, k] = g * np.cos(phi[i])
            Gb[4 * i + 2, k] = -g * np.sin(phi[i])
    return Gb


@nb.njit(cache=True)
def _dmass_basis(q, P):
    n = q.shape[0]
    dB = np.empty((n, 4 * n, n, n))
    for k in range(n):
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
    return K.contract(_mass_basis(q, P), P[: 4 * q.shape[0]])


@nb.njit(cache=True)
def coriolis(q, qd, P):
    n = q.shape[0]
    dB = _dmass_basis(q, P)
    dM = np.empty((n, n, n))
    for k in range(n):
        dM[k] = K.contract(dB[k], P[: 4 * n])
    return K.christoffel(dM, qd)


@nb.njit(cache=True)
def gravity(q, P):
    return K.contract_vec(_grav_basis(q, P), P[: 4 * q.shape[0]])


@nb.njit(cache=True)
def potential(q, P):
    n = q.shape[0]
    g = P[5 * n]
    L = P[4 * n : 5 * n]
    phi = _abs_angles(q)
    U = 0.0
    oy = 0.0
    for i in range(n):
        m, mcx, mcy = P[4 * i], P[4 * i + 1], P[4 * i + 2]
        U += g * (m * oy + np.sin(phi[i]) * mcx + np.cos(phi[i]) * mcy)
        oy += L[i] * np.sin(phi[i])
    return U


@nb.njit(cache=True)
def regressor(q, qd, v, a, P):
    return K.regressor_from_bases(_mass_basis(q, P), _dmass_basis(q, P), _grav_basis(q, P), qd, v, a)


@nb.njit(cache=True)
def vel_regressor(q, qd, P):
    """W_j with W_j l = J qd: column j is u'(phi_j) times link j's absolute rate."""
    n = q.shape[0]
    phi = _abs_angles(q)
    W = np.empty((2, n))
    rate = 0.0
    for j in range(n):
        rate += qd[j]
        W[0, j] = -np.sin(phi[j]) * rate
        W[1, j] = np.cos(phi[j]) * rate
    return W


def _link_phi(mass_, com, inertia_com):
    """[m, m c_x, 0, I_c + m c_x^2] per link, from masses, COM distances and COM inertias."""
    out = []
    for m, c, ic in zip(mass_, com, inertia_com, strict=True):
        out += [m, m * c, 0.0, ic + m * c * c]
    return out


class PlanarNLink(Robot):
    """A planar N-link arm from physical parameters (see module docstring)."""

    model_id = 3  # robots.dispatch.PLANAR_NLINK
    name = "planar_nlink"
    m = 2
    task_names = ("X", "Y")
    kin_names: tuple[str, ...] = ()
    kernels = kernels_of(fk, jac, jdot, mass, coriolis, gravity, potential, regressor, vel_regressor)
    reference_kernels = kernels

    def __init__(
        self,
        phi_dyn: Sequence[float] | None = None,
        phi_kin: Sequence[float] | None = None,
        fd: Sequence[float] | None = None,
        regress_friction: bool = False,
        limits: Limits | None = None,
        *,
        n: int = 5,
        gravity: float = 0.0,
        lengths: Sequence[float] | None = None,
        masses: Sequence[float] | None = None,
        com: Sequence[float] | None = None,
        inertias: Sequence[float] | None = None,
    ):
        if phi_kin is not None:
            n = len(phi_kin)
        elif lengths is not None:
            n = len(lengths)
        if not isinstance(n, int) or n < 1 or n > 20:
            raise RobotError(f"planar_nlink: n must be an integer in [1, 20], got {n!r}")
        self.n = n
        self.joint_names = tuple(f"theta{i + 1}" for i in range(n))
        self.kin_names = tuple(f"l{i + 1}" for i in range(n))
        self.phi_dyn_names = tuple(
            f"{w}_{i + 1}" for i in range(n) for w in ("m", "mcx", "mcy", "Io")
        )
        if not np.isfinite(gravity):
            raise RobotError(f"planar_nlink: gravity must be finite, got {gravity}")
        self.g = float(gravity)
        lengths = phi_kin if phi_kin is not None else (lengths or [0.6 / n] * n)
        if phi_dyn is None:
            L = np.asarray(lengths, float)
            masses = masses or [0.2] * n
            com = com or list(0.5 * L)
            inertias = inertias or [mi * li * li / 12.0 for mi, li in zip(masses, L, strict=True)]
            for label, seq in (("masses", masses), ("com", com), ("inertias", inertias)):
                if len(seq) != n:
                    raise RobotError(f"planar_nlink: {label} must have {n} entries, got {len(seq)}")
            phi_dyn = _link_phi(masses, com, inertias)
        self.description = f"Planar {n}-link arm from physical parameters (g = {self.g} m/s^2)"
        if limits is None:
            limits = Limits(
                q_min=np.array([-np.pi] + [-2.8] * (n - 1)),
                q_max=np.array([np.pi] + [2.8] * (n - 1)),
                tau_max=np.full(n, 2.0),
            )
        super().__init__(phi_dyn, lengths, fd, regress_friction, limits)

    def _extra(self) -> np.ndarray:
        return np.array([self.g])

    def replace(self, **changes):
        kw = dict(
            phi_dyn=self.phi_dyn, phi_kin=self.phi_kin, fd=self.fd,
            regress_friction=self.regress_friction, limits=self.limits, gravity=self.g,
        )
        kw.update(changes)
        return PlanarNLink(**kw)
