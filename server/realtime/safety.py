"""Torque safety between a law and a device: saturation, end-effector force limit, rate limit.

Applied in this order to the law's torque each tick:

1. joint torque saturation at the device's limits;
2. for the Omni, the end-effector force limit: f = J^-T tau may reach 3.3 N (the device's peak)
   but not for long. While the commanded |f| exceeds the continuous 0.88 N, the allowed force
   ramps linearly from 3.3 N down to 0.88 N over ``ramp_s`` (2 s), and it recovers at the
   same rate once |f| is back below 0.88 N. This is our model of the device's thermal clamp;
   the real device also clamps on its own (HD_MAX_FORCE_CLAMPING, enabled in the binding);
3. a rate limit |d tau/dt| <= ``rate`` per joint [N m/s], so a gain change or a fault reset
   never steps the torque.

A non-finite torque is never passed on: the caller latches a fault and sends zero (which
the rate limit does not delay: stopping is always immediate).
"""

from __future__ import annotations

import dataclasses

import numpy as np

Array = np.ndarray


@dataclasses.dataclass
class ForceLimit:
    peak: float = 3.3  # [N]
    continuous: float = 0.88  # [N]
    ramp_s: float = 2.0  # [s] from peak to continuous while held above it

    def __post_init__(self) -> None:
        self.allowed = self.peak

    def update(self, f_cmd: float, dt: float) -> float:
        rate = (self.peak - self.continuous) / self.ramp_s
        if f_cmd > self.continuous:
            self.allowed = max(self.continuous, self.allowed - rate * dt)
        else:
            self.allowed = min(self.peak, self.allowed + rate * dt)
        return self.allowed


class Safety:
    """Saturation, optional force limit (needs ``jacobian``), rate limit; see module docstring."""

    def __init__(self, tau_max: Array, rate: Array | float, force_limit: ForceLimit | None = None, jacobian=None):
        self.tau_max = np.asarray(tau_max, float)
        self.tau_max = np.ascontiguousarray(self.tau_max)
        self.rate = np.ascontiguousarray(np.broadcast_to(np.asarray(rate, float), self.tau_max.shape), float)
        self.force_limit = force_limit
        self.jacobian = jacobian
        self.prev = np.zeros_like(self.tau_max)
        self.flags = {"saturated": False, "force_limited": False, "rate_limited": False}
        from . import _safety

        n = len(self.tau_max)  # load the compiled kernel now, not in the loop's first tick
        _safety.apply(np.zeros(n), self.tau_max, self.prev, self.rate, np.eye(n), 1.0)
        _safety.apply(np.zeros(n), self.tau_max, self.prev, self.rate, np.zeros((0, 0)), 1.0)

    def apply(self, tau: Array, q: Array, dt: float, rate_dt: float | None = None) -> Array:
        """The torque to send [N m] for the law's ``tau`` at joints q after ``dt`` [s]; the
        rate limit allows ``rate x rate_dt`` (default dt) of change."""
        from . import _safety

        tau = np.ascontiguousarray(tau, float)
        if self.force_limit is not None and self.jacobian is not None:
            JT = np.ascontiguousarray(self.jacobian(q).T)
            if JT.shape[0] != JT.shape[1]:
                JT = np.zeros((0, 0))
            allowed = self.force_limit.allowed
        else:
            JT, allowed = np.zeros((0, 0)), np.inf
        step_dt = dt if rate_dt is None else rate_dt
        out, fmag, flags = _safety.apply(tau, self.tau_max, self.prev, self.rate * max(step_dt, 0.0), JT, allowed)
        if self.force_limit is not None:
            self.force_limit.update(fmag, dt)
        self.flags = {"saturated": bool(flags[0]), "force_limited": bool(flags[1]), "rate_limited": bool(flags[2])}
        self.prev = out
        return out

    def kernel_state(self) -> tuple[Array, Array, bool, Array]:
        """(tau_max, rate, force limit on, the previous torque) for the compiled ticks; the
        previous torque is made a fresh contiguous array that the kernel updates in place."""
        self.prev = np.ascontiguousarray(self.prev, float).copy()
        return self.tau_max, self.rate, self.force_limit is not None, self.prev

    def zero(self) -> Array:
        """Immediate zero torque (faults, stop); the rate limit restarts from zero."""
        self.prev = np.zeros_like(self.tau_max)
        return self.prev.copy()
