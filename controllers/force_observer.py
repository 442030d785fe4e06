"""Force observer of Section 8.4, (8.21)-(8.24): the human force on the master from joint
velocities and torques, without a force sensor.

.. math::
    \\ddot\\theta_1 = M_1^{-1}(\\tau_1 - C_1\\dot\\theta_1) + M_1^{-1}\\tau_{f_1} \\;(8.21),\\qquad
    \\ddot{\\hat\\theta}_1 = M_1^{-1}(\\tau_1 - C_1\\dot\\theta_1) + \\hat\\tau_{f.1} \\;(8.22)

    e_f = \\dot\\theta_1 - \\dot{\\hat\\theta}_1 \\;(8.23),\\qquad
    \\hat\\tau_{f.1} = (K_f + I)\\Big(e_f + \\int_0^t e_f\\Big) + K_l \\int_0^t \\mathrm{Tanh}(e_f) \\;(8.24)

tau_hat_f.1 estimates M_1^-1 tau_f1, so the joint-torque estimate is M_1 tau_hat_f.1. For a
plant with gravity the model term includes it: M_1^-1 (tau_1 - C_1 qd - G_1) (the thesis's
(2.44) has no gravity). Observer state w = [thetadot_hat (n), int e_f (n), int Tanh(e_f) (n)],
started at thetadot_hat(0) = thetadot(0) so that e_f(0) = 0.

:class:`ObservedLaw` runs any law with the observer alongside it (its state appended), which is
how the Chapter 8 teleoperation law will use it and how the tests check it.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import TYPE_CHECKING, Any

import numpy as np

from .base import Array, GainSchema, GainSpec, Law, LawOutput

if TYPE_CHECKING:
    from robots import Robot

OBSERVER_GAINS = (
    GainSpec("Kf", "1/s", 0.0, 1e4, 10.0, "n", "observer gain, diagonal of K_f", "(8.24)"),
    GainSpec("Kl", "1/s", 0.0, 1e4, 0.5, "n", "tanh integral gain, diagonal of K_l", "(8.24)"),
)


class ForceObserver:
    """(8.21)-(8.24) for one arm."""

    def __init__(self, robot: Robot, gains: Mapping[str, Any] | None = None):
        self.robot = robot
        self.schema = GainSchema("force-observer", OBSERVER_GAINS, robot)
        self.gains = self.schema.validate(gains)

    @property
    def n_w(self) -> int:
        return 3 * self.robot.n

    def initial_state(self, qd0: Array) -> Array:
        w = np.zeros(self.n_w)
        w[: self.robot.n] = qd0
        return w

    def _tau_hat(self, qd: Array, w: Array) -> tuple[Array, Array]:
        """(tau_hat_f.1 (8.24), e_f (8.23)): controllers.force_observer_kernel, the one home of
        the arithmetic the compiled realtime tick runs too."""
        from . import force_observer_kernel as FO

        n, g = self.robot.n, self.gains
        Kf, Kl = (np.ascontiguousarray(np.broadcast_to(np.asarray(g[k], float), (n,))) for k in ("Kf", "Kl"))
        return FO.tau_hat(np.ascontiguousarray(qd, float), np.ascontiguousarray(w, float), Kf, Kl)

    def estimate(self, q: Array, qd: Array, w: Array) -> Array:
        """Estimated external joint torque M_1 tau_hat_f.1 [N m], shape (n,)."""
        tau_hat, _ = self._tau_hat(qd, w)
        return self.robot.mass(q) @ tau_hat

    def derivative(self, q: Array, qd: Array, tau: Array, w: Array) -> Array:
        """dw/dt given the applied joint torque tau (n,) [N m]."""
        from . import force_observer_kernel as FO

        r = self.robot
        tau_hat, ef = self._tau_hat(qd, w)
        f64 = lambda a: np.ascontiguousarray(a, float)  # noqa: E731
        model = FO.model_term(f64(r.mass(q)), f64(r.coriolis(q, qd)), f64(r.gravity(q)), f64(np.broadcast_to(r.fd, (r.n,))),
                              f64(qd), f64(tau))  # (8.22)
        wdot = np.empty(3 * r.n)
        FO.derivative(np.ascontiguousarray(model, float), tau_hat, ef, wdot)  # (8.22), d/dt of the integrals
        return wdot


class ObservedLaw(Law):
    """Any law plus the force observer on the same arm; z = [law state, observer state]."""

    def __init__(self, inner: Law, observer_gains: Mapping[str, Any] | None = None):
        self.inner = inner
        self.observer = ForceObserver(inner.robot, observer_gains)
        self.robot = inner.robot
        self.name = f"{inner.name}+force-observer"
        self.ref_space, self.ref_order = inner.ref_space, inner.ref_order
        self.schema, self.gains = inner.schema, inner.gains

    @property
    def n_z(self) -> int:
        return self.inner.n_z + self.observer.n_w

    def initial_state(self, q0: Array | None = None, qd0: Array | None = None, ref0: Array | None = None) -> Array:
        qd0 = np.zeros(self.robot.n) if qd0 is None else np.asarray(qd0, float)
        return np.concatenate([self.inner.initial_state(q0, qd0, ref0), self.observer.initial_state(qd0)])

    def compute(self, t: float, q: Array, qd: Array, ref: Array, z: Array) -> LawOutput:
        k = self.inner.n_z
        out = self.inner.compute(t, q, qd, ref, z[:k])
        w = z[k:]
        wdot = self.observer.derivative(q, qd, out.tau, w)
        diag = dict(out.diag)
        diag["tau_f_hat"] = self.observer.estimate(q, qd, w)
        return LawOutput(out.tau, np.concatenate([out.zdot, wdot]), diag)
