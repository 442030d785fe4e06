"""PHANToM Omni haptic device, Section 2.2.1, (2.46)-(2.53), and its 2-DOF planar use.

Joint order theta1 (base yaw), theta2 (shoulder), theta3 (elbow, measured as an absolute angle:
the third motor drives the second link through a parallel linkage, so x depends on theta3
directly, not on theta2 + theta3). Task x = [X, Y, Z] end-effector position [m] in the device
frame of (2.46).

Model notes (docs/model-notes.md):

* M of (2.49) with (2.53) is positive-definite only inside the workspace (e.g. at
  theta = [0, 0, -pi/2], M11 < 0). The joint limits below keep M positive-definite with margin
  (checked on a grid in tests/test_robots.py), and the simulator's hard stops sit there.
* The printed C of (2.52) breaks Property 4; C is the Christoffel matrix of (2.49).
* G of (2.51) is used as printed; it is the gradient of
  U = k8 s2 + k10 sin(theta2 - pi/2) - k9 c3.

Dynamic parameters phi = [k1..k10] (2.53), [kg m^2] for k1..k7 and [kg m^2/s^2] for k8..k10.
Kinematic parameters [l1, l2] [m] (those of W_j in (5.38)); offsets ly, lz are constants.
Packed P = [k1..k10, l1, l2, ly, lz].

:class:`Omni2D` is the device with theta1 fixed at 0 (Sections 6.3 and 8.4): joints
[theta2, theta3], task [Y, Z], phi = [k4, k6, k7, k8, k9, k10],
P = [k4, k6, k7, k8, k9, k10, l1, l2, ly, lz].
"""

from __future__ import annotations

import numba as nb
import numpy as np

from . import _kernels as K
from .base import Limits, Robot, kernels_of
from .generated import omni as G3
from .generated import omni2d as G2

#: (2.53)
K_THESIS = (
    1.798e-3, 0.864e-3, 0.486e-3, 2.766e-3, 0.308e-3,
    2.526e-3, 1.652e-3, 164.158e-3, 94.05e-3, 117.294e-3,
)
#: (2.46): l1, l2, ly, lz [m]
L1, L2, LY, LZ = 0.133, 0.133, 0.023, 0.168
HALF_PI = 0.5 * np.pi

#: Peak and continuous end-effector force of the device [N] (Section 2.2.1).
F_PEAK = 3.3
F_CONT = 0.88

# ---------------------------------------------------------------------------------------------
# 3-DOF
# ---------------------------------------------------------------------------------------------
NP3 = 10


@nb.njit(cache=True)
def _fk3(q, P):
    l1, l2, ly, lz = P[NP3], P[NP3 + 1], P[NP3 + 2], P[NP3 + 3]
    s1, c1 = K.sin_(q[0]), K.cos_(q[0])
    rho = l1 * K.cos_(q[1]) + l2 * K.sin_(q[2])
    x = np.empty(3, dtype=q.dtype)  # (2.46)
    x[0] = -s1 * rho
    x[1] = -l2 * K.cos_(q[2]) + l1 * K.sin_(q[1]) + ly
    x[2] = c1 * rho - lz
    return x


@nb.njit(cache=True)
def _jac3(q, P):
    l1, l2 = P[NP3], P[NP3 + 1]
    s1, c1 = K.sin_(q[0]), K.cos_(q[0])
    s2, c2 = K.sin_(q[1]), K.cos_(q[1])
    s3, c3 = K.sin_(q[2]), K.cos_(q[2])
    rho = l1 * c2 + l2 * s3
    J = np.empty((3, 3), dtype=q.dtype)  # (2.47)
    J[0, 0] = -c1 * rho
    J[0, 1] = l1 * s1 * s2
    J[0, 2] = -l2 * s1 * c3
    J[1, 0] = 0.0
    J[1, 1] = l1 * c2
    J[1, 2] = l2 * s3
    J[2, 0] = -s1 * rho
    J[2, 1] = -l1 * c1 * s2
    J[2, 2] = l2 * c1 * c3
    return J


@nb.njit(cache=True)
def _djac3(q, P):
    """dJ/dtheta_k of (2.47), shape (3, 3, 3): [k] is the derivative along joint k (real or
    complex q)."""
    l1, l2 = P[NP3], P[NP3 + 1]
    s1, c1 = K.sin_(q[0]), K.cos_(q[0])
    s2, c2 = K.sin_(q[1]), K.cos_(q[1])
    s3, c3 = K.sin_(q[2]), K.cos_(q[2])
    rho = l1 * c2 + l2 * s3
    H = np.zeros((3, 3, 3), dtype=q.dtype)
    # d/dtheta1
    H[0, 0, 0] = s1 * rho
    H[0, 0, 1] = l1 * c1 * s2
    H[0, 0, 2] = -l2 * c1 * c3
    H[0, 2, 0] = -c1 * rho
    H[0, 2, 1] = l1 * s1 * s2
    H[0, 2, 2] = -l2 * s1 * c3
    # d/dtheta2 (d rho = -l1 s2)
    H[1, 0, 0] = c1 * l1 * s2
    H[1, 0, 1] = l1 * s1 * c2
    H[1, 1, 1] = -l1 * s2
    H[1, 2, 0] = s1 * l1 * s2
    H[1, 2, 1] = -l1 * c1 * c2
    # d/dtheta3 (d rho = l2 c3)
    H[2, 0, 0] = -c1 * l2 * c3
    H[2, 0, 2] = l2 * s1 * s3
    H[2, 1, 2] = l2 * c3
    H[2, 2, 0] = -s1 * l2 * c3
    H[2, 2, 2] = -l2 * c1 * s3
    return H


@nb.njit(cache=True)
def _mass_basis3(q, P):
    """B (10, 3, 3) with M = sum_i k_i B_i, (2.49)."""
    s2, c2 = K.sin_(q[1]), K.cos_(q[1])
    s3 = K.sin_(q[2])
    s23 = K.sin_(q[1] - q[2])
    B = np.zeros((NP3, 3, 3), dtype=q.dtype)
    B[0, 0, 0] = 1.0  # k1
    B[1, 0, 0] = K.cos_(2.0 * q[1])  # k2 c_{2.2}
    B[2, 0, 0] = K.cos_(2.0 * q[2])  # k3 c_{2.3}
    B[3, 0, 0] = c2 * s3  # k4 c2 s3
    B[3, 1, 2] = -0.5 * s23  # -0.5 k4 s_{2-3}
    B[3, 2, 1] = -0.5 * s23
    B[4, 0, 1] = s2  # k5 s2
    B[4, 1, 0] = s2
    B[5, 1, 1] = 1.0  # k6
    B[6, 2, 2] = 1.0  # k7
    return B


@nb.njit(cache=True)
def _grav_basis3(q, P):
    """Gb (10, 3) with G = sum_i k_i Gb_i, (2.51)."""
    Gb = np.zeros((NP3, 3))
    Gb[7, 1] = np.cos(q[1])  # k8 c2
    Gb[9, 1] = np.cos(q[1] - HALF_PI)  # k10 cos(theta2 - pi/2)
    Gb[8, 2] = np.sin(q[2])  # k9 s3
    return Gb


@nb.njit(cache=True)
def _dmass_basis3(q, P):
    dB = np.empty((3, NP3, 3, 3))
    for k in range(3):
        dB[k] = _mass_basis3(K.cstep(q, k), P).imag / K.H_CS
    return dB


@nb.njit(cache=True)
def fk3(q, P):
    return _fk3(q, P)


@nb.njit(cache=True)
def jac3(q, P):
    return _jac3(q, P)


@nb.njit(cache=True)
def jdot3(q, qd, P):
    return _jac3(K.cdir(q, qd), P).imag / K.H_CS


@nb.njit(cache=True)
def mass3(q, P):
    return K.contract(_mass_basis3(q, P), P[:NP3])


@nb.njit(cache=True)
def coriolis3(q, qd, P):
    dB = _dmass_basis3(q, P)
    dM = np.empty((3, 3, 3))
    for k in range(3):
        dM[k] = K.contract(dB[k], P[:NP3])
    return K.christoffel(dM, qd)


@nb.njit(cache=True)
def gravity3(q, P):
    return K.contract_vec(_grav_basis3(q, P), P[:NP3])


@nb.njit(cache=True)
def potential3(q, P):
    return P[7] * np.sin(q[1]) + P[9] * np.sin(q[1] - HALF_PI) - P[8] * np.cos(q[2])


@nb.njit(cache=True)
def regressor3(q, qd, v, a, P):
    return K.regressor_from_bases(_mass_basis3(q, P), _dmass_basis3(q, P), _grav_basis3(q, P), qd, v, a)


@nb.njit(cache=True)
def vel_regressor3(q, qd, P):
    """W_j with W_j [l1, l2] = J qd, (5.38)."""
    s1, c1 = np.sin(q[0]), np.cos(q[0])
    s2, c2 = np.sin(q[1]), np.cos(q[1])
    s3, c3 = np.sin(q[2]), np.cos(q[2])
    W = np.empty((3, 2))
    W[0, 0] = -c1 * c2 * qd[0] + s1 * s2 * qd[1]
    W[0, 1] = -c1 * s3 * qd[0] - s1 * c3 * qd[2]
    W[1, 0] = c2 * qd[1]
    W[1, 1] = s3 * qd[2]
    W[2, 0] = -s1 * c2 * qd[0] - c1 * s2 * qd[1]
    W[2, 1] = -s1 * s3 * qd[0] + c1 * c3 * qd[2]
    return W


class Omni(Robot):
    """PHANToM Omni, 3 actuated joints, (2.46)-(2.53)."""

    model_id = 0  # robots.dispatch.OMNI
    name = "omni"
    description = "PHANToM Omni haptic device, 3 actuated joints, Section 2.2.1, (2.46)-(2.53)"
    n = 3
    m = 3
    joint_names = ("theta1", "theta2", "theta3")
    task_names = ("X", "Y", "Z")
    phi_dyn_names = tuple(f"k{i}" for i in range(1, 11))
    kin_names = ("l1", "l2")
    #: Inside these limits M of (2.49) is positive-definite with margin (see module docstring);
    #: theta3 < -1.0 makes it indefinite. Torque limits: peak force 3.3 N times the largest lever
    #: arm of each joint (l1 + l2 for joints 1-2, l2 for joint 3), an approximation of the
    #: device's amplifier limits; the Omni backend also clamps force at the end-effector.
    limits = Limits(
        q_min=np.array([-1.0, -0.2, -0.75]),
        q_max=np.array([1.0, 1.75, 1.25]),
        tau_max=np.array([F_PEAK * (L1 + L2), F_PEAK * (L1 + L2), F_PEAK * L2]),
    )
    #: generated, unrolled kernels; ``reference_kernels`` are the generic forms they are tested against
    kernels = kernels_of(G3.fk3, G3.jac3, G3.jdot3, G3.mass3, G3.coriolis3, G3.gravity3, potential3, G3.regressor3, vel_regressor3)
    reference_kernels = kernels_of(fk3, jac3, jdot3, mass3, coriolis3, gravity3, potential3, regressor3, vel_regressor3)
    urdf_path = "omni.urdf"

    def __init__(self, phi_dyn=K_THESIS, phi_kin=(L1, L2), fd=None, regress_friction=False, limits=None):
        super().__init__(phi_dyn, phi_kin, fd, regress_friction, limits)

    def _extra(self) -> np.ndarray:
        return np.array([LY, LZ])

    @staticmethod
    def urdf_joint_angles(q: np.ndarray) -> np.ndarray:
        """Joint angles of the serial-chain URDF (omni.urdf) for the device angles q.

        The URDF's third joint is relative: q3_urdf = theta3 - theta2 - pi/2 (docs/model-notes.md).
        """
        q = np.asarray(q, float)
        return np.array([q[0], q[1], q[2] - q[1] - HALF_PI])


# ---------------------------------------------------------------------------------------------
# 2-DOF planar use: theta1 = 0, joints [theta2, theta3], task [Y, Z]
# ---------------------------------------------------------------------------------------------
NP2 = 6  # k4, k6, k7, k8, k9, k10
K_2D = tuple(K_THESIS[i] for i in (3, 5, 6, 7, 8, 9))


@nb.njit(cache=True)
def _fk2(q, P):
    l1, l2, ly, lz = P[NP2], P[NP2 + 1], P[NP2 + 2], P[NP2 + 3]
    x = np.empty(2, dtype=q.dtype)  # (2.46) with theta1 = 0
    x[0] = -l2 * K.cos_(q[1]) + l1 * K.sin_(q[0]) + ly
    x[1] = l1 * K.cos_(q[0]) + l2 * K.sin_(q[1]) - lz
    return x


@nb.njit(cache=True)
def _jac2(q, P):
    l1, l2 = P[NP2], P[NP2 + 1]
    J = np.empty((2, 2), dtype=q.dtype)  # rows Y, Z of (2.47), columns 2-3, theta1 = 0
    J[0, 0] = l1 * K.cos_(q[0])
    J[0, 1] = l2 * K.sin_(q[1])
    J[1, 0] = -l1 * K.sin_(q[0])
    J[1, 1] = l2 * K.cos_(q[1])
    return J


@nb.njit(cache=True)
def _djac2(q, P):
    """dJ/dtheta_k of the 2-DOF Jacobian, shape (2, 2, 2)."""
    l1, l2 = P[NP2], P[NP2 + 1]
    H = np.zeros((2, 2, 2), dtype=q.dtype)
    H[0, 0, 0] = -l1 * K.sin_(q[0])
    H[0, 1, 0] = -l1 * K.cos_(q[0])
    H[1, 0, 1] = l2 * K.cos_(q[1])
    H[1, 1, 1] = -l2 * K.sin_(q[1])
    return H


@nb.njit(cache=True)
def _mass_basis2(q, P):
    """B (6, 2, 2): the theta2-theta3 block of (2.49)."""
    s23 = K.sin_(q[0] - q[1])
    B = np.zeros((NP2, 2, 2), dtype=q.dtype)
    B[0, 0, 1] = -0.5 * s23  # k4
    B[0, 1, 0] = -0.5 * s23
    B[1, 0, 0] = 1.0  # k6
    B[2, 1, 1] = 1.0  # k7
    return B


@nb.njit(cache=True)
def _grav_basis2(q, P):
    Gb = np.zeros((NP2, 2))
    Gb[3, 0] = np.cos(q[0])  # k8 c2
    Gb[5, 0] = np.cos(q[0] - HALF_PI)  # k10 cos(theta2 - pi/2)
    Gb[4, 1] = np.sin(q[1])  # k9 s3
    return Gb


@nb.njit(cache=True)
def _dmass_basis2(q, P):
    dB = np.empty((2, NP2, 2, 2))
    for k in range(2):
        dB[k] = _mass_basis2(K.cstep(q, k), P).imag / K.H_CS
    return dB


@nb.njit(cache=True)
def fk2(q, P):
    return _fk2(q, P)


@nb.njit(cache=True)
def jac2(q, P):
    return _jac2(q, P)


@nb.njit(cache=True)
def jdot2(q, qd, P):
    return _jac2(K.cdir(q, qd), P).imag / K.H_CS


@nb.njit(cache=True)
def mass2(q, P):
    return K.contract(_mass_basis2(q, P), P[:NP2])


@nb.njit(cache=True)
def coriolis2(q, qd, P):
    dB = _dmass_basis2(q, P)
    dM = np.empty((2, 2, 2))
    for k in range(2):
        dM[k] = K.contract(dB[k], P[:NP2])
    return K.christoffel(dM, qd)


@nb.njit(cache=True)
def gravity2(q, P):
    return K.contract_vec(_grav_basis2(q, P), P[:NP2])


@nb.njit(cache=True)
def potential2(q, P):
    return P[3] * np.sin(q[0]) + P[5] * np.sin(q[0] - HALF_PI) - P[4] * np.cos(q[1])


@nb.njit(cache=True)
def regressor2(q, qd, v, a, P):
    return K.regressor_from_bases(_mass_basis2(q, P), _dmass_basis2(q, P), _grav_basis2(q, P), qd, v, a)


@nb.njit(cache=True)
def vel_regressor2(q, qd, P):
    """W_j with W_j [l1, l2] = J qd (rows Y, Z of (5.38) with theta1 = 0)."""
    W = np.empty((2, 2))
    W[0, 0] = np.cos(q[0]) * qd[0]
    W[0, 1] = np.sin(q[1]) * qd[1]
    W[1, 0] = -np.sin(q[0]) * qd[0]
    W[1, 1] = np.cos(q[1]) * qd[1]
    return W


class Omni2D(Robot):
    """The Omni as a 2-DOF planar arm (joint 1 fixed at 0), Sections 6.3 and 8.4."""

    model_id = 1  # robots.dispatch.OMNI_2D
    name = "omni_2d"
    description = "PHANToM Omni as a 2-DOF planar arm in Y-Z (theta1 = 0), Sections 6.3 and 8.4"
    n = 2
    m = 2
    joint_names = ("theta2", "theta3")
    task_names = ("Y", "Z")
    phi_dyn_names = ("k4", "k6", "k7", "k8", "k9", "k10")
    kin_names = ("l1", "l2")
    limits = Limits(
        q_min=Omni.limits.q_min[1:].copy(),
        q_max=Omni.limits.q_max[1:].copy(),
        tau_max=Omni.limits.tau_max[1:].copy(),
    )
    kernels = kernels_of(G2.fk2, G2.jac2, G2.jdot2, G2.mass2, G2.coriolis2, G2.gravity2, potential2, G2.regressor2, vel_regressor2)
    reference_kernels = kernels_of(fk2, jac2, jdot2, mass2, coriolis2, gravity2, potential2, regressor2, vel_regressor2)
    urdf_path = "omni.urdf"

    def __init__(
        self,
        phi_dyn=K_2D,
        phi_kin=(L1, L2),
        fd=None,
        regress_friction=False,
        limits=None,
    ):
        super().__init__(phi_dyn, phi_kin, fd, regress_friction, limits)

    def _extra(self) -> np.ndarray:
        return np.array([LY, LZ])

    @staticmethod
    def urdf_joint_angles(q: np.ndarray) -> np.ndarray:
        """Joint angles of omni.urdf for the planar angles [theta2, theta3] (theta1 = 0)."""
        q = np.asarray(q, float)
        return Omni.urdf_joint_angles(np.array([0.0, q[0], q[1]]))
