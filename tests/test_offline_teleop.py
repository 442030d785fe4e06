"""Offline teleoperation on the realtime worker's compiled loop (server/realtime/offline.py)
against the Python loop of the offline simulator (sim/teleop.py): the same result, field by
field, to the rounding bound of tests/test_lockstep.py (the two are different compiled code:
30 N eps plus ten times the run's own spread under a 4-ulp move of its initial state); where
the compiled loop does not apply, or the run turns non-finite, the Python loop runs and says
so, with its own message."""

from pathlib import Path

import numpy as np
import pytest

import scenarios
from scenarios.run import run
from server.realtime.offline import simulate_teleop, simulate_teleop_compiled
from sim import SimulationError
from sim.teleop import simulate_teleop as python_loop
from tests.test_lockstep import _bounds, _close

PANDA = Path(__file__).resolve().parents[1] / "examples" / "scenarios" / "ch8-omni-panda.toml"


def _fields(r):
    """Every recorded field of a teleoperation result, diagnostics included."""
    out = [("t", r.t), ("q", r.q), ("qd", r.qd), ("tau", r.tau), ("tau_cmd", r.tau_cmd), ("x", r.x),
           ("ref", r.ref), ("z", r.z)]
    return out + [(f"diag.{k}", v) for k, v in sorted(r.diag.items())]


def _omni_panda(duration):
    base = scenarios.load(str(PANDA))
    table = {**base.walls[0].model_dump(mode="json"), "center": [0.45, 0.0, 0.2855]}  # the run reaches it
    return scenarios.with_overrides(base, {"duration": duration, "walls": [table]})


CASES = {
    # scenario, overrides; each moves, ch7 with its slave forces, ch8 with the observer, a
    # coupling on a trajectory and a wall in contact
    "ch7-teleop": (lambda: scenarios.with_overrides(scenarios.load("ch7-teleop"), {"duration": 3.0})),
    # the offset start with a shape stiffness 24x the thesis's: the first ticks' torque is 3x the
    # Omnis' limits, and the clip acts
    "ch7-teleop saturated": (lambda: scenarios.with_overrides(
        scenarios.load("ch7-teleop-offset"), {"duration": 3.0, "options.saturate": True, "gains.Kp": 480.0})),
    "ch8-teleop-redundant-100hz": (lambda: scenarios.with_overrides(scenarios.load("ch8-teleop-redundant-100hz"),
                                                                    {"duration": 12.0})),
    "ch8-omni-panda": (lambda: _omni_panda(1.6)),
    # the simulated arms heavier, longer and with friction where the law keeps its model (a batch's
    # plant sweep): the plants, walls and records use the arms, the law and observer the model
    "ch8-teleop-redundant-100hz plant": (lambda: scenarios.with_overrides(
        scenarios.load("ch8-teleop-redundant-100hz"), {"duration": 12.0, "plant.master.scale.k4": 1.2,
                                                       "plant.master.friction": [0.002, 0.002],
                                                       "plant.slave.scale.p1": 1.2, "plant.slave.scale.l1": 1.05,
                                                       "plant.slave.friction": [0.01, 0.01, 0.01]})),
}


@pytest.mark.parametrize("case", list(CASES))
def test_the_compiled_loop_gives_the_python_loops_result(case):
    sc = CASES[case]()
    built = scenarios.build(sc)
    fast = simulate_teleop_compiled(sc)
    assert fast is not None and fast.info["loop"] == "compiled"

    def python(q0):
        return python_loop(built.teleop, q0, duration=built.duration)

    off = python(built.q0)
    assert off.info["loop"] == "python"
    assert [(k, np.shape(v)) for k, v in _fields(fast)] == [(k, np.shape(v)) for k, v in _fields(off)]
    assert fast.state_names == off.state_names and fast.joint_names == off.joint_names
    assert {k: v for k, v in fast.info.items() if k not in ("loop", "wall_time_s")} == \
        {k: v for k, v in off.info.items() if k not in ("loop", "wall_time_s")}
    tol = _bounds(off, python, built.q0, _fields)
    for name, ref in _fields(off):
        _close(getattr_path(fast, name), ref, name, tol[name])
    assert np.abs(off.q[-1] - off.q[0]).max() > 1e-3  # it moved
    if case == "ch7-teleop saturated":
        limit = built.teleop.pair.limits.tau_max
        assert (np.abs(off.tau_cmd) > limit * 2).any()  # the clip acted, and acted alike
        assert np.all(np.abs(fast.tau) <= limit * (1 + 1e-12))
    elif case == "ch7-teleop":
        assert np.array_equal(fast.tau, fast.tau_cmd)  # no saturation unless the scenario asks
        assert np.isfinite(built.teleop.pair.limits.tau_max).all()  # and the arms' limits stay theirs
    if case != "ch7-teleop" and case != "ch7-teleop saturated":
        assert np.abs(off.diag["f_env"]).max() > 1e-3  # the comparison includes the contact


def getattr_path(res, name):
    return res.diag[name[5:]] if name.startswith("diag.") else getattr(res, name)


def test_where_the_compiled_loop_does_not_apply_the_python_loop_runs():
    """A delayed channel (the compiled tick's is ideal): the Python loop, and the run's summary
    says which loop ran."""
    sc = scenarios.with_overrides(scenarios.load("ch7-teleop"), {"duration": 0.5, "channel.delay": 0.01})
    assert simulate_teleop_compiled(sc) is None
    out = run(sc, teleop=simulate_teleop)
    assert out.result.info["loop"] == "python" and out.summary["loop"] == "python"
    assert out.summary["xE_max"] == run(sc).summary["xE_max"]
    fast = run(scenarios.with_overrides(sc, {"channel.delay": 0.0}), teleop=simulate_teleop)
    assert fast.summary["loop"] == "compiled"
    fine = scenarios.with_overrides(sc, {"channel.delay": 0.0, "rate": 40000.0, "dt": 2.5e-5, "duration": 0.01})
    assert simulate_teleop_compiled(fine) is None  # a rate beyond the worker's 20 kHz
    assert run(fine, teleop=simulate_teleop).summary["loop"] == "python"


def test_a_run_that_turns_non_finite_says_where_as_the_python_loop_does():
    """A shape stiffness far past what 1 kHz holds diverges: the compiled loop gives the run to
    the Python loop, which stops at the same sample with its message and the samples so far."""
    sc = scenarios.with_overrides(scenarios.load("ch7-teleop"), {"duration": 2.0, "gains.Kv": [1000.0, 1000.0, 1000.0],
                                                                 "gains.Kp": [10000.0, 10000.0, 10000.0]})
    built = scenarios.build(sc)
    with pytest.raises(SimulationError) as py:
        python_loop(built.teleop, built.q0, duration=built.duration)
    with pytest.raises(SimulationError) as fast:
        simulate_teleop(sc, scenarios.build(sc))
    assert str(fast.value) == str(py.value) and ("non-finite" in str(py.value) or "torque is" in str(py.value))
    assert fast.value.result.info["loop"] == "python"
    assert len(fast.value.result.t) == len(py.value.result.t) < 2001
