"""Compiled dispatch on a robot's integer model id, from one table.

Compiled code (the plant integrator, the compiled laws, the realtime ticks) reaches a built-in
robot's kernels through these functions: ``fk(model, q, P)``, ``mass(model, q, P)``, ... . The
id selects the model's kernel in :data:`TABLE`:

* an integer *literal* (a constant in the compiled caller, or an argument the caller got as a
  literal: the generated ``units`` modules passes the ids down that way) selects it when the caller is
  compiled, so the compiled unit holds that one model's code and nothing of the others (a
  first run compiles only what it runs);
* a run-time id (an int64 from Python or from an array) selects it at run time among every
  model of the table, all compiled in.

Calling compiled code from Python with first-class function arguments costs ~100-400 us per
call in numba (it types the function objects on every call); an integer id and arrays cost ~1 us,
and the functions stay cached on disk. Each built-in closed-form robot has a ``model_id``;
adding one means adding its row to :data:`TABLE`. The fixed arms use the generated, unrolled
kernels (robots/generated/); the N-link arm its generic forms; the URDF arms that are one chain
of revolute joints (``SERIAL``) the generic chain of :mod:`robots.serial`, its numbers in P.

Each function here is made from the table by :func:`robots.literal.define`.
"""

from __future__ import annotations

from typing import Any

import numba as nb
import numpy as np

from . import _kernels as K
from . import omni, planar_nlink, planar_rrr, serial
from .generated import omni as _gen_omni
from .generated import omni2d as _gen_omni2d
from .generated import rrr as _gen_rrr
from .literal import define

OMNI, OMNI_2D, PLANAR_RRR, PLANAR_NLINK, SERIAL = 0, 1, 2, 3, 4
MODEL_NAMES = {OMNI: "omni", OMNI_2D: "omni_2d", PLANAR_RRR: "planar_rrr", PLANAR_NLINK: "planar_nlink",
               SERIAL: "serial"}


@nb.njit(cache=True)
def _nlink_forward_dynamics(q, qd, tau, P, fd):
    """qdd = M^-1 (tau - C qd - G - F_d qd), (2.33)-(2.34), for the N-link arm (its generic forms)."""
    rhs = tau - planar_nlink.coriolis(q, qd, P) @ qd - planar_nlink.gravity(q, P) - fd * qd
    return K.cholesky_solve(planar_nlink.mass(q, P), rhs)


@nb.njit(cache=True)
def _rrr_djac(q, P):
    return planar_nlink.planar_djac(q, P[7:10])


@nb.njit(cache=True)
def _nlink_djac(q, P):
    n = q.shape[0]
    return planar_nlink.planar_djac(q, P[4 * n : 5 * n])


@nb.njit(cache=True)
def _no_origins(q, P):
    """The closed-form arms do not expose their joints' origins (the elbow sub-task refuses
    them before anything runs): NaN."""
    n = q.shape[0]
    p = np.zeros((n, 3), dtype=q.dtype)
    p[:] = np.nan
    return p, p.copy()


#: operation -> (its arguments after the model id, {model id: kernel}); the docstring of each
OPS: dict[str, tuple[str, dict[int, Any], str]] = {
    "fk": ("q, P", {OMNI: _gen_omni.fk3, OMNI_2D: _gen_omni2d.fk2, PLANAR_RRR: _gen_rrr.fk,
                    PLANAR_NLINK: planar_nlink.fk, SERIAL: serial.fk}, "x = f(q), (2.46) for the Omni [m]"),
    "jac": ("q, P", {OMNI: _gen_omni.jac3, OMNI_2D: _gen_omni2d.jac2, PLANAR_RRR: _gen_rrr.jac,
                     PLANAR_NLINK: planar_nlink.jac, SERIAL: serial.jac}, "J(q) = df/dq (m, n)"),
    "jdot": ("q, qd, P", {OMNI: _gen_omni.jdot3, OMNI_2D: _gen_omni2d.jdot2, PLANAR_RRR: _gen_rrr.jdot,
                          PLANAR_NLINK: planar_nlink.jdot, SERIAL: serial.jdot}, "dJ/dt (m, n)"),
    "mass": ("q, P", {OMNI: _gen_omni.mass3, OMNI_2D: _gen_omni2d.mass2, PLANAR_RRR: _gen_rrr.mass,
                      PLANAR_NLINK: planar_nlink.mass, SERIAL: serial.mass}, "M(q) (n, n) [kg m^2]"),
    "coriolis": ("q, qd, P", {OMNI: _gen_omni.coriolis3, OMNI_2D: _gen_omni2d.coriolis2,
                              PLANAR_RRR: _gen_rrr.coriolis, PLANAR_NLINK: planar_nlink.coriolis, SERIAL: serial.coriolis},
                 "the Christoffel C(q, qd) (n, n)"),
    "gravity": ("q, P", {OMNI: _gen_omni.gravity3, OMNI_2D: _gen_omni2d.gravity2, PLANAR_RRR: _gen_rrr.gravity,
                         PLANAR_NLINK: planar_nlink.gravity, SERIAL: serial.gravity}, "G(q) (n,) [N m]"),
    "potential": ("q, P", {OMNI: omni.potential3, OMNI_2D: omni.potential2, PLANAR_RRR: planar_rrr.potential,
                           PLANAR_NLINK: planar_nlink.potential, SERIAL: serial.potential}, "U(q) [J]"),
    "regressor": ("q, qd, v, a, P", {OMNI: _gen_omni.regressor3, OMNI_2D: _gen_omni2d.regressor2,
                                     PLANAR_RRR: _gen_rrr.regressor, PLANAR_NLINK: planar_nlink.regressor, SERIAL: serial.regressor},
                  "Y(q, qd, v, a) with Y phi = M a + C(q, qd) v + G (3.8)"),
    "vel_regressor": ("q, qd, P", {OMNI: omni.vel_regressor3, OMNI_2D: omni.vel_regressor2,
                                   PLANAR_RRR: planar_rrr.vel_regressor, PLANAR_NLINK: planar_nlink.vel_regressor, SERIAL: serial.vel_regressor},
                      "the regressor of F_d qd"),
    "forward_dynamics": ("q, qd, tau, P, fd", {OMNI: _gen_omni.accel3, OMNI_2D: _gen_omni2d.accel2,
                                               PLANAR_RRR: _gen_rrr.accel, PLANAR_NLINK: _nlink_forward_dynamics, SERIAL: serial.forward_dynamics},
                         "qdd = M^-1 (tau - C qd - G - F_d qd), (2.33)-(2.34); NaN where M is not positive-definite"),
    "fk_any": ("q, P", {OMNI: omni._fk3, OMNI_2D: omni._fk2, PLANAR_RRR: planar_rrr._fk, PLANAR_NLINK: planar_nlink._fk, SERIAL: serial.fk_any},
               "f(q) for real or complex q (complex steps through the kinematics, for exact derivatives)"),
    "jac_any": ("q, P", {OMNI: omni._jac3, OMNI_2D: omni._jac2, PLANAR_RRR: planar_rrr._jac,
                         PLANAR_NLINK: planar_nlink._jac, SERIAL: serial.jac_any}, "J(q) for real or complex q"),
    "origins_any": ("q, P", {OMNI: _no_origins, OMNI_2D: _no_origins, PLANAR_RRR: _no_origins,
                             PLANAR_NLINK: _no_origins, SERIAL: serial.origins_any},
                    "the joints' origins and axes in the world frame, (n, 3) each, real or complex q (URDF chains)"),
    "djac_any": ("q, P", {OMNI: omni._djac3, OMNI_2D: omni._djac2, PLANAR_RRR: _rrr_djac, PLANAR_NLINK: _nlink_djac, SERIAL: serial.djac_any},
                 "dJ/dtheta_k, shape (n, m, n) ([k] along joint k), for real or complex q"),
}


for _name, (_params, _kernels, _doc) in OPS.items():
    globals()[_name] = define(_name, _params, _kernels, _doc, __name__)

fk: Any
jac: Any
jdot: Any
mass: Any
coriolis: Any
gravity: Any
potential: Any
regressor: Any
vel_regressor: Any
forward_dynamics: Any
fk_any: Any
jac_any: Any
djac_any: Any
origins_any: Any
