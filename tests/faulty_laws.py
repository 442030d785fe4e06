"""Law wrappers that misbehave on purpose, for the realtime worker's safety tests
(``ExperimentSpec.law_wrapper`` / ``teletune run --law-wrapper faulty_laws:NAME``)."""

import os
import time

import numpy as np

from controllers import LawOutput

T_FAULT = 0.3  # [s] of law time


class _Wrap:
    def __init__(self, law):
        self.inner = law
        self.__dict__.update({k: v for k, v in law.__dict__.items() if k not in ("inner",)})
        self.name = law.name
        self.ref_space, self.ref_order = law.ref_space, law.ref_order
        self.done = False

    def __getattr__(self, name):
        return getattr(self.inner, name)

    @property
    def n_z(self):
        return self.inner.n_z

    def initial_state(self, *a):
        return self.inner.initial_state(*a)

    def with_gains(self, updates):
        w = type(self)(self.inner.with_gains(updates))
        w.done = self.done
        return w

    def task_error(self, q, arms=None):
        return self.inner.task_error(q, arms)


class NaNAfter(_Wrap):
    def compute(self, t, q, qd, ref, z):
        out = self.inner.compute(t, q, qd, ref, z)
        if t >= T_FAULT:
            tau = np.array(out.tau, float)
            tau[0] = np.nan
            return LawOutput(tau, out.zdot, out.diag)
        return out


T_RECOVER = 0.5  # [s] of law time


class NaNBetween(_Wrap):
    """A non-finite torque for T_FAULT <= t < T_RECOVER, then the law's own torque again."""

    def compute(self, t, q, qd, ref, z):
        out = self.inner.compute(t, q, qd, ref, z)
        if T_FAULT <= t < T_RECOVER:
            tau = np.array(out.tau, float)
            tau[0] = np.nan
            return LawOutput(tau, out.zdot, out.diag)
        return out


class RaiseAfter(_Wrap):
    def compute(self, t, q, qd, ref, z):
        if t >= T_FAULT:
            raise RuntimeError("the law broke on purpose")
        return self.inner.compute(t, q, qd, ref, z)


class StallOnce(_Wrap):
    """Blocks the loop for 30 ms once: more than 20 ticks are missed in a row at 1 kHz."""

    def compute(self, t, q, qd, ref, z):
        if t >= T_FAULT and not self.done:
            self.done = True
            time.sleep(0.03)
        return self.inner.compute(t, q, qd, ref, z)


class DieAfter(_Wrap):
    def compute(self, t, q, qd, ref, z):
        if t >= T_FAULT:
            os._exit(3)
        return self.inner.compute(t, q, qd, ref, z)


SLOW_S = 3e-4  # [s]: twice the worker's command budget (server.realtime.worker.COMMAND_BUDGET_NS)


class SlowTick(_Wrap):
    """Every evaluation takes SLOW_S longer (a busy wait: time.sleep overshoots by tens of us),
    so every tick outlasts the worker's command budget, as a real Omni's Python tick or a loaded
    host's can."""

    def compute(self, t, q, qd, ref, z):
        end = time.perf_counter() + SLOW_S
        while time.perf_counter() < end:
            pass
        return self.inner.compute(t, q, qd, ref, z)


WARM_UP_S = 3.0  # [s] per warm-up tick of SlowWarmUp


class SlowWarmUp(_Wrap):
    """Its 2nd to 4th evaluations take WARM_UP_S each: the worker's three warm-up ticks (the
    1st is the experiment's own warm-up while it is built), as a cold compile of the ticks
    would take; then as fast as the law."""

    calls = 0

    def compute(self, t, q, qd, ref, z):
        SlowWarmUp.calls += 1
        if 2 <= SlowWarmUp.calls <= 4:
            time.sleep(WARM_UP_S)
        return self.inner.compute(t, q, qd, ref, z)


class BuggyGains(_Wrap):
    """A law whose gain change fails in the worker process with a plain ValueError: a bug of
    the law's code, not bad input (the gains are valid, and the server's own check of them,
    in the parent process, passes)."""

    def with_gains(self, updates):
        import multiprocessing

        if multiprocessing.parent_process() is not None:  # the worker
            raise ValueError("a bug in with_gains (tests/faulty_laws.py)")
        return super().with_gains(updates)


nan_after, nan_between, raise_after, stall_once, die_after, slow_tick, slow_warm_up, buggy_gains = (
    NaNAfter, NaNBetween, RaiseAfter, StallOnce, DieAfter, SlowTick, SlowWarmUp, BuggyGains)
