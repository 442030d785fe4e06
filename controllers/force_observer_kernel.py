"""The arithmetic of the force observer of Section 8.4, (8.22)-(8.24), compiled: its one home.

:class:`controllers.force_observer.ForceObserver` (on any robot: the model terms come from the
robot's Python API) and the realtime worker's compiled teleoperation tick (``server.realtime._fast_tick``,
the model terms from the compiled kinematics) both call these two functions; only the model
term M^-1 (tau - C qd - G - F_d qd) is each caller's own.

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
def derivative(model, th, ef, wdot):
    """dw/dt into ``wdot`` (3n,): theta_hat_ddot_1 = model + tau_hat_f.1 (8.22), with ``model`` =
    M_1^-1 (tau_1 - C_1 theta_dot_1 - G_1 - F_d theta_dot_1) (n,) [rad/s^2], then the integrands
    e_f and tanh(e_f) of (8.24)."""
    n = th.shape[0]
    for i in range(n):
        wdot[i] = model[i] + th[i]  # (8.22)
        wdot[n + i] = ef[i]
        wdot[2 * n + i] = np.tanh(ef[i])
