"""Running a scenario offline, as fast as the machine allows: the result and its summary.

:func:`run` is what ``teletune run`` does without its outputs, and what the REST API's
*simulate* mode runs in a background process: build the scenario, simulate it (continuous or
sampled, as it says), and summarise it with the keys of ``teletune run --json``
(:func:`arm_summary`, :func:`teleop_summary`).
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Callable
from typing import Any

import numpy as np

from .models import ArmScenario, TeleopScenario
from .setups import ArmSetup, TeleopSetup, build


@dataclasses.dataclass
class Outcome:
    """A finished run: the recorded ``result`` (a :class:`sim.result.SimResult`), its
    ``summary``, and ``failed`` (the reason) when the simulation stopped early; the result then
    holds the samples up to there."""

    result: Any
    summary: dict[str, Any]
    failed: str | None = None
    #: the stop rule that cut the run, and where (the result and summary end there)
    stopped: str | None = None


def arm_summary(sc: ArmScenario, res: Any, wall: float, law: Any) -> dict[str, Any]:
    """The single-arm keys of ``teletune run --json`` (Ch5 adds its gain conditions)."""
    from sim.result import run_summary

    summary = run_summary(sc.id, res, wall, law)
    if hasattr(law, "gain_conditions"):  # Ch5: (5.21)-(5.23) where they can be evaluated
        summary["gain_conditions"] = law.gain_conditions()
    return summary


def zoh_max(law: Any, q_rows: np.ndarray, rate: float, samples: int = 200) -> float:
    """The largest lambda_max(Mbar_E^-1 K_v) T over (up to ``samples``) recorded states."""
    idx = np.unique(np.linspace(0, len(q_rows) - 1, min(samples, len(q_rows))).astype(int))
    return max(law.zoh_number(q_rows[i], rate) for i in idx)


def teleop_summary(sc: TeleopScenario, res: Any, wall: float, built: TeleopSetup) -> dict[str, Any]:
    """The teleoperation keys of ``teletune run --json``."""
    from sim.teleop import metrics

    setup = built.teleop
    return {
        "scenario": sc.id, **metrics(res),
        "tau_max": float(np.abs(res.tau).max()),
        "steps": round(res.t[-1] * setup.rate), "sim_time_s": float(res.t[-1]), "wall_time_s": wall,
        "engine": res.info.get("engine"), "loop": res.info.get("loop"), "rate_hz": setup.rate,
        "zoh_number_max": zoh_max(built.law, res.q, setup.rate),
        "channel": res.info.get("channel"),
    }


def run(sc: ArmScenario | TeleopScenario, progress: Callable[[float], None] | None = None,
        stop: tuple[str, ...] = (), teleop: Callable[..., Any] | None = None) -> Outcome:
    """Simulate ``sc`` offline. A run the simulator refuses raises ``ValueError``; one that
    stops early (divergence, a non-finite state) returns with ``failed`` set.

    ``stop``: stop rules (:mod:`scenarios.signals`, e.g. ``"norm(e) > 0.1"``). The run is cut
    at the first sample where one holds: the result and its summary end there and ``stopped``
    says which rule, at what time. (Offline the simulation runs to its end first, the compiled
    loop being one call; the cut is applied to the recording, so the metrics are those at the
    stop. This is an approximation of stopping only in the time it takes.)

    ``teleop``: how a Chapter 7-8 run is simulated, ``teleop(sc, built, progress)`` returning
    the :class:`sim.result.SimResult` of :func:`sim.teleop.simulate_teleop` (the default); the
    server passes :func:`server.realtime.offline.simulate_teleop` (the realtime worker's
    compiled loop run free, which this layer cannot import)."""
    from sim import SimulationError, simulate
    from sim.teleop import simulate_teleop

    built = build(sc)
    t0 = time.perf_counter()
    failed = None
    try:
        if isinstance(built, TeleopSetup):
            if teleop is not None:
                res = teleop(sc, built, progress)
            else:
                res = simulate_teleop(built.teleop, built.q0, duration=built.duration, progress=progress)
        else:
            assert isinstance(built, ArmSetup)
            res = simulate(built.plant, built.law, built.q0, built.qd0, progress=progress, **built.sim_kwargs())
    except SimulationError as exc:
        if exc.result is None:
            raise
        failed, res = str(exc), exc.result
    wall = time.perf_counter() - t0
    stopped = None
    if stop and len(res.t):
        from .signals import first_stop, signals

        env = signals(res)
        hits = [(k, rule) for rule in stop if (k := first_stop(rule, env)) is not None]
        if hits:
            k, rule = min(hits)
            stopped = f"stop rule {rule!r} held at t = {float(res.t[k]):.6g} s"
            res = res.head(k + 1)
    if isinstance(built, TeleopSetup):
        summary = teleop_summary(sc, res, wall, built)  # type: ignore[arg-type]
    else:
        summary = arm_summary(sc, res, wall, built.law)  # type: ignore[arg-type]
    return Outcome(res, summary, failed, stopped)


__all__ = ["Outcome", "arm_summary", "run", "teleop_summary", "zoh_max"]
