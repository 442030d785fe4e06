"""The realtime worker (issue 5): telemetry ring, clock, safety, and the real worker process."""

import json
import os
import signal
import subprocess
import sys
import time
from multiprocessing import get_context

import numpy as np
import pytest

from controllers import GainError
from server import telemetry
from server.recorder import Recorder, loop_stats
from server.rt import DeadlineClock
from server.safety import ForceLimit, Safety
from server.worker import CommandError, CommandQueueFull, WorkerHandle

HERE = os.path.dirname(os.path.abspath(__file__))
if HERE not in sys.path:  # faulty_laws, for the law_wrapper tests (the spawned worker inherits sys.path)
    sys.path.insert(0, HERE)

# -- telemetry ring -----------------------------------------------------------------------


def test_ring_reader_gets_everything_and_is_told_what_it_lost():
    ring = telemetry.Ring.create(width=3, capacity=64)
    try:
        w = telemetry.Writer(ring)
        r = telemetry.Reader(ring, 0)
        for i in range(50):
            w.write(np.array([i, 2 * i, -i], float))
        b = r.read()
        assert b.lost == 0 and b.first == 0 and np.array_equal(b.rows[:, 0], np.arange(50))
        for i in range(50, 500):
            w.write(np.array([i, 2 * i, -i], float))
        b = r.read()  # fell behind by 450 > capacity: oldest dropped, counted
        assert b.lost + len(b.rows) == 450 and b.lost > 0
        assert np.array_equal(b.rows[:, 0], np.arange(b.first, 500)) and np.array_equal(b.rows[:, 1], 2 * b.rows[:, 0])
        assert r.read().rows.shape == (0, 3)
    finally:
        ring.close()


def _writer_proc(name, n):
    ring = telemetry.Ring.attach(name)
    w = telemetry.Writer(ring)
    for i in range(n):
        w.write(np.full(ring.width, float(i)))  # every column = the index: a torn row shows
    w.finish()
    ring.close()


def test_ring_across_processes_never_returns_a_torn_row():
    ring = telemetry.Ring.create(width=16, capacity=256)
    try:
        p = get_context("spawn").Process(target=_writer_proc, args=(ring.name, 200_000))
        p.start()
        r = telemetry.Reader(ring, 0)
        got, lost = 0, 0
        rng = np.random.default_rng(0)
        while True:
            b = r.read()
            got += len(b.rows)
            lost += b.lost
            if len(b.rows):
                assert np.all(b.rows == b.rows[:, :1])  # whole rows only
                assert np.array_equal(b.rows[:, 0], np.arange(b.first, b.first + len(b.rows)))
            if ring.closed and r.pos == ring.count:
                break
            time.sleep(rng.uniform(0, 2e-4))
        p.join()
        assert got + lost == 200_000 and got > 1000
    finally:
        ring.close()


# -- clock and safety -------------------------------------------------------------------


def test_clock_skips_and_counts_late_ticks():
    clock = DeadlineClock(1000.0)
    executed, missed = [], 0
    for i in range(60):
        w = clock.wait()
        executed.append(w.k)
        missed += w.missed
        assert w.late <= 1e-4 + 1e-9
        if i == 30:
            time.sleep(0.0035)  # a stall: the next 3 deadlines pass
    assert missed >= 3
    assert executed[-1] + 1 == len(executed) + missed  # deadlines = samples + missed


def test_saturation_force_limit_and_rate_limit():
    s = Safety(np.array([1.0, 1.0]), rate=100.0)
    out = s.apply(np.array([5.0, -5.0]), np.zeros(2), 1e-3)
    assert np.allclose(out, [0.1, -0.1])  # rate limit: 100 N m/s * 1 ms
    for _ in range(20):
        out = s.apply(np.array([5.0, -5.0]), np.zeros(2), 1e-3)
    assert np.allclose(out, [1.0, -1.0]) and s.flags["saturated"]  # saturated at tau_max
    assert np.allclose(s.zero(), 0.0)  # stopping is immediate

    fl = ForceLimit()
    J = np.eye(3) * 0.1  # tau = J^T f: 5 N asks for 0.5 N m per axis
    s = Safety(np.full(3, 10.0), rate=1e9, force_limit=fl, jacobian=lambda q: J)
    f_of = lambda tau: np.linalg.norm(np.linalg.solve(J.T, tau))  # noqa: E731
    tau = s.apply(np.array([0.5, 0.0, 0.0]), np.zeros(3), 1e-3)
    assert f_of(tau) == pytest.approx(3.3, rel=1e-3)  # the peak at first
    for _ in range(2500):  # held 2.5 s: ramped down to the continuous 0.88 N
        tau = s.apply(np.array([0.5, 0.0, 0.0]), np.zeros(3), 1e-3)
    assert f_of(tau) == pytest.approx(0.88, rel=1e-3)
    for _ in range(2500):  # released: recovers
        s.apply(np.zeros(3), np.zeros(3), 1e-3)
    assert fl.allowed == pytest.approx(3.3)


# -- the worker process ------------------------------------------------------------------


def _run(spec, until=None, commands=(), timeout=60.0):
    """Start a worker, record it, optionally send commands at given times; return data, columns, events, handle."""
    spec = dict(spec)
    out = spec.pop("out")
    spec.setdefault("miss_run_limit", 500)  # host stalls on a shared VM must not stop the tests that are not about them
    h = WorkerHandle(spec)
    info = h.start()
    rec = Recorder(h.ring, info["columns"], out).start()
    events = []
    t0 = time.monotonic()
    pending = sorted(commands, key=lambda c: c[0])
    while h.alive and time.monotonic() - t0 < timeout:
        now = time.monotonic() - t0
        while pending and pending[0][0] <= now:
            h.send(pending.pop(0)[1])
        events += h.events()
        if until and until(h):
            break
        time.sleep(0.01)
    h.wait(10)
    events += h.events()
    data = rec.finish(csv_name=None)
    return data, info["columns"], events, h


def _col(data, cols, name):
    idx = [i for i, c in enumerate(cols) if c == name or c.startswith(name + ".")]
    return data[:, idx]


def test_worker_runs_in_real_time_and_records_every_tick(tmp_path):
    data, cols, _, h = _run({"scenario": "ch7-teleop-offset", "duration": 1.5, "out": str(tmp_path)})
    assert h.info["compiled_loop"]  # the whole loop compiled (server/_fast_loop.py)
    fin = h.finished
    h.close()
    assert fin["reason"] == "duration"
    stats = loop_stats(data, cols, 1000.0, fin["missed"])
    assert stats["ticks"] + stats["missed_ticks"] == 1500  # duration x rate - missed
    assert stats["ticks"] == len(data) and stats["period_p50_us"] == pytest.approx(1000.0, abs=5.0)
    t = _col(data, cols, "t")[:, 0]
    assert np.all(np.diff(t) > 0) and t[-1] == pytest.approx(1.499, abs=0.002)
    xE = _col(data, cols, "xE_norm")[:, 0]
    assert xE[0] == pytest.approx(0.0362, abs=1e-3) and xE[-1] < 0.5 * xE[0]  # coordinating


def test_law_nan_latches_a_fault_zero_torque_and_the_loop_goes_on(tmp_path):
    spec = {"scenario": "ch7-teleop-offset", "duration": 0.8, "law_wrapper": "faulty_laws:nan_after", "out": str(tmp_path)}
    data, cols, events, h = _run(spec, commands=[(0.65, {"type": "reset_fault"})])
    assert not h.info["compiled_loop"]  # a wrapped law: the Python tick
    h.close()
    t, fault, tau = _col(data, cols, "t")[:, 0], _col(data, cols, "fault")[:, 0], _col(data, cols, "tau")
    faults = [e for e in events if e[0] == "fault"]
    assert faults and faults[0][1]["fault"] == "law_nonfinite"
    on = (fault > 0) & (t > 0.31)
    assert on.sum() > 100 and np.all(tau[on] == 0.0)  # zero torque while latched
    assert np.all(np.isfinite(tau))
    assert t[-1] > 0.79  # the loop kept running to the end


def test_law_that_raises_latches_and_the_loop_keeps_running(tmp_path):
    spec = {"scenario": "ch7-teleop-offset", "duration": 0.6, "law_wrapper": "faulty_laws:raise_after", "out": str(tmp_path)}
    data, cols, events, h = _run(spec)
    h.close()
    msgs = [e[1] for e in events if e[0] == "fault"]
    assert msgs[0]["fault"] == "law_exception" and "on purpose" in msgs[0]["message"]
    t, tau = _col(data, cols, "t")[:, 0], _col(data, cols, "tau")
    assert np.all(tau[t > 0.31] == 0.0) and t[-1] > 0.59


def test_more_than_20_missed_ticks_in_a_row_is_a_safe_stop(tmp_path):
    spec = {"scenario": "ch7-teleop-offset", "duration": 2.0, "law_wrapper": "faulty_laws:stall_once", "out": str(tmp_path),
            "miss_run_limit": 20}
    data, cols, _, h = _run(spec)
    fin = h.finished
    h.close()
    assert fin["reason"] == "safe_stop" and "missed_ticks" in fin["faults"]
    assert _col(data, cols, "miss_run").max() > 20
    assert _col(data, cols, "t")[-1, 0] < 0.5  # stopped right after the stall at 0.3 s


def test_worker_death_is_reported_and_the_state_at_death_is_kept(tmp_path):
    p = subprocess.run([sys.executable, "-m", "teletune.cli", "run", "ch7-teleop-offset", "--realtime", "--duration", "2",
                        "--law-wrapper", "faulty_laws:die_after", "--miss-limit", "500", "--out", str(tmp_path), "--json"],
                       capture_output=True, text=True, timeout=300, env=dict(os.environ, PYTHONPATH=HERE))
    assert p.returncode == 1 and "worker died" in p.stderr, (p.returncode, p.stderr[-2000:], p.stdout[-600:])
    s = json.loads(p.stdout.strip().splitlines()[-1])
    assert "exit code 3" in s["error"]
    assert s["sim_time_s"] == pytest.approx(0.3, abs=0.01)  # recorded up to the moment it died
    assert (tmp_path / "timeseries.csv").read_text().count("\n") == s["samples"] + 1


PARENT = """
import os, sys, time
sys.path.insert(0, {here!r})
from server.worker import WorkerHandle
h = WorkerHandle({{"scenario": "ch7-teleop-offset", "duration": 60, "miss_run_limit": 100000}})
h.start()
print(h.proc.pid, flush=True)
time.sleep(60)
"""


def _gone(pid):
    try:
        with open(f"/proc/{pid}/status") as fh:
            return any(line.startswith("State:") and ("Z" in line or "X" in line) for line in fh)
    except FileNotFoundError:
        return True


def test_parent_death_stops_the_worker_within_100_ms():
    p = subprocess.Popen([sys.executable, "-c", PARENT.format(here=HERE)], stdout=subprocess.PIPE, text=True)
    try:
        pid = int(p.stdout.readline())
        assert not _gone(pid)
        time.sleep(0.3)
        os.kill(p.pid, signal.SIGKILL)
        t0 = time.monotonic()
        while not _gone(pid) and time.monotonic() - t0 < 2.0:
            time.sleep(0.002)
        elapsed = time.monotonic() - t0
    finally:
        p.kill()
    assert _gone(pid)
    assert elapsed < 0.1, f"the worker took {elapsed * 1e3:.0f} ms to exit"


def test_heartbeat_loss_holds_the_slave_in_place(tmp_path):
    beats = [(0.1 * i, {"type": "heartbeat"}) for i in range(1, 12)]  # up to 1.1 s, then silence
    spec = {"scenario": "ch8-teleop-redundant", "duration": 3.0, "heartbeat_timeout": 0.25, "out": str(tmp_path)}
    data, cols, events, h = _run(spec, commands=beats)
    h.close()
    t, hold = _col(data, cols, "t")[:, 0], _col(data, cols, "hold")[:, 0]
    q = _col(data, cols, "q")[:, 2:]
    qd = _col(data, cols, "qd")[:, 2:]
    assert hold[t < 0.9].max() == 0.0 and hold[t > 1.8].min() == 1.0
    held = t > 2.1
    assert np.abs(qd[held]).max() < 0.02  # at rest
    assert np.abs(q[held] - q[held][0]).max() < 2e-3  # and in place, under a position hold
    assert any(e[0] == "hold" for e in events)


def test_gain_commands_are_validated_applied_bumplessly_and_the_queue_is_bounded(tmp_path):
    h = WorkerHandle({"scenario": "ch7-teleop-offset", "duration": 30, "miss_run_limit": 500})
    with pytest.raises(GainError, match="Kp"):
        h.send({"type": "gains", "values": {"Kp": float("nan")}})
    with pytest.raises(CommandError, match="allowed"):
        h.send({"type": "explode"})
    info = h.start()
    rec = Recorder(h.ring, info["columns"], tmp_path).start()
    time.sleep(0.5)
    h.send({"type": "gains", "values": {"Kp": 200.0, "Kv": 30.0}})
    time.sleep(0.5)
    full = 0
    for _ in range(2000):  # a flood: the queue is bounded, the excess is refused, nothing blocks
        try:
            h.send({"type": "heartbeat"})
        except CommandQueueFull:
            full += 1
    time.sleep(0.3)
    h.stop()
    data = rec.finish(csv_name=None)
    cols = info["columns"]
    h.close()
    assert full > 0
    tau = _col(data, cols, "tau")
    step = np.abs(np.diff(tau, axis=0)).max()
    tau_max = 3.3 * 0.3  # the largest joint limit of the Omni is below this
    assert step <= tau_max / 0.02 * 1e-3 * 2 + 1e-12  # never more than the rate limit per tick (x2: a missed tick)
    xE = _col(data, cols, "xE_norm")[:, 0]
    t = _col(data, cols, "t")[:, 0]
    def rate(a, b):  # decay rate of |x_E| [1/s] over [a, b]
        sel = (t > a) & (t < b)
        return -np.polyfit(t[sel], np.log(xE[sel]), 1)[0]

    # (7.14): x_E decays at about K_p/K_v: 2 /s before, 6.7 /s after the change at ~0.5 s
    assert rate(0.1, 0.4) == pytest.approx(2.0, rel=0.3)
    assert rate(0.8, 1.1) > 2.0 * rate(0.1, 0.4)


@pytest.mark.parametrize("scenario", ["ch7-teleop-offset", "ch8-teleop-redundant", "ch8-teleop-redundant-100hz"])
def test_compiled_tick_equals_the_python_tick(scenario):
    """server/_fast_tick.py against TeleopExperiment's Python tick, in-process, over 2500
    ticks with a gain change and a moved operator target in the middle."""
    from server.experiment import ExperimentSpec, build

    recs = []
    for fast in (True, False):
        exp = build(ExperimentSpec(scenario=scenario))
        exp.use_fast = fast
        assert exp._fast is not None
        rows = []
        for k in range(2500):
            if k == 1000:
                exp.command({"type": "gains", "values": {"Kv": 12.0, "Kp": 9.0}}, 1.0)
            if k == 1500 and exp.setup.coupling is not None:
                exp.command({"type": "operator_target", "target": list(exp.pair.master.fk(exp.master.y[:2]) + 0.002)}, 1.5)
            rows.append(exp.tick(k, k * 1e-3, 1e-3 if k else 0.0, (0.0, 0.0, 0, 0)).copy())
        recs.append(np.array(rows))
    scale = np.abs(recs[1]).max(axis=0) + 1e-12
    assert np.all(np.abs(recs[0] - recs[1]) <= 1e-9 * scale)


def test_simulated_device_at_4_khz(tmp_path):
    data, cols, _, h = _run({"scenario": "ch7-teleop-offset", "duration": 0.5, "rate": 4000.0, "out": str(tmp_path)})
    fin = h.finished
    h.close()
    st = loop_stats(data, cols, 4000.0, fin["missed"])
    assert st["ticks"] + st["missed_ticks"] == 2000
    assert st["period_p50_us"] == pytest.approx(250.0, abs=3.0)
    from server.recorder import LiveStats

    live = LiveStats(cols, 4000.0)
    live.update(data)
    assert live.stats()["ticks"] == min(4000, len(data))
    assert "Hz" in live.line()


# -- the compiled loop (server/_fast_loop.py), in-process ---------------------------------


class _St:
    prev_k, missed_total, busy_prev, taken = -1, 0, 0.0, 0


def _loop(scenario, n_ticks, capacity):
    """An experiment, a ring, a clock and the compiled loop in this process, warmed up and
    with the clock just restarted: (experiment, ring, clock, loop, loop state)."""
    from server import _fast_loop
    from server.experiment import ExperimentSpec, build

    exp = build(ExperimentSpec(scenario=scenario))
    ring = telemetry.Ring.create(exp.width, capacity)
    clock = DeadlineClock(1000.0)
    loop = _fast_loop.CompiledLoop(clock, ring, n_ticks, os.getppid(), 10_000)
    st = _St()
    loop.warm_up(exp, st)
    clock.restart()
    return exp, ring, clock, loop, st


def _compiled(scenario, ticks):
    """Run the compiled loop in this process for ``ticks`` ticks, with a gain change in the
    middle; returns the experiment, the recorded rows and the loop."""
    from server import _fast_loop

    exp, ring, clock, loop, st = _loop(scenario, ticks // 2, 4096)
    assert loop.run(exp, st) == _fast_loop.R_END
    assert ring.count + st.missed_total == ticks // 2  # every deadline before the end run or counted
    count1, missed1, k1 = ring.count, st.missed_total, clock.k  # k1: the deadline woken for, not run
    exp.command({"type": "gains", "values": {"Kv": 12.0, "Kp": 9.0}}, 0.0)
    loop.li[_fast_loop.LI_NTICKS] = ticks
    assert loop.run(exp, st) == _fast_loop.R_END
    assert (ring.count - count1) + (st.missed_total - missed1) == ticks - 1 - k1
    rows = ring.data[: ring.count].copy()
    ring.close()
    return exp, rows, loop, st


def test_compiled_loop_equals_the_python_tick():
    """The compiled loop's records equal TeleopExperiment's Python tick at the same ticks, with
    a gain change in the middle: the force limit, law time, plant times and columns."""
    from server.experiment import ExperimentSpec, build

    exp, rows, _, _ = _compiled("ch7-teleop-offset", 600)
    assert exp.safe[0].force_limit is not None  # the Omni's force limit is in the comparison
    ref = build(ExperimentSpec(scenario="ch7-teleop-offset"))
    ref.use_fast = False
    prev = -1
    want = []
    for k in rows[:, 1].astype(int):
        if prev < 300 <= k:
            ref.command({"type": "gains", "values": {"Kv": 12.0, "Kp": 9.0}}, 0.0)
        dt = (k - prev) * 1e-3 if prev >= 0 else 0.0
        want.append(ref.tick(k, k * 1e-3, dt, (0.0, 0.0, 0, 0)).copy())
        prev = k
    want = np.array(want)
    timing = [2, 3, 4, 5, 6, 10]  # wall, late, compute, missed, run, busy: the clock's own
    keep = [j for j in range(rows.shape[1]) if j not in timing]
    scale = np.abs(want[:, keep]).max(axis=0) + 1e-12
    assert np.all(np.abs(rows[:, keep] - want[:, keep]) <= 1e-9 * scale)
    assert exp.t_law == pytest.approx(ref.t_law, abs=1e-12)
    assert exp.safe[0].force_limit.allowed == pytest.approx(ref.safe[0].force_limit.allowed, abs=1e-12)
    assert np.all(rows[:, 4] > 0) and np.all(rows[:, 3] <= 100.0 + 1e-6)  # compute measured; wakes within 0.1 T


def test_compiled_loop_returns_a_non_finite_law_output_unwritten_with_zero_torque():
    from server import _fast_loop

    exp, ring, _, loop, st = _loop("ch7-teleop-offset", 1000, 64)
    assert exp.fast_args()[34] is exp.law._G
    exp.law._G[0] = np.nan  # the law's K_v, poisoned in place
    assert loop.run(exp, st) == _fast_loop.R_STATUS and st.status == 1
    assert ring.count == 0  # not published: the worker latches the fault first
    o = exp.offsets()["tau"]
    assert np.all(exp.rec[o : o + exp.pair.n] == 0.0)  # zero torque from the arms' safety stage
    assert np.all(exp.safe[0].prev == 0.0) and np.all(exp.safe[1].prev == 0.0)
    exp.fast_status(st.status)
    assert "law_nonfinite" in exp.faults and not exp.fast_ready(st.wake.k * 1e-3)
    ring.close()


def test_commands_bring_the_compiled_loop_back_to_python():
    from server import _fast_loop

    exp, ring, _, loop, st = _loop("ch7-teleop-offset", 1000, 64)
    ring.note_sent()
    assert loop.run(exp, st) == _fast_loop.R_COMMANDS
    # after one tick, written (deadlines the host made us miss before it are counted)
    assert ring.count == 1 and st.prev_k == int(ring.data[0, 1]) == st.missed_total
    st.taken = 1
    exp.last_heartbeat, exp.spec.heartbeat_timeout = 0.0, 0.02
    assert loop.run(exp, st) == _fast_loop.R_HANDOVER  # the heartbeat is lost: Python holds
    assert st.wake.k >= 21 and st.wake.k * 1e-3 > 0.02  # the first tick after 20 ms
    assert ring.count + st.missed_total == st.wake.k  # every earlier deadline run or counted
    ring.close()


def test_a_stalled_compiled_loop_is_a_safe_stop(tmp_path):
    """The compiled loop's own miss count: the worker is stopped (SIGSTOP) for 60 ms."""
    spec = {"scenario": "ch7-teleop-offset", "duration": 3.0, "miss_run_limit": 20}
    h = WorkerHandle(spec)
    info = h.start()
    assert info["compiled_loop"]
    rec = Recorder(h.ring, info["columns"], tmp_path).start()
    time.sleep(0.4)
    os.kill(h.proc.pid, signal.SIGSTOP)
    time.sleep(0.06)
    os.kill(h.proc.pid, signal.SIGCONT)
    h.wait(10)
    h.events()
    data = rec.finish(csv_name=None)
    fin = h.finished
    cols = info["columns"]
    h.close()
    assert fin["reason"] == "safe_stop" and "missed_ticks" in fin["faults"]
    assert _col(data, cols, "miss_run").max() > 20
    assert _col(data, cols, "t")[-1, 0] < 1.5


@pytest.mark.parametrize("scenario", ["ch3-emk-nullspace", "ch3-adaptive-nullspace", "ch4-extended-adaptive"])
def test_compiled_arm_tick_equals_the_python_tick(scenario):
    """server/_fast_tick.arm_tick against ArmExperiment's Python tick, in-process, over 2000
    ticks with a gain change in the middle (the law's state too: adaptive laws)."""
    from server.experiment import ExperimentSpec, build

    recs = []
    for fast in (True, False):
        exp = build(ExperimentSpec(scenario=scenario))
        exp.use_fast = fast
        assert exp._fast is not None
        rows = []
        for k in range(2000):
            if k == 1000:
                exp.command({"type": "gains", "values": {"alpha": 5.0}}, 1.0)
            rows.append(exp.tick(k, k * 1e-3, 1e-3 if k else 0.0, (0.0, 0.0, 0, 0)).copy())
        recs.append(np.array(rows))
    scale = np.abs(recs[1]).max(axis=0) + 1e-12
    assert np.all(np.abs(recs[0] - recs[1]) <= 1e-9 * scale)


def test_compiled_loop_runs_a_single_arm(tmp_path):
    """ch3 in the worker: the compiled loop, every tick recorded, and the law tracking."""
    data, cols, _, h = _run({"scenario": "ch3-emk-nullspace", "duration": 1.0, "out": str(tmp_path)})
    fin = h.finished
    assert h.info["compiled_loop"]
    h.close()
    assert fin["reason"] == "duration"
    st = loop_stats(data, cols, 1000.0, fin["missed"])
    assert st["ticks"] + st["missed_ticks"] == 1000 and st["ticks"] == len(data)
    x, xd = _col(data, cols, "x"), _col(data, cols, "xd")
    e = np.linalg.norm(x - xd, axis=1)
    assert e[-1] < 0.5 * e[:10].max() + 1e-4  # tracking: the error shrinks
