"""Offline teleoperation on the realtime worker's compiled loop: ``teletune run``, the REST
API's *simulate* mode and the batches run a Chapter 7-8 study through this when they can.

The offline simulator of teleoperation (:func:`sim.teleop.simulate_teleop`) is a Python loop
around the compiled law and plants: about 190 us a sample for the Omni driving a Panda, 5x
real time. The realtime worker runs the same sample as one compiled tick
(:func:`server.realtime._fast_tick.teleop_tick`: the plants over the period with the
modelled operator and walls at every solver stage, the measured external torques or the force
observer's estimate, the law, the torque hold), inside a compiled loop
(:func:`server.realtime._fast_loop.run`), and ``tests/test_lockstep.py`` checks that the two
are one computation. So :func:`simulate_teleop_compiled` runs that loop free: its deadlines
are all already due (the loop's clock starts far in the past and no wake counts as late), so
it never sleeps, and each chunk of ticks is one call. The ring it writes is an ordinary array
with a row per sample, from which the :class:`sim.result.SimResult` of
:func:`sim.teleop.simulate_teleop` is read, with the same fields, diagnostics included.

What differs from the worker: the torque rate limit is off (the offline simulator has none);
the saturation at the arms' limits is on only with the scenario's ``options.saturate`` (the
worker always saturates); the Omni's force-limit model is off (as on any simulated device).

It applies where the worker's compiled tick does (two simulated arms, an ideal channel, the
operator as joint sinusoids or a virtual coupling on a trajectory, the force observer or the
exact measurement; ``TeleopExperiment._fast_args``) and there are no virtual fixtures on the
master; elsewhere it returns None and the caller runs the Python loop. A run whose state or
torque turns non-finite is run again by the Python loop, which stops at the same sample with
its own message and the samples up to it.
"""

from __future__ import annotations

import os
import time
from collections.abc import Callable
from typing import Any

import numpy as np

from . import telemetry

#: ticks per call of the compiled loop (progress is reported between calls)
CHUNK = 2000


class _FreeClock:
    """A clock whose every deadline is already due: the compiled loop's wait returns at once,
    and no wake is late (the late limit is out of reach), so no tick is skipped."""

    def __init__(self, T: float):
        self.T = T
        self.k = -1
        self.spin_ns = 0
        self.late_limit_ns = 1 << 62
        self.t0_ns = time.monotonic_ns() - (1 << 61)


class _Ring:
    """What :class:`server.realtime.compiled_loop.CompiledLoop` reads of a telemetry ring: its
    rows (one per tick here, never wrapped) and its header."""

    def __init__(self, rows: int, width: int):
        self.data = np.zeros((rows, width))
        self.header = np.zeros(telemetry.HEADER, dtype=np.int64)


def simulate_teleop_compiled(sc: Any, progress: Callable[[float], None] | None = None) -> Any:
    """Run the teleoperation scenario ``sc`` (its model) for its duration on the realtime
    worker's compiled loop. Returns the :class:`sim.result.SimResult` that
    :func:`sim.teleop.simulate_teleop` returns for it (equal to rounding:
    ``tests/test_offline_teleop.py``), or None where the compiled tick does not apply or the run
    turned non-finite (the caller then runs the Python loop). The experiment is built from
    ``sc`` afresh (1-7 ms): building it moves the state of a delayed channel, so a setup it had
    used would not start the Python loop where a new one does."""
    import scenarios
    from sim.result import SimResult
    from sim.teleop import checked_run

    from ._fast_loop import LI_NTICKS
    from .compiled_loop import R_END, CompiledLoop
    from .spec import ExperimentSpec
    from .teleop_experiment import TeleopExperiment
    from .worker import LoopState

    built = scenarios.build(sc)
    if not isinstance(built, scenarios.TeleopSetup):
        raise TypeError(f"{sc.id} is not a teleoperation scenario")
    st = built.teleop
    if st.fixtures is not None and len(st.fixtures.walls):
        return None  # the compiled tick records the fixtures' force only as part of the master's
    _, _, nsamples, _ = checked_run(st, built.q0, None, built.duration)  # the Python loop's errors, up front
    try:
        spec = ExperimentSpec(scenario=sc, rate=st.rate, torque_rate=1e12, realtime=False, telemetry_capacity=1024)
    except ValueError:  # a rate the worker does not run (over 20 kHz): the Python loop has no such bound
        return None
    exp = TeleopExperiment(spec, built)
    try:
        if not exp.fast_capable:
            return None
        for safe in exp.safe:  # no rate limit offline; saturation as the scenario asks (new arrays:
            # tau_max is the robot's own limits array, which other runs in this process share)
            safe.rate = np.full_like(safe.rate, np.inf)
            if not st.saturate:
                safe.tau_max = np.full_like(safe.tau_max, np.inf)
        exp._argv = None
        t_wall = time.perf_counter()
        n = nsamples + 1
        ring = _Ring(n, exp.width)
        loop = CompiledLoop(_FreeClock(1.0 / st.rate), ring, 0, os.getppid(), 1 << 40)  # type: ignore[arg-type]
        state = LoopState()
        done = 0
        while done < n:
            done = min(n, done + CHUNK)
            loop.li[LI_NTICKS] = done
            loop.clock.k = state.prev_k  # the next deadline is the tick after the last run (R_END took one)
            reason = loop.run(exp, state)
            if reason != R_END or int(ring.header[telemetry.COUNT]) != done:
                return None  # a non-finite tick (R_STATUS) or anything else: the Python loop says what
            if progress:
                progress(done / n)
        return _result(ring.data, exp, st, time.perf_counter() - t_wall, SimResult)
    finally:
        exp.close()


def _result(rows: np.ndarray, exp: Any, st: Any, wall: float, SimResult: Any) -> Any:
    """The rows of the experiment's layout as :func:`sim.teleop.simulate_teleop`'s result."""
    L, pair, law = exp.layout, st.pair, st.law
    k = len(rows)

    def block(name: str) -> np.ndarray:
        return np.ascontiguousarray(L.block(rows, name), float)

    def scalar(name: str) -> np.ndarray:
        return block(name).reshape(k)

    diag: dict[str, np.ndarray] = {
        "xE": block("xE"), "xE_norm": scalar("xE_norm"), "g": scalar("g"), "f_env": block("f_env"),
        "f_op": block("f_op"), "f_fix": block("f_fix"), "tau_op": block("tau_op"), "E_op": scalar("E_op"),
        "E_env": scalar("E_env"), "E_fix": scalar("E_fix"),
        "age_to_slave": np.zeros(k), "age_to_master": np.zeros(k),  # an ideal channel (the compiled tick's)
        "Mbar_offdiag": scalar("Mbar_offdiag"), "tau_null": block("tau_null"),
    }
    if st.observer is not None:
        diag["tau_f_hat"] = block("tau_f_hat")
    z = block("z")
    info = {"robot": pair.name, "law": law.name, "method": st.method, "mode": "sampled", "dt": st.dt,
            "rate": st.rate, "engine": "teleop", "loop": "compiled", "samples": k, "wall_time_s": wall,
            "channel": {"to_slave": st.to_slave.describe(), "to_master": st.to_master.describe()}}
    return SimResult(
        t=scalar("t"), q=block("q"), qd=block("qd"), tau=block("tau"), tau_cmd=block("tau_cmd"), z=z,
        x=block("x"), ref=block("tau_f"), diag=diag, info=info, joint_names=tuple(pair.joint_names),
        task_names=tuple(pair.task_names), state_names=tuple(f"observer.{i}" for i in range(z.shape[1])),
    )


def simulate_teleop(sc: Any, built: Any, progress: Callable[[float], None] | None = None) -> Any:
    """The offline run of the teleoperation scenario ``sc`` (``built``: its setup): on the
    compiled loop where :func:`simulate_teleop_compiled` applies, else (or when the run turned
    non-finite) :func:`sim.teleop.simulate_teleop`, which raises its
    :class:`sim.SimulationError` with the samples up to the failure. The same
    :class:`sim.result.SimResult` either way; ``info["loop"]`` says which ran. The signature
    of the ``teleop`` engine of :func:`scenarios.run.run`."""
    from sim.teleop import simulate_teleop as python_loop

    res = simulate_teleop_compiled(sc, progress)
    if res is not None:
        return res
    return python_loop(built.teleop, built.q0, duration=built.duration, progress=progress)
