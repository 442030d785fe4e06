"""The arithmetic of the force observer of Section 8.4, (8.22)-(8.24), compiled: its one home.

:class:`controllers.force_observer.ForceObserver` (on any robot: the model terms come from the
robot's Python API) and the realtime worker's compiled teleoperation tick (``server.realtime._fast_tick``,
the model terms from the compiled kinematics) both call these three functions; only where M,
C and G come from is each caller's own.

The observer's state is w = [theta_hat_dot_1 (n) [rad/s], int e_f (n) [rad], int tanh(e_f) (n) [s]].
"""

from __future__ import annotations

import numba as nb
import numpy as np


@nb.njit(cache=True)
def tau_hat(qd, w, Kf, Kl):
    """(tau_hat_f.1 of (8.24) (n,) [rad/s^2], e_f of (8.23) (n,) [rad/s]) from the measured joint
    velocities qd (n,) [rad/s] and the state w (3n,); Kf, Kl (n,) [1/s], the gains' diagonals."""
    n = qd.shape[0]
    ef = qd - w[:n]  # (8.23): e_f = theta_dot_1 - theta_hat_dot_1
    th = (Kf + 1.0) * (ef + w[n : 2 * n]) + Kl * w[2 * n :]  # (8.24)
    return th, ef


@nb.njit(cache=True)
def model_term(M, C, G, fd, qd, tau):
    """The observer's model of the arm in (8.22), M_1^-1 (tau_1 - C_1 theta_dot_1 - G_1 - F_d
    theta_dot_1) (n,) [rad/s^2]: M (n, n) [kg m^2], C (n, n) [kg m^2/s] (C qd the Coriolis and
    centripetal torque), G (n,) [N m], fd (n,) [N m s/rad] the viscous friction's diagonal, qd
    (n,) [rad/s], tau (n,) [N m] the applied joint torque."""
    n = qd.shape[0]
    rhs = tau - G
    for i in range(n):
        s = fd[i] * qd[i]
        for j in range(n):
            s += C[i, j] * qd[j]
        rhs[i] -= s
    return np.linalg.solve(M, rhs)  # (8.22)


@nb.njit(cache=True)
def derivative(model, th, ef, wdot):
    """dw/dt into ``wdot`` (3n,): theta_hat_ddot_1 = model + tau_hat_f.1 (8.22), with ``model`` =
    M_1^-1 (tau_1 - C_1 theta_dot_1 - G_1 - F_d theta_dot_1) (n,) [rad/s^2], then the integrands
    e_f and tanh(e_f) of (8.24)."""
    n = th.shape[0]
    for i in range(n):
        wdot[i] = model[i] + th[i]  # (8.22)
        wdot[n + i] = ef[i]
        wdot[2 * n + i] = np.tanh(ef[i])
