"""Can the worker's Python tick keep up with the loop? Asked before a realtime run is created.

The closed-form arms (omni, omni_2d, planar_rrr, planar_nlink) and the URDF arms whose joints
are one chain of revolute joints (every shipped arm: robots.serial) run as one compiled tick of
tens of microseconds (about 110 us p99 for Chapter 3 on the Panda's pose). Any other URDF arm
(a prismatic joint, a branch, or ``robot_options.compiled = false``) has no compiled tick: its
law runs as the law's NumPy reference on pinocchio's model, and the simulated device steps its
plant through pinocchio too, about 0.5 ms a tick on a 3-joint arm and 1-5 ms on a 7-DOF arm here. Such a run is timed before it is created
(:func:`costs`, :func:`tick_time`) and refused when a tick would take more than half the loop's period
(:func:`check_rate`): the error names the rate it can run at. The half leaves room for the
recorder, the telemetry ring and the server on the same cores.

The estimate is the largest of the least times of a few evaluations of the law at three
moving states, plus one period of the simulated plants: least times, so that it is the cost
itself and not the time other processes took (the half of the period left is for them). It
is an estimate: a state unlike those may cost more (the laws' rate estimates refine their
step where the motion is fast), and the loop reports missed ticks then.
"""

from __future__ import annotations

import math
import time
from typing import Any

import numpy as np

from .spec import SpecError, device_names

#: the share of the period a Python tick may take
SHARE = 0.5


def _slow_robots(kind: str, built: Any) -> list[Any]:
    """The law's robots that have no compiled tick (URDF arms without a compiled chain)."""
    robots = [built.robot] if kind == "arm" else [built.teleop.pair.master, built.teleop.pair.slave]
    return [r for r in robots if r.model_id < 0]


def _least_time(fn: Any, repeats: int = 5) -> float:
    """The least time [s] of ``repeats`` calls of ``fn`` after a first one: what the call
    costs, without the time other processes took the core (on a loaded machine a median was
    seen at 8 times the idle cost, and the check then refused every rate)."""
    fn()  # the first call loads what it needs
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return float(min(times))


def _plant_cost(robot: Any, q0: Any, stops: Any, dt: float) -> float:
    """The simulated ``robot``'s cost per second of simulated time [s/s], in steps of ``dt``
    [s] (as the simulated device advances it)."""
    from sim import Plant
    from sim.integrators import METHOD_ID

    plant = Plant(robot, stops)
    y0 = np.concatenate([np.asarray(q0, float), np.zeros(robot.n)])
    info = np.full(1, -1, dtype=np.int64)
    k = 10
    return _least_time(lambda: plant.advance(y0.copy(), np.zeros(robot.n), dt, k, METHOD_ID["rk4"], info)) / (k * dt)


def _law_cost(law: Any, q0: Any, ref_at: Any, times: tuple[float, ...]) -> float:
    """The law's cost per evaluation [s]: the largest least time over a few states, the arm at q0
    moving at seeded random rates (up to 0.5 rad/s) against the reference at ``times``: at
    rest the laws' rate estimates take fewer evaluations, so the start state alone says too
    little (measured on the Panda: 1.4 ms at rest, up to 4.7 ms moving)."""
    rng = np.random.default_rng(0)
    q0 = np.asarray(q0, float)
    worst = 0.0
    for t in times:
        qd = rng.uniform(-0.5, 0.5, q0.shape)
        ref = ref_at(t)
        z = np.asarray(law.initial_state(q0, qd, ref), float)
        worst = max(worst, _least_time(lambda t=t, qd=qd, ref=ref, z=z: law.compute(t, q0, qd, ref, z), repeats=4))
    return worst


def costs(kind: str, built: Any, device: str) -> tuple[float, float]:
    """(the law's cost per evaluation [s], the simulated plants' cost per second of simulated
    time [s/s]) of the built scenario ``built`` (``kind`` "arm" or "teleop") on ``device``."""
    names = device_names(device)
    sc = built.scenario
    times = tuple(float(sc.duration) * f for f in (0.0, 0.25, 0.5))
    if kind == "arm":
        law = _law_cost(built.law, built.q0, built.trajectory, times)
        plant = _plant_cost(built.plant, built.q0, built.options.stops, float(sc.dt)) if names is None else 0.0
        return law, plant
    setup = built.teleop
    pair, arms = setup.pair, setup.arms  # the law's models, the simulated arms
    q0 = np.asarray(built.q0, float)
    law = _law_cost(setup.law, q0, lambda t: np.zeros((1, pair.n)), times)
    plants = [(arms.master, q0[: pair.n1]), (arms.slave, q0[pair.n1:])] if names is None else \
        ([] if len(names) == 2 else [(arms.slave, q0[pair.n1:])])
    return law, sum(_plant_cost(robot, q, None, float(sc.dt)) for robot, q in plants)


def tick_time(spec: Any) -> float:
    """The least time [s] of the experiment's own Python tick: ``spec``'s experiment built on
    simulated devices (no hardware opened) and ticked a few times from its start, as the worker
    would. It counts what the law-and-plant estimate leaves out (the observer, the walls' and
    operator's forces, the safety, the record: about 1 ms of a teleoperation tick)."""
    from .experiment import build

    exp = build(spec.model_copy(update={"device": "sim"}))
    try:
        T = 1.0 / float(spec.rate)
        times = []
        for k in range(8):
            t0 = time.perf_counter()
            exp.tick(k, k * T, T if k else 0.0, (0.0, k * T, 0, 0))
            times.append(time.perf_counter() - t0)
        return float(min(times[2:]))  # the first ticks load what they need
    finally:
        exp.close()


def check_rate(kind: str, built: Any, device: str, rate: float, spec: Any = None) -> None:
    """Raise :class:`SpecError` when the run has an arm without a compiled tick and one tick
    would take more than :data:`SHARE` of the period at ``rate`` [Hz]; the message names the
    robot, the cost and the highest rate that fits. The cost is the larger of the law at moving
    states plus the plants (:func:`costs`) and, given the run's ``spec``, its own tick
    (:func:`tick_time`, at the start state, where the laws' rate estimates are cheapest)."""
    slow = _slow_robots(kind, built)
    if not slow:
        return
    law, plant = costs(kind, built, device)
    if spec is not None:  # what the tick adds to the law and the plants: the same share at any rate
        law = max(law, tick_time(spec) - plant / rate)
    cost = law + plant / rate
    if cost <= SHARE / rate:
        return
    # law + plant / rate <= SHARE / rate  <=>  rate <= (SHARE - plant) / law
    most = math.floor((SHARE - plant) / law) if plant < SHARE else 0
    names = ", ".join(repr(r.name) for r in slow)
    allowed = (f"a rate of at most {most} Hz (rate_hz, or --rate), or the run offline" if most >= 1 else
               "the run offline (its simulated plant alone takes more than half of real time here)")
    raise SpecError(
        f"rate = {rate:g} Hz: a tick of this run takes about {cost * 1e3:.2g} ms here, more than half the "
        f"loop's {1e3 / rate:.3g} ms. {names} has no compiled tick (a URDF arm that is not one chain of revolute "
        f"joints, or robot_options.compiled = false: the law runs as its NumPy reference on pinocchio's model, {law * 1e3:.2g} ms an evaluation). Allowed: {allowed} (mode = "
        "simulate, or teletune run without --realtime). Scale the gains to the rate: the sampled loop needs "
        "lambda_max(M^-1 K_r) T < 2.")


__all__ = ["SHARE", "check_rate", "costs", "tick_time"]
