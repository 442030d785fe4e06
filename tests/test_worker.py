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
from server.realtime import messages as msg
from server.realtime import telemetry
from server.realtime.cpus import usable_cpus
from server.realtime.handle import CommandError, CommandQueueFull, WorkerError, WorkerHandle
from server.realtime.recorder import Recorder, loop_stats
from server.realtime.rt import DeadlineClock
from server.realtime.safety import ForceLimit, Safety
from server.realtime.spec import ExperimentSpec, WorkerConfig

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
    """Deadlines are absolute: a stall skips the deadlines it covers and counts them; a tick
    never runs before its deadline."""
    clock = DeadlineClock(1000.0)
    executed, missed, stalled_at = [], 0, None
    for i in range(60):
        w = clock.wait()
        executed.append(w.k)
        missed += w.missed
        assert w.late >= 0.0 and w.deadline == w.k * clock.T  # never early, on the grid
        if i == 30:
            stalled_at = w.k
            time.sleep(0.0035)  # a stall: the next 3 deadlines pass
    after = executed[executed.index(stalled_at) + 1]
    assert after >= stalled_at + 4  # the deadlines inside the stall were skipped, not run late
    assert missed >= 3
    assert executed[-1] + 1 == len(executed) + missed  # deadlines = samples + missed


def test_saturation_and_rate_limit():
    s = Safety(np.array([1.0, 1.0]), rate=100.0)
    out = s.apply(np.array([5.0, -5.0]), np.zeros(2), 1e-3)
    assert np.allclose(out, [0.1, -0.1])  # rate limit: 100 N m/s * 1 ms
    for _ in range(20):
        out = s.apply(np.array([5.0, -5.0]), np.zeros(2), 1e-3)
    assert np.allclose(out, [1.0, -1.0]) and s.flags["saturated"]  # saturated at tau_max
    # towards zero after two missed ticks: the limit scales with the time since the last tick (3 ms)
    assert np.allclose(s.apply(np.array([0.0, 0.0]), np.zeros(2), 3e-3), [0.7, -0.7])
    assert np.allclose(s.zero(), 0.0)  # stopping is immediate


def test_force_limit_ramps_down_to_the_continuous_force_and_recovers():
    """The Omni's end-effector force limit: 3.3 N peak, down to 0.88 N at (3.3 - 0.88)/2 =
    1.21 N/s while more than 0.88 N is asked, back up at the same rate once it is not."""
    fl = ForceLimit()
    J = np.eye(3) * 0.1  # tau = J^T f: 5 N asks for 0.5 N m per axis
    s = Safety(np.full(3, 10.0), rate=1e9, force_limit=fl, jacobian=lambda q: J)
    f_of = lambda tau: np.linalg.norm(np.linalg.solve(J.T, tau))  # noqa: E731
    slope, T = 1.21, 1e-3
    for k in range(2500):  # held at 5 N for 2.5 s
        f = f_of(s.apply(np.array([0.5, 0.0, 0.0]), np.zeros(3), T))
        assert f == pytest.approx(max(0.88, 3.3 - slope * k * T), abs=1e-9), k  # the allowed force before this tick
    assert f_of(s.apply(np.array([0.5, 0.0, 0.0]), np.zeros(3), T)) == pytest.approx(0.88, abs=1e-12)
    for k in range(1, 1001):  # released (0.5 N asked) for 1 s: the allowance climbs at 1.21 N/s
        s.apply(np.array([0.05, 0.0, 0.0]), np.zeros(3), T)
        assert fl.allowed == pytest.approx(min(3.3, 0.88 + slope * k * T), abs=1e-9), k
    assert fl.allowed == pytest.approx(3.3 - 1.21, abs=1e-9)  # 2.09 N after 1 s
    assert f_of(s.apply(np.array([0.5, 0.0, 0.0]), np.zeros(3), T)) == pytest.approx(2.09, abs=1e-9)
    for _ in range(2000):
        s.apply(np.zeros(3), np.zeros(3), T)
    assert fl.allowed == pytest.approx(3.3)  # fully recovered, and never beyond the peak


# -- the worker process ------------------------------------------------------------------


class _Live:
    """What a test sees of a running worker: the latest sample time, from the recorder."""

    def __init__(self, it):
        self.it, self.t = it, -1.0

    def __call__(self, rows):  # the recorder's thread
        self.t = float(rows[-1, self.it])


def _run(spec, until=None, commands=(), timeout=60.0):
    """Start a worker, record it, and send commands when the recorded *sample time* reaches
    their times (not on the wall clock: a stalled host moves both alike). Returns the data,
    the columns, the events, the handle and the sample time at which each command was sent."""
    spec = dict(spec)
    out = spec.pop("out")
    config = WorkerConfig(law_wrapper=spec.pop("law_wrapper", None), libhd=spec.pop("libhd", None))  # server-side
    spec.setdefault("miss_run_limit", 500)  # host stalls on a shared VM must not stop the tests that are not about them
    h = WorkerHandle(spec, config)
    info = h.start()
    rec = Recorder(h.ring, info.columns, out, period=0.005)
    live = _Live(info.columns.index("t"))
    rec.callbacks.append(live)
    rec.start()
    events, sent, seqs = [], [], []
    t0 = time.monotonic()
    pending = sorted(commands, key=lambda c: c[0])
    while h.alive and time.monotonic() - t0 < timeout:
        while pending and pending[0][0] <= live.t:
            _, cmd = pending.pop(0)
            seqs.append(h.heartbeat() if cmd == "heartbeat" else h.send(cmd))
            sent.append(live.t)
        events += h.events()
        if until and until(h, live.t):
            break
        time.sleep(0.002)
    if until:
        h.stop()
    h.wait(10)
    events += h.events()
    data = rec.finish(csv_name=None)
    h.sent_at = sent  # the sample time [s] at which each command was sent
    ticks = {seq: ev.tick for ev in events if isinstance(ev, msg.Applied) for seq in ev.seqs}
    h.applied_at = [ticks.get(seq) for seq in seqs]  # the tick from which each was in effect (None: never)
    return data, info.columns, events, h


def _col(data, cols, name):
    idx = [i for i, c in enumerate(cols) if c == name or c.startswith(name + ".")]
    return data[:, idx]


def _ticks_ok(data, cols, T, n_deadlines, missed):
    """Every deadline ran or was counted as missed; samples on the tick grid, in order."""
    k = _col(data, cols, "tick")[:, 0]
    t = _col(data, cols, "t")[:, 0]
    assert len(k) + missed == n_deadlines and k[-1] <= n_deadlines - 1
    assert np.all(np.diff(k) >= 1) and np.array_equal(t, k * T)


def test_worker_runs_in_real_time_and_records_every_tick(tmp_path):
    spec = {"scenario": "ch7-teleop-offset", "duration": 1.5}
    data, cols, _, h = _run({**spec, "out": str(tmp_path)})
    assert h.info.compiled_loop  # the whole loop compiled (server/realtime/_fast_loop.py)
    fin = h.finished
    h.close()
    assert fin.reason == "duration"
    _ticks_ok(data, cols, 1e-3, 1500, fin.missed)
    # the first deadline lies 5 ms ahead of the clock's start: on time, unless the host stalled
    # the worker right then (seen once on a loaded CI host: the first row was tick 1)
    assert _col(data, cols, "tick")[0, 0] <= 5
    stats = loop_stats(data, cols, 1000.0, fin.missed)
    assert stats["ticks"] + stats["missed_ticks"] == 1500 and stats["ticks"] == len(data)
    xE = _col(data, cols, "xE_norm")[:, 0]
    assert xE[0] == pytest.approx(0.0362, abs=1e-3)
    # coordinating: (7.14) with K_p/K_v = 2 /s predicts x_E(t) = x_E(0) exp(-2 t) (0.048 seen
    # offline at 1.5 s), checked on the same experiment ticked at every deadline in this
    # process: a long host stall early in the worker's run holds the large first torque and
    # moves x_E off (7.14), as it should (see the 4 kHz test). The worker must equal its own
    # ticks replayed, gaps and all.
    _as_replayed(data, cols, spec, 1e-3)
    every = _replayed(spec, np.arange(1500.0), 1e-3)
    xE_every = every[:, cols.index("xE_norm")]
    assert xE_every[-1] / xE_every[0] == pytest.approx(np.exp(-2.0 * 1.499), rel=0.1)


def _law_time(data, cols, rate=1000.0):
    """The law's time of each recorded row of a run without pauses, as the worker computes it:
    the periods since the first executed tick, times the period."""
    k = _col(data, cols, "tick")[:, 0].astype(np.int64)
    return (k - k[0]) * (1.0 / rate)


def test_law_nan_latches_a_fault_zero_torque_and_the_loop_goes_on(tmp_path):
    spec = {"scenario": "ch7-teleop-offset", "duration": 0.8, "law_wrapper": "faulty_laws:nan_after", "out": str(tmp_path)}
    data, cols, events, h = _run(spec)
    assert not h.info.compiled_loop  # a wrapped law: the Python tick
    fin = h.finished
    h.close()
    t, fault, tau = _col(data, cols, "t")[:, 0], _col(data, cols, "fault")[:, 0], _col(data, cols, "tau")
    faults = [e for e in events if isinstance(e, msg.Fault)]
    assert len(faults) == 1 and faults[0].fault == "law_nonfinite"  # latched once
    # from the first bad tick on: the first row whose law time (the worker counts it in periods:
    # n_law T, n_law the deadlines since the first executed tick) has reached 0.3 s
    first = int(np.flatnonzero(fault == 1)[0])
    assert first == int(np.flatnonzero(_law_time(data, cols) >= 0.3)[0]) and t[first] >= 0.3 - 1e-12, t[first]
    assert np.all(fault[:first] == 0) and np.all(fault[first:] == 1)
    assert np.all(tau[first:] == 0.0) and np.all(np.isfinite(tau))  # zero torque while latched
    _ticks_ok(data, cols, 1e-3, 800, fin.missed)  # the loop kept running to the end


def test_reset_fault_clears_the_bit_and_the_torque_ramps_back(tmp_path):
    """A law that returns NaN between 0.3 s and 0.5 s, then recovers: reset_fault at 0.6 s
    clears the fault, and the torque comes back from zero at the rate limit, per joint."""
    from robots import get_robot

    # 2.5 s: the reset is sent when the recorded time reaches 0.6 s, and a parent the host
    # stalls sees that late (a clean-clone run's 1.2 s worker had ended before it took it)
    spec = {"scenario": "ch7-teleop-offset", "duration": 2.5, "law_wrapper": "faulty_laws:nan_between", "out": str(tmp_path)}
    data, cols, events, h = _run(spec, commands=[(0.6, {"type": "reset_fault"})])
    fin = h.finished
    h.close()
    k = _col(data, cols, "tick")[:, 0]
    fault, tau, tau_cmd = _col(data, cols, "fault")[:, 0], _col(data, cols, "tau"), _col(data, cols, "tau_cmd")
    t_sent, k_reset = h.sent_at[0], h.applied_at[0]
    assert k_reset is not None and k_reset * 1e-3 > t_sent  # the worker applied it after it was sent
    latched = (_law_time(data, cols) >= 0.3) & (k < k_reset)
    assert np.all(fault[latched] == 1) and np.all(tau[latched] == 0.0)
    first = int(np.flatnonzero(k >= k_reset)[0])  # the first tick the reset is in effect
    assert np.all(fault[first:] == 0)  # cleared from that very tick, and it stays
    tmax = np.concatenate([get_robot("omni").limits.tau_max] * 2)
    rate = tmax / 0.02  # the default: full range in 20 ms
    dk = np.diff(k[first - 1 :])[:, None]
    steps = np.abs(np.diff(tau[first - 1 :], axis=0))
    assert np.all(steps <= rate * dk * 1e-3 + 1e-12)  # from zero, never faster than the rate limit
    assert np.any(steps >= 0.999 * rate * dk * 1e-3)  # ... and the limit is what shaped it
    assert np.allclose(tau[-50:], np.clip(tau_cmd[-50:], -tmax, tmax), atol=1e-12)  # caught up
    assert fin.faults == {}  # nothing latched at the end
    assert [e.fault for e in events if isinstance(e, msg.Fault)] == ["law_nonfinite"]


def test_law_that_raises_latches_and_the_loop_keeps_running(tmp_path):
    spec = {"scenario": "ch7-teleop-offset", "duration": 0.6, "law_wrapper": "faulty_laws:raise_after", "out": str(tmp_path)}
    data, cols, events, h = _run(spec)
    h.close()
    msgs = [e for e in events if isinstance(e, msg.Fault)]
    assert msgs[0].fault == "law_exception" and "on purpose" in msgs[0].message
    t, tau = _col(data, cols, "t")[:, 0], _col(data, cols, "tau")
    assert np.all(tau[t > 0.31] == 0.0) and t[-1] > 0.59


def test_more_than_20_missed_ticks_in_a_row_is_a_safe_stop(tmp_path):
    """``stop_on_missed`` (the Omni's default; asked for here on the simulator)."""
    spec = {"scenario": "ch7-teleop-offset", "duration": 2.0, "law_wrapper": "faulty_laws:stall_once", "out": str(tmp_path),
            "miss_run_limit": 20, "stop_on_missed": True}
    data, cols, _, h = _run(spec)
    fin = h.finished
    h.close()
    assert fin.reason == "safe_stop" and "missed_ticks" in fin.faults
    assert _col(data, cols, "miss_run").max() > 20
    assert _col(data, cols, "t")[-1, 0] < 0.5  # stopped right after the stall at 0.3 s


def test_on_the_simulator_a_stall_is_reported_and_the_run_goes_on(tmp_path):
    """The simulator's default: the same stall gives a Stall event, no fault, and the run
    reaches its end with the torque still applied after it."""
    spec = {"scenario": "ch7-teleop-offset", "duration": 1.0, "law_wrapper": "faulty_laws:stall_once", "out": str(tmp_path),
            "miss_run_limit": 20}
    assert ExperimentSpec.model_validate({k: v for k, v in spec.items() if k in ("scenario", "duration")}).stops_on_missed is False
    assert ExperimentSpec.model_validate({"scenario": "ch5-robust", "device": "omni"}).stops_on_missed is True
    data, cols, events, h = _run(spec)
    fin = h.finished
    h.close()
    stalls = [e for e in events if isinstance(e, msg.Stall)]
    assert fin.reason == "duration" and fin.faults == {}, fin
    assert len(stalls) == 1 and stalls[0].missed > 20 and 0.3 < stalls[0].t < 0.45, stalls
    t = _col(data, cols, "t")[:, 0]
    # it ran to its end: the last tick is the one before t = 1 s, or a few before it when the
    # loop's last deadlines were missed on a loaded machine (a CI run's ended at 0.997 s)
    assert 0.99 <= t[-1] <= 0.999 + 1e-9, t[-1]
    assert np.abs(_col(data, cols, "tau")[t > 0.5]).max() > 0  # no zero-torque latch after the stall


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
from server.realtime.spec import ExperimentSpec, WorkerConfig
from server.realtime.handle import WorkerHandle
spec = {spec!r}
h = WorkerHandle(spec, WorkerConfig(libhd=spec.pop("libhd", None)))
h.start()
print(h.proc.pid, h.ring.name, flush=True)
time.sleep(60)
"""


def _gone(pid):
    try:
        with open(f"/proc/{pid}/status") as fh:
            return any(line.startswith("State:") and ("Z" in line or "X" in line) for line in fh)
    except FileNotFoundError:
        return True


def _kill_parent(spec, env=None):
    """Start a parent process that starts a worker, let it run 300 ticks, SIGKILL the parent;
    returns (the worker's ticks after the parent's death [count], the death's CLOCK_MONOTONIC
    [ns]). The ticks are read off the worker's telemetry ring (attached here before the kill, so
    it outlives the parent): a count of the loop's own deadlines after the death's time,
    whatever this process's own scheduling on a loaded host. The loop's start t0 [ns] (its ``wall``
    column is wake - t0 [s]) is bounded from above by sampling the ring: a row read at
    monotonic time ``now`` was woken before it, so t0 <= now - wall; the smallest bound over
    the samples overcounts the ticks after the kill by at most the sampling's latency."""
    p = subprocess.Popen([sys.executable, "-c", PARENT.format(here=HERE, spec=spec)], stdout=subprocess.PIPE,
                         text=True, env=env)
    ring = None
    try:
        pid_s, name = p.stdout.readline().split()
        pid = int(pid_s)
        assert not _gone(pid)
        ring = telemetry.Ring.attach(name)
        reader = telemetry.Reader(ring, None)
        tick = None
        deadline = time.monotonic() + 30
        tick_col, wall_col = 1, 2  # the layout's second and third columns (server.realtime.telemetry.HEADER_COLUMNS)
        assert telemetry.HEADER_NAMES[tick_col] == "tick" and telemetry.HEADER_NAMES[wall_col] == "wall"
        t0_up = None
        while ring.count < 300:
            assert time.monotonic() < deadline, "the worker did not record 300 ticks in 30 s"
            row = reader.latest()
            if row is not None:
                bound = time.monotonic_ns() - float(row[wall_col]) * 1e9
                t0_up = bound if t0_up is None else min(t0_up, bound)
            time.sleep(0.002)
        assert t0_up is not None
        kill_ns = time.monotonic_ns()
        os.kill(p.pid, signal.SIGKILL)
        # the parent's death: its exit is complete (and its children re-parented, which is what
        # the worker watches) when it can be waited for; the kernel takes a while to tear down a
        # parent that has numba and LLVM mapped (126 ms from the kill, once, in a loaded run).
        # This process may notice it late, which can only undercount by that scheduling delay.
        p.wait(timeout=10)
        killed_ns = time.monotonic_ns()
        print(f"the parent's death {(killed_ns - kill_ns) * 1e-6:.1f} ms after the SIGKILL")  # shown on a failure
        deadline = time.monotonic() + 10
        while not _gone(pid):
            assert time.monotonic() < deadline, "the worker outlived its parent by 10 s"
            time.sleep(0.002)
        n = min(ring.count, ring.capacity - 1)  # not the slot a next write would fill
        rows = ring.data[(np.arange(ring.count - n, ring.count)) % ring.capacity]
        after = t0_up + rows[:, wall_col] * 1e9 > killed_ns  # woken after the death (or within the bound's slack)
        assert not after.all(), "the ring holds no tick from before the death"
        tick = int(rows[~after][-1, tick_col])  # the last tick before the death
        last = int(rows[-1, tick_col])
    finally:
        p.kill()
        if ring is not None:
            ring.close()
    return last - tick, killed_ns


def test_parent_death_stops_the_compiled_loop_within_100_ms():
    """The loop reads its parent's pid at every wake: it stops within 100 of its own deadlines
    (1 kHz) of the parent's death, and then the process exits."""
    after, _ = _kill_parent({"scenario": "ch7-teleop-offset", "duration": 60, "miss_run_limit": 100000})
    assert 0 <= after < 100, f"the worker ran {after} ticks after its parent died"


def test_parent_death_zeroes_the_omni_torque_within_100_ms(fake_lib, tmp_path):
    """On the (stand-in) Omni: the worker commands zero torque, a servo frame sends it, and the
    device is released, within 100 ms of the parent's death: the stand-in's log (written when its
    scheduler stops) says the last torque it was sent was zero, and when its last frame with a
    non-zero torque was."""
    log = tmp_path / "hd.log"
    env = dict(os.environ, FAKE_HD_LOG=str(log))
    spec = {"scenario": "ch5-robust", "duration": 60, "device": "omni", "libhd": fake_lib, "miss_run_limit": 100000}
    after, killed_ns = _kill_parent(spec, env)
    assert 0 <= after < 100, f"the worker ran {after} ticks after its parent died"
    last = [float(v) for v in log.read_text().split()]
    assert last[:3] == [0.0, 0.0, 0.0]  # the last torque the device was sent [mN m]
    assert last[3] > 1.0 and last[4] > 200  # it was driven before (largest |tau| in mN m, frames)
    assert (last[5] - killed_ns) * 1e-6 < 100.0  # and its last non-zero torque within 100 ms of the death


def test_heartbeat_loss_zeroes_the_master_and_holds_the_slave_in_place(tmp_path):
    """Heartbeats every 50 ms of sample time until 1.1 s, then none: 0.25 s later the slave
    holds its position (joint PD + gravity) and the master gets zero torque at once."""
    beats = [(0.05 * i, "heartbeat") for i in range(1, 23)]
    spec = {"scenario": "ch8-teleop-redundant", "duration": 3.0, "heartbeat_timeout": 0.25, "out": str(tmp_path)}
    data, cols, events, h = _run(spec, commands=beats)
    h.close()
    t, hold = _col(data, cols, "t")[:, 0], _col(data, cols, "hold")[:, 0]
    tau = _col(data, cols, "tau")
    q, qd = _col(data, cols, "q")[:, 2:], _col(data, cols, "qd")[:, 2:]
    last_beat = h.sent_at[-1]
    on = np.flatnonzero(hold == 1.0)
    assert np.all(hold[t <= last_beat] == 0.0)  # no hold while the beats came
    t_hold = t[on[0]]
    # the timeout after the last beat, which the worker applied some time after it was sent
    # (the queue's feeder thread and the host take tens of ms under load)
    assert last_beat + 0.25 <= t_hold <= last_beat + 0.5
    assert np.all(hold[on[0] :] == 1.0)  # and it stays
    assert np.all(tau[on[0] :, :2] == 0.0)  # the master is limp from the first hold tick
    assert np.abs(tau[on[0] :, 2:]).max() > 1e-3  # the slave is actively held
    held = t > t_hold + 1.0
    assert np.abs(qd[held]).max() < 0.02  # at rest
    assert np.abs(q[held] - q[held][0]).max() < 2e-3  # and in place, under a position hold
    assert sum(isinstance(e, msg.Hold) for e in events) == 1


def _rate_limit_steps_ok(data, cols, tau_max, T):
    """|tau_j(k) - tau_j(k')| <= rate_j (k - k') T between consecutive records, rate_j =
    tau_max_j / 20 ms (the default); returns the largest step relative to its limit."""
    k = _col(data, cols, "tick")[:, 0]
    allowed = (tau_max / 0.02) * np.diff(k)[:, None] * T
    steps = np.abs(np.diff(_col(data, cols, "tau"), axis=0))
    assert np.all(steps <= allowed + 1e-12)
    return float((steps / allowed).max())


def test_gain_commands_are_validated_applied_bumplessly_and_the_queue_is_bounded(tmp_path):
    from robots import get_robot

    h = WorkerHandle({"scenario": "ch7-teleop-offset", "duration": 30, "miss_run_limit": 500})
    with pytest.raises(GainError, match="Kp"):
        h.send({"type": "gains", "values": {"Kp": float("nan")}})
    with pytest.raises(CommandError, match="allowed"):
        h.send({"type": "explode"})
    h.close()
    change = {"type": "gains", "values": {"Kp": 200.0, "Kv": 30.0}}
    full = []

    def flood_then_stop(handle, t):
        if t < 1.3:
            return False
        for _ in range(2000):  # a flood: the queue is bounded, the excess is refused, nothing blocks
            try:
                handle.send({"type": "resume"})  # changes nothing: the queue's load only
            except CommandQueueFull:
                full.append(1)
        return True

    spec = {"scenario": "ch7-teleop-offset", "duration": 30, "out": str(tmp_path)}
    data, cols, _, h = _run(spec, commands=[(0.5, change)], until=flood_then_stop)
    h.close()
    assert full  # refused, not blocked
    t_sent = h.applied_at[0] * 1e-3  # the gains are in effect from this tick
    omni = get_robot("omni").limits.tau_max
    worst = _rate_limit_steps_ok(data, cols, np.concatenate([omni, omni]), 1e-3)
    assert worst > 0.99  # the gain change asked for more: the limit shaped it (bumpless)
    tc = _col(data, cols, "tau_cmd")
    k = _col(data, cols, "tick")[:, 0]
    assert (np.abs(np.diff(tc, axis=0)) / np.diff(k)[:, None]).max() > 2 * 0.05 * omni.min()  # a real step was asked
    xE = _col(data, cols, "xE_norm")[:, 0]
    t = _col(data, cols, "t")[:, 0]

    def rate(a, b):  # decay rate of |x_E| [1/s] over [a, b]
        sel = (t > a) & (t < b)
        return -np.polyfit(t[sel], np.log(xE[sel]), 1)[0]

    # (7.14): x_E decays at about K_p/K_v: 2 /s before, 6.7 /s after (2.04 and 6.80 seen in
    # lockstep over [0.1, 0.48] and [0.2, 0.6] s after the change)
    assert rate(0.1, t_sent - 0.02) == pytest.approx(2.04, rel=0.05)
    assert rate(t_sent + 0.2, t_sent + 0.6) == pytest.approx(6.80, rel=0.05)


def test_take_commands_at_most_four_per_tick_within_the_budget():
    """The worker's command intake between two ticks (server.realtime.worker.take_commands), on a real
    experiment with a clock the test controls."""
    import queue as _queue

    from server.realtime import worker
    from server.realtime.experiment import ExperimentSpec, build

    exp = build(ExperimentSpec(scenario="ch7-teleop-offset"))
    cmds, evs = _queue.Queue(), _queue.Queue()
    for seq, kp in enumerate(range(10, 20), start=1):
        cmds.put((seq, msg.SetGains(values={"Kp": float(kp)})))

    def take(clock_ns, next_tick=7):
        return worker.take_commands(exp, cmds, evs, 0.0, next_tick, clock_ns=clock_ns)

    assert take(lambda: 0) == worker.MAX_COMMANDS_PER_TICK == 4
    assert np.all(exp.law.gains["Kp"] == 13.0) and cmds.qsize() == 6  # all four applied, in order
    applied = evs.get_nowait()  # one event: all four in effect from tick 7
    assert (applied.tick, applied.seqs, applied.commands) == (7, (1, 2, 3, 4), ("gains",) * 4)
    ticks = iter(range(10**6, 10**7, 60_000))  # 60 us pass per look at the clock, from 1 ms on
    assert take(lambda: next(ticks)) == 3  # the first, then at 60 and 120 us < 150 us from the intake's start
    assert worker.COMMAND_BUDGET_NS == 150_000 and np.all(exp.law.gains["Kp"] == 16.0)
    slow = iter(range(0, 10**8, 200_000))  # each look 200 us later: a slow intake (a loaded host)
    assert take(lambda: next(slow)) == 1  # still one per tick, however late the tick ran
    assert np.all(exp.law.gains["Kp"] == 17.0)
    cmds.put((11, msg.WallUpdate(name="nowhere", fields=msg.WallFields(stiffness=1.0))))
    assert take(lambda: 0) == 3  # 2 gains and the bad one
    events = [evs.get_nowait() for _ in range(evs.qsize())]
    assert [e.seqs for e in events if isinstance(e, msg.Applied)] == [(5, 6, 7), (8,), (9, 10)]
    rejected = [e for e in events if isinstance(e, msg.Rejected)]
    assert len(rejected) == 1 and rejected[0].seq == 11 and "nowhere" in rejected[0].message
    assert np.all(exp.law.gains["Kp"] == 19.0) and cmds.empty()


def _newest_tick(h):
    """The tick of the newest record in a worker's ring (None before the first)."""
    row = h.reader(None).latest()
    return None if row is None else int(row[h.layout.index("tick")])


class _Events:
    """A worker's events as they come; ``wait(match)`` returns the next one ``match`` accepts."""

    def __init__(self, h):
        self.h, self.seen, self.pos = h, [], 0

    def wait(self, match, timeout=10.0):
        deadline = time.monotonic() + timeout
        while True:
            while self.pos < len(self.seen):
                ev = self.seen[self.pos]
                self.pos += 1
                if match(ev):
                    return ev
            if time.monotonic() > deadline:
                raise AssertionError(f"no such event within {timeout} s; events: {self.seen}")
            self.seen += self.h.events()
            time.sleep(0.002)


def test_commands_and_stop_reach_a_loop_whose_ticks_outlast_the_command_budget():
    """Every tick 300 us longer than the law (faulty_laws:slow_tick), so the loop's tick alone
    outlasts the command budget (150 us), as the Omni's Python tick does on a slow CPU (it did
    not let a single command through there): commands are still applied within a few ticks of
    being queued, and a stop ends the run within 10 ms."""
    from server.realtime import worker
    spec = {"scenario": "ch7-teleop-offset", "duration": 60, "miss_run_limit": 100000}
    h = WorkerHandle(spec, WorkerConfig(law_wrapper="faulty_laws:slow_tick"))
    try:
        h.start()
        events = _Events(h)
        deadline = time.monotonic() + 30
        while (_newest_tick(h) or 0) < 200 and time.monotonic() < deadline:
            time.sleep(0.01)
        rows = h.reader(0).read().rows
        compute = rows[50:, h.layout.index("compute_us")]
        assert np.median(compute) > worker.COMMAND_BUDGET_NS * 1e-3, np.median(compute)  # each tick outlasts the budget
        seq = h.send({"type": "gains", "values": {"Kp": 9.0}})  # the queue's feeder thread starts with the first
        events.wait(lambda e: isinstance(e, msg.Applied) and seq in e.seqs)
        for i in range(10):
            seq = h.send({"type": "gains", "values": {"Kp": 10.0 + i}})
            k_sent = _newest_tick(h)
            ev = events.wait(lambda e, seq=seq: isinstance(e, msg.Applied) and seq in e.seqs)
            # in effect soon after being queued (before the fix: never): a tick, and the queue's own
            # delivery, the parent's feeder thread and a pipe. That delivery is the parent's: 37-38
            # ticks were seen in a full suite run on this 2-core VM (the test process busy), a few
            # when idle; 100 ticks bounds it on a loaded host
            assert ev.tick - k_sent <= 100, (ev.tick, k_sent)
        t_ask = time.monotonic_ns()
        h.send({"type": "stop"})
        fin = events.wait(lambda e: isinstance(e, msg.Finished))
        assert fin.reason == "stopped" and fin.stop_requested_ns >= t_ask
        assert 0 < fin.zeroed_ns - fin.stop_requested_ns < 10e6, (fin.zeroed_ns - fin.stop_requested_ns) / 1e6
    finally:
        h.close()


def test_a_stop_request_passes_a_full_command_queue():
    """The stop goes through the ring's header, not the queue: with the queue full (the
    loop takes at most a few commands a tick) the run still ends within 10 ms of the request."""
    spec = {"scenario": "ch7-teleop-offset", "duration": 60, "miss_run_limit": 100000}
    h = WorkerHandle(spec)
    try:
        h.start()
        deadline = time.monotonic() + 30
        while (_newest_tick(h) or 0) < 100 and time.monotonic() < deadline:
            time.sleep(0.01)
        import queue as _queue

        cmd = h.validate({"type": "gains", "values": {"Kp": 10.0}})
        with pytest.raises(_queue.Full):  # put straight on the queue: faster than the loop takes them
            for seq in range(1000, 1_000_000):
                h.cmd_q.put_nowait((seq, cmd))
        h.request_stop()
        fin = _Events(h).wait(lambda e: isinstance(e, msg.Finished))
        assert fin.reason == "stopped"
        assert 0 < fin.zeroed_ns - fin.stop_requested_ns < 10e6, (fin.zeroed_ns - fin.stop_requested_ns) / 1e6
    finally:
        h.close()


def test_pause_freezes_the_arm_and_law_time_and_resume_continues(tmp_path):
    """Pause: zero torque at once, the simulated arm and the law's time stand still while the
    loop keeps ticking; resume: the reference continues where it stopped and the torque comes
    back through the rate limit."""
    from controllers.trajectories import thesis_3_40
    from robots import get_robot

    spec = {"scenario": "ch3-emk-nullspace", "duration": 1.2, "out": str(tmp_path)}
    data, cols, _, h = _run(spec, commands=[(0.3, {"type": "pause"}), (0.6, {"type": "resume"})])
    fin = h.finished
    h.close()
    _ticks_ok(data, cols, 1e-3, 1200, fin.missed)  # the loop ticked through the pause
    paused = _col(data, cols, "paused")[:, 0] == 1.0
    idx = np.flatnonzero(paused)
    k = _col(data, cols, "tick")[:, 0]
    assert np.array_equal(idx, np.arange(idx[0], idx[-1] + 1))  # one block
    # ~0.3 s of ticks (counted in ticks, not rows: a loaded host misses some; 196 rows seen)
    assert (k[idx[-1]] - k[idx[0]]) * 1e-3 > 0.2 and len(idx) > 50
    q, tau, xd = _col(data, cols, "q"), _col(data, cols, "tau"), _col(data, cols, "xd")
    assert np.all(tau[paused] == 0.0)
    assert np.all(q[paused] == q[idx[0]]) and np.all(xd[paused] == xd[idx[0]])  # frozen, exactly
    before, after = idx[0] - 1, idx[-1] + 1
    gap = (k[after] - k[idx[-1]]) * 1e-3  # [s] of law time the resumed tick adds
    xd_rate = max(np.abs(thesis_3_40()(tt)[1]).max() for tt in np.linspace(0.0, 1.2, 200))
    assert np.abs(xd[after] - xd[before]).max() <= xd_rate * (gap + 1e-3)  # the reference continues
    qd = _col(data, cols, "qd")
    assert np.abs(q[after] - q[idx[0]]).max() <= 2 * np.abs(qd[idx[0]]).max() * gap + 1e-12  # so does the arm
    _rate_limit_steps_ok(data[idx[-1] :], cols, get_robot("planar_rrr").limits.tau_max, 1e-3)  # torque back from 0


def _wall_force_ok(data, cols, pair_slave, stiffness, damping, point, normal):
    """f_env of every record equals the half-space (8.25) at the recorded slave state for one of
    the given stiffnesses; returns, per record, which (-1: none, in free space)."""
    n1 = 3
    q2, qd2 = _col(data, cols, "q")[:, n1:], _col(data, cols, "qd")[:, n1:]
    f = _col(data, cols, "f_env")
    which = np.full(len(data), -1)
    for i in range(len(data)):
        x = pair_slave.fk(q2[i])
        p = max(-float((x - point) @ normal), 0.0)
        pdot = -float(pair_slave.jacobian(q2[i]) @ qd2[i] @ normal)
        if not np.any(f[i]):
            continue
        for j, K in enumerate(stiffness):
            want = max(K * p + damping * pdot, 0.0) * normal
            if np.allclose(f[i], want, rtol=1e-9, atol=1e-12):
                which[i] = j
                break
        else:
            raise AssertionError(f"record {i}: f_env {f[i]} is no wall force (p = {p:.3g} m)")
    return which


FLOOR_POINT, FLOOR_NORMAL = np.array([0.0, -0.060, 0.0]), np.array([0.0, 1.0, 0.0])  # across the ch7 slave's path


def _floor(stiffness):
    return {"type": "half_space", "point": FLOOR_POINT.tolist(), "normal": FLOOR_NORMAL.tolist(),
            "stiffness": stiffness, "damping": 1.0}


def test_walls_added_moved_and_removed_in_the_worker(tmp_path):
    """ch7-teleop-offset's slave moves along -y: a half-space across its path is met from free
    space (at ~0.61 s when no tick is missed), and the recorded f_env is (8.25) at the recorded
    slave state; moved away
    and removed, the force is gone; a box switched on around the end-effector gives no force."""
    from robots import get_robot

    script = [
        (0.2, {"type": "wall_add", "name": "floor", "wall": _floor(200.0)}),
        (0.8, {"type": "wall_update", "name": "floor", "fields": {"point": [0.0, -0.3, 0.0], "stiffness": 400.0}}),
        (1.0, {"type": "wall_remove", "name": "floor"}),
        (1.1, {"type": "wall_add", "name": "block", "wall": {"type": "box", "center": [-0.017, -0.062, -0.070],
                                                             "half": [0.05, 0.05, 0.05], "stiffness": 300.0}}),
    ]
    spec = {"scenario": "ch7-teleop-offset", "duration": 1.6, "out": str(tmp_path)}
    data, cols, events, h = _run(spec, commands=script)
    h.close()
    assert not [e for e in events if isinstance(e, msg.Rejected)]
    t = _col(data, cols, "t")[:, 0]
    at = [k * 1e-3 for k in h.applied_at]  # when each command was in effect [s]
    which = _wall_force_ok(data, cols, get_robot("omni"), (200.0,), 1.0, FLOOR_POINT, FLOOR_NORMAL)
    contact = np.flatnonzero(which == 0)
    y2 = _col(data, cols, "x")[:, 4]
    # met from free space after it appeared: between the wall's first tick and the first contact
    # the slave was recorded on the free side. (When it is met depends on the host: a stall early
    # in the run holds the large first coordination torque and the slave gets there sooner; ~0.61 s
    # on time, 0.30 s seen on a loaded CI host with 70 missed ticks before it.)
    assert len(contact) > 50
    free = (t >= at[0]) & (t < t[contact].min())
    assert free.sum() >= 5 and np.all(y2[free] >= FLOOR_POINT[1])
    assert t[contact].max() < at[1]  # nothing once it was moved away
    assert y2[t < at[1]].min() > FLOOR_POINT[1] - 0.01  # the wall stopped the slave
    assert np.all(_col(data, cols, "f_env")[t >= at[1]] == 0.0)  # moved, removed; the box never armed


def _lockstep_teleop(scenario, ticks, script):
    from server.realtime.experiment import ExperimentSpec, build

    exp = build(ExperimentSpec(scenario=scenario))
    rows = []
    for k in range(ticks):
        for cmd in script.get(k, []):
            exp.command(cmd, k * 1e-3)
        rows.append(exp.tick(k, k * 1e-3, 1e-3 if k else 0.0, (0.0, k * 1e-3, 0, 0)).copy())
    return np.array(rows), exp.names()


def test_wall_commands_at_exact_ticks_keep_or_reset_contact_as_they_should():
    """In-process, in lockstep: a stiffness change in contact applies at the next tick (the
    wall stays armed); adding or removing another wall leaves the contact as it is; moving the
    wall around the end-effector disarms it (no force until it is next outside)."""
    from robots import get_robot

    far_box = {"type": "box", "center": [0.3, 0.3, 0.3], "half": [0.01, 0.01, 0.01]}
    script = {
        200: [{"type": "wall_add", "name": "floor", "wall": _floor(200.0)}],
        640: [{"type": "wall_update", "name": "floor", "fields": {"stiffness": 400.0}}],
        650: [{"type": "wall_add", "name": "far", "wall": far_box}],
        660: [{"type": "wall_remove", "name": "far"}],
        670: [{"type": "wall_update", "name": "floor", "fields": {"point": [0.0, -0.0655, 0.0]}}],
    }
    rows, cols = _lockstep_teleop("ch7-teleop-offset", 700, script)
    omni = get_robot("omni")
    which = _wall_force_ok(rows[:670], cols, omni, (200.0, 400.0), 1.0, FLOOR_POINT, FLOOR_NORMAL)
    first = np.flatnonzero(which >= 0)[0]
    assert 600 < first < 640 and np.all(which[first:640] == 0)  # contact under K = 200 from ~0.61 s
    assert np.all(which[640:670] == 1)  # retuned in contact: K = 400 from the next tick, never dropped
    assert np.all(_col(rows, cols, "f_env")[670:] == 0.0)  # moved around the end-effector: disarmed


def test_bad_commands_are_refused_with_the_field_and_nothing_changes(tmp_path):
    """Refused before the queue (CommandError naming what is wrong), or in the worker (a
    Rejected event); the run goes on."""
    h = WorkerHandle({"scenario": "ch7-teleop-offset", "duration": 30})
    try:
        with pytest.raises(CommandError, match="stiffness"):
            h.send({"type": "wall_add", "name": "w", "wall": {"type": "half_space", "point": [0, 0, 0], "normal": [0, 1, 0],
                                                              "stiffness": -5.0}})
        with pytest.raises(CommandError, match="wall type = 'sphere'; allowed: box, half_space"):
            h.send({"type": "wall_add", "name": "w", "wall": {"type": "sphere"}})
        with pytest.raises(CommandError, match="name"):
            h.send({"type": "wall_remove"})
        with pytest.raises(CommandError, match=r"target\.1 = nan: .*finite"):
            h.send({"type": "operator_target", "target": [0.0, float("nan")]})
        with pytest.raises(CommandError, match="command type = 'explode'; allowed: gains, pause"):
            h.send({"type": "explode"})
        assert h.cmd_q.empty()
    finally:
        h.close()
    script = [(0.1, {"type": "wall_update", "name": "nowhere", "fields": {"stiffness": 1.0}}),
              (0.1, {"type": "operator_target", "target": [0.0, 0.1, 0.2]})]  # ch7 has no coupling to move
    data, cols, events, h = _run({"scenario": "ch7-teleop-offset", "duration": 0.5, "out": str(tmp_path)}, commands=script)
    fin = h.finished
    h.close()
    errors = [e.message for e in events if isinstance(e, msg.Rejected)]
    assert len(errors) == 2 and "nowhere" in errors[0] and "coupling" in errors[1]
    assert fin.reason == "duration" and fin.faults == {}
    assert np.all(_col(data, cols, "f_env") == 0.0)


# the last: plants other than the law's models (a heavier master with friction, a heavier slave
# with a longer first link): what is physical uses the devices' arms, the law and observer not
PLANT = {"plant.master.scale.k4": 1.2, "plant.master.friction": [0.002, 0.002], "plant.slave.scale.p1": 1.2,
         "plant.slave.scale.l1": 1.05, "plant.slave.friction": [0.01, 0.01, 0.01]}


@pytest.mark.parametrize("scenario, overrides", [("ch7-teleop-offset", {}), ("ch8-teleop-redundant", {}),
                                                 ("ch8-teleop-redundant-100hz", {}), ("ch8-teleop-redundant", PLANT)],
                         ids=["ch7-teleop-offset", "ch8-teleop-redundant", "ch8-teleop-redundant-100hz", "ch8-plant"])
def test_compiled_tick_equals_the_python_tick(scenario, overrides):
    """server/realtime/_fast_tick.py (compiled tick and law kernel) against TeleopExperiment's Python
    tick running the law's NumPy reference, in-process, over 2500 ticks with a gain change and
    a moved operator target in the middle."""
    from server.realtime.experiment import ExperimentSpec, build

    recs = []
    for fast in (True, False):
        exp = build(ExperimentSpec(scenario=scenario, overrides=overrides))
        exp.use_fast = fast
        assert exp._fast is not None and exp.setup.law is exp.law
        exp.law.compiled = fast  # the Python tick runs reference_compute
        rows = []
        for k in range(2500):
            if k == 1000:
                exp.command({"type": "gains", "values": {"Kv": 12.0, "Kp": 9.0}}, 1.0)
                assert exp.law.compiled is fast
            if k == 1500 and exp.setup.coupling is not None:
                exp.command({"type": "operator_target", "target": list(exp.pair.master.fk(exp.master.y[:2]) + 0.002)}, 1.5)
            rows.append(exp.tick(k, k * 1e-3, 1e-3 if k else 0.0, (0.0, 0.0, 0, 0)).copy())
        recs.append(np.array(rows))
    scale = np.abs(recs[1]).max(axis=0) + 1e-12
    # Mbar_offdiag is a ratio to M-bar's largest entry that the decomposition makes zero: what
    # is left is rounding (1e-16), compared on the ratio's own scale
    scale[exp.layout.slice("Mbar_offdiag")] = 1.0
    assert np.all(np.abs(recs[0] - recs[1]) <= 1e-9 * scale)


def _replayed(spec, ticks, T):
    """The experiment of ``spec`` ticked in this process at the deadlines ``ticks`` (the ones a
    worker ran, gaps and all), with the dt the loop gives each tick: the rows (len(ticks), width)."""
    from server.realtime.experiment import build

    exp = build(ExperimentSpec(**spec))
    rows, prev = [], -1
    for k in ticks.astype(int):
        dt = (k - prev) * T if prev >= 0 else 0.0
        rows.append(exp.tick(int(k), k * T, dt, (0.0, k * T, 0, 0)).copy())
        prev = k
    return np.array(rows)


def _as_replayed(data, cols, spec, T):
    """The worker's record equals its ticks replayed in this process (:func:`_replayed`), to
    roundoff accumulating at most linearly over the N ticks (tests/test_lockstep.py's 30 N eps)."""
    replay = _replayed(spec, _col(data, cols, "tick")[:, 0], T)
    bound = 30 * len(data) * np.finfo(float).eps
    for name in ("xE_norm", "q", "qd", "tau"):
        idx = [i for i, c in enumerate(cols) if c == name or c.startswith(name + ".")]
        d = np.abs(data[:, idx] - replay[:, idx]).max() / np.abs(replay[:, idx]).max()
        assert d <= bound, f"{name}: {d:.2e} relative to the replay of the worker's ticks (bound {bound:.1e})"


def test_simulated_device_at_4_khz(tmp_path):
    """At 4 kHz (a 25 us late limit) a loaded host makes the worker skip deadlines, and a long
    skip early in the run is a long zero-order hold of a large coordination torque: a 100 ms
    stall at the start (SIGSTOP) leaves x_E(0.5 s)/x_E(0) at 0.12 where (7.14) gives 0.37, as
    it should. So the worker is checked against its own ticks, replayed in this process (equal
    to rounding whatever it missed), and (7.14) against the same experiment run at every
    deadline."""
    spec = {"scenario": "ch7-teleop-offset", "duration": 0.5, "rate": 4000.0}
    T = 1 / 4000.0
    data, cols, _, h = _run({**spec, "out": str(tmp_path)})
    fin = h.finished
    h.close()
    _ticks_ok(data, cols, T, 2000, fin.missed)
    st = loop_stats(data, cols, 4000.0, fin.missed)
    assert st["ticks"] + st["missed_ticks"] == 2000
    _as_replayed(data, cols, spec, T)
    every = _replayed(spec, np.arange(2000.0), T)
    xE = every[:, cols.index("xE_norm")]
    assert xE[-1] / xE[0] == pytest.approx(np.exp(-2.0 * 1999 * T), rel=0.1)  # (7.14), as at 1 kHz
    from server.realtime.recorder import LiveStats

    live = LiveStats(cols, 4000.0)
    live.update(data)
    assert live.stats()["ticks"] == min(4000, len(data))
    assert "Hz" in live.line()


# -- the compiled loop (server/realtime/_fast_loop.py), in-process ---------------------------------


class _St:
    prev_k, missed_total, busy_prev, taken = -1, 0, 0.0, 0


def _loop(scenario, n_ticks, capacity, **spec):
    """An experiment, a ring, a clock and the compiled loop in this process, warmed up and
    with the clock just restarted: (experiment, ring, clock, loop, loop state). The Omni's
    force limit is on (off by default on a simulated Omni), so that the loops carry it."""
    from server.realtime import compiled_loop
    from server.realtime.experiment import ExperimentSpec, build

    exp = build(ExperimentSpec(scenario=scenario, force_limit=True, **spec))
    ring = telemetry.Ring.create(exp.width, capacity)
    clock = DeadlineClock(1000.0)
    loop = compiled_loop.CompiledLoop(clock, ring, n_ticks, os.getppid(), 10_000)
    st = _St()
    loop.warm_up(exp, st)
    clock.restart()
    return exp, ring, clock, loop, st


def _compiled(scenario, ticks):
    """Run the compiled loop in this process for ``ticks`` ticks, with a gain change in the
    middle; returns the experiment, the recorded rows and the loop."""
    from server.realtime import compiled_loop
    exp, ring, clock, loop, st = _loop(scenario, ticks // 2, 4096)
    assert loop.run(exp, st) == compiled_loop.R_END
    assert ring.count + st.missed_total == ticks // 2  # every deadline before the end run or counted
    count1, missed1, k1 = ring.count, st.missed_total, clock.k  # k1: the deadline woken for, not run
    exp.command({"type": "gains", "values": {"Kv": 12.0, "Kp": 9.0}}, 0.0)
    loop.li[compiled_loop.LI_NTICKS] = ticks
    assert loop.run(exp, st) == compiled_loop.R_END
    assert (ring.count - count1) + (st.missed_total - missed1) == ticks - 1 - k1
    rows = ring.data[: ring.count].copy()
    ring.close()
    return exp, rows, loop, st


def test_compiled_loop_equals_the_python_tick():
    """The compiled loop's records equal TeleopExperiment's Python tick at the same ticks, with
    a gain change in the middle: the force limit, law time, plant times and columns."""
    from server.realtime.experiment import ExperimentSpec, build

    exp, rows, _, _ = _compiled("ch7-teleop-offset", 600)
    assert exp.safe[0].force_limit is not None  # the Omni's force limit is in the comparison
    ref = build(ExperimentSpec(scenario="ch7-teleop-offset", force_limit=True))
    ref.use_fast = False
    prev = -1
    want = []
    L = exp.layout
    for k in rows[:, L.index("tick")].astype(int):
        if prev < 300 <= k:
            ref.command({"type": "gains", "values": {"Kv": 12.0, "Kp": 9.0}}, 0.0)
        dt = (k - prev) * 1e-3 if prev >= 0 else 0.0
        want.append(ref.tick(k, k * 1e-3, dt, (0.0, 0.0, 0, 0)).copy())
        prev = k
    want = np.array(want)
    timing = [L.index(name) for name in telemetry.TIMING_NAMES]  # the clock's own columns
    keep = [j for j in range(rows.shape[1]) if j not in timing]
    scale = np.abs(want[:, keep]).max(axis=0) + 1e-12
    assert np.all(np.abs(rows[:, keep] - want[:, keep]) <= 1e-9 * scale)
    assert exp.t_law == pytest.approx(ref.t_law, abs=1e-12)
    assert exp.safe[0].force_limit.allowed == pytest.approx(ref.safe[0].force_limit.allowed, abs=1e-12)
    assert np.all(rows[:, L.index("compute_us")] > 0)  # compute time measured in every record


def test_compiled_loop_returns_a_non_finite_law_output_unwritten_with_zero_torque():
    from server.realtime import compiled_loop
    exp, ring, _, loop, st = _loop("ch7-teleop-offset", 1000, 64)
    assert exp.fast_args()[3] == exp.law.kernel_params() and exp.law.kernel_params()[2] is exp.law._G  # shared
    exp.law._G[0] = np.nan  # the law's K_v, poisoned in place
    assert loop.run(exp, st) == compiled_loop.R_STATUS and st.status == 1
    assert ring.count == 0  # not published: the worker latches the fault first
    o = exp.offsets()["tau"]
    assert np.all(exp.rec[o : o + exp.pair.n] == 0.0)  # zero torque from the arms' safety stage
    assert np.all(exp.safe[0].prev == 0.0) and np.all(exp.safe[1].prev == 0.0)
    exp.fast_status(st.status)
    assert "law_nonfinite" in exp.faults and not exp.fast_ready(st.wake.k * 1e-3)
    ring.close()


def test_commands_bring_the_compiled_loop_back_to_python():
    from server.realtime import compiled_loop
    exp, ring, _, loop, st = _loop("ch7-teleop-offset", 1000, 64)
    ring.note_sent()
    assert loop.run(exp, st) == compiled_loop.R_COMMANDS
    # after one tick, written (deadlines the host made us miss before it are counted)
    assert ring.count == 1 and st.prev_k == int(ring.data[0, exp.layout.index("tick")]) == st.missed_total
    st.taken = 1
    exp.last_heartbeat, exp.spec = 0.0, exp.spec.model_copy(update={"heartbeat_timeout": 0.02})
    assert loop.run(exp, st) == compiled_loop.R_HANDOVER  # the heartbeat is lost: Python holds
    assert st.wake.k >= 21 and st.wake.k * 1e-3 > 0.02  # the first tick after 20 ms
    assert ring.count + st.missed_total == st.wake.k  # every earlier deadline run or counted
    ring.close()


def test_a_stalled_compiled_loop_is_a_safe_stop(tmp_path):
    """The compiled loop's own miss count: the worker is stopped (SIGSTOP) for 60 ms."""
    spec = {"scenario": "ch7-teleop-offset", "duration": 3.0, "miss_run_limit": 20, "stop_on_missed": True}
    h = WorkerHandle(spec)
    info = h.start()
    assert info.compiled_loop
    rec = Recorder(h.ring, info.columns, tmp_path).start()
    time.sleep(0.4)
    os.kill(h.proc.pid, signal.SIGSTOP)
    time.sleep(0.06)
    os.kill(h.proc.pid, signal.SIGCONT)
    h.wait(10)
    h.events()
    data = rec.finish(csv_name=None)
    fin = h.finished
    cols = info.columns
    h.close()
    assert fin.reason == "safe_stop" and "missed_ticks" in fin.faults
    assert _col(data, cols, "miss_run").max() > 20
    assert _col(data, cols, "t")[-1, 0] < 1.5


#: a joint-PD study on the Omni (no built-in scenario uses joint PD): a model, not a file
PD_SCENARIO = {"id": "pd-omni", "robot": "omni", "q0": [0.0, 0.5, 0.4], "duration": 5.0,
               "law": {"type": "joint-pd"}, "gains": {"Kp": 1.0, "Kd": 0.05},
               "trajectory": {"type": "sines", "constants": [0.0, 0.5, 0.4], "terms": [[0, 0.2, 2.0, 0.0, 0.0]]}}
#: a gain each arm law has, changed in the middle of the comparisons
NEW_GAIN = {"ch5-robust": {"alpha": 5.0}, "ch6-ofb": {"K": 2.0}, "pd-omni": {"Kp": 2.0}}


@pytest.mark.parametrize("scenario", ["ch3-emk-nullspace", "ch3-adaptive-nullspace", "ch4-extended-adaptive",
                                      "ch5-robust", "ch6-ofb", "pd-omni"])
def test_compiled_arm_tick_equals_the_python_tick_with_the_numpy_law(scenario):
    """server/_fast_tick.arm_tick (compiled tick and law kernel) against ArmExperiment's Python
    tick running the law's NumPy reference, in-process, over 2000 ticks with a gain change in
    the middle (the law's state too: adaptive laws).

    The Chapter 3 runs use K_r = 0.8: the thesis's K_r = 3 is beyond the zero-order-hold bound
    at 1 kHz (lambda_max(M^-1 K_r) T = 3.5 > 2), so the loop rides the torque rate limit, whose
    clipping turns differences of 1e-15 between two correct computations into 1e-4 within 300
    ticks. With K_r = 0.8 (0.9) they agree to 4e-14."""
    from server.realtime.experiment import ExperimentSpec, build

    sets = ["gains.Kr=0.8"] if scenario.startswith("ch3") else []
    sc = PD_SCENARIO if scenario == "pd-omni" else scenario
    recs = []
    for fast in (True, False):
        exp = build(ExperimentSpec(scenario=sc, overrides=sets))
        exp.use_fast = fast
        assert exp._fast is not None
        exp.law.compiled = fast  # the Python tick runs reference_compute
        rows = []
        for k in range(2000):
            if k == 1000:
                exp.command({"type": "gains", "values": NEW_GAIN.get(scenario, {"alpha": 5.0})}, 1.0)
            if k == 1500:  # the operator's target: a move from the reference as it is
                exp.command({"type": "operator_target", "target": list(exp.traj(exp.t_law)[0] + 0.002)}, 1.5)
            rows.append(exp.tick(k, k * 1e-3, 1e-3 if k else 0.0, (0.0, 0.0, 0, 0)).copy())
        recs.append(np.array(rows))
    scale = np.abs(recs[1]).max(axis=0) + 1e-12
    assert np.all(np.abs(recs[0] - recs[1]) <= 1e-9 * scale)


def test_an_operator_target_moves_a_single_arm_smoothly_and_holds_it():
    """ch3-emk (the planar RRR, its tip's (X, Y)) ticked in this process: an operator target 3 cm
    from the reference takes the reference there along a move whose x_d and first three
    derivatives are continuous where it starts (the jump of x_d at the command's tick is one
    tick's worth of its speed), that ends at rest on the target after 0.5 s, and the arm's tip
    settles on it. Bad targets are refused naming the value and what is allowed; the move
    they would have replaced goes on."""
    from controllers.trajectories import move_to
    from server.realtime.experiment import ExperimentSpec, build

    exp = build(ExperimentSpec(scenario="ch3-emk", overrides=["gains.Kr=0.8"]))
    L = exp.layout
    xs, xds = L.slice("x"), L.slice("xd")
    rows = []
    k_cmd, target = 1000, None
    for k in range(4000):
        if k == k_cmd:
            ref = exp.traj(exp.t_law)
            target = ref[0] + np.array([0.03, -0.02])
            exp.command({"type": "operator_target", "target": list(target)}, 1.0)
            moved = exp.traj
            for bad, match in (([0.1], r"target must be 2 finite numbers \(task coordinates \[m\]\), got \[0.1\]"),
                               ([0.1, float("inf")], "finite")):
                with pytest.raises(msg.CommandError, match=match):
                    exp.operator_target(np.array(bad))
            assert exp.traj is moved  # nothing changed
        rows.append(exp.tick(k, k * 1e-3, 1e-3 if k else 0.0, (0.0, 0.0, 0, 0)).copy())
    r = np.array(rows)
    t, x, xd = r[:, L.index("t")], r[:, xs], r[:, xds]
    t_cmd = t[k_cmd - 1]
    assert abs(exp.traj.R[3] - t_cmd) < 1e-12 and abs(exp.traj.R[4] - t_cmd - 0.5) < 1e-12  # the move's breaks
    # continuity: the step of x_d at the command's tick is one tick of the old speed
    v_old = (xd[k_cmd - 1] - xd[k_cmd - 2]) / 1e-3
    np.testing.assert_allclose(xd[k_cmd] - xd[k_cmd - 1], v_old * 1e-3, atol=1e-9)
    # the move's derivatives at its start are the old reference's (checked on the polynomial)
    old = build(ExperimentSpec(scenario="ch3-emk")).traj(t_cmd)
    mv = move_to(old, t_cmd, target, 0.5)
    np.testing.assert_allclose(mv(t_cmd + 1e-9), old, atol=1e-5 * (1 + np.abs(old).max()))
    np.testing.assert_allclose(mv(t_cmd + 0.5 - 1e-9)[1:], 0.0, atol=1e-6)
    after = t >= t_cmd + 0.5
    np.testing.assert_allclose(xd[after], np.broadcast_to(target, xd[after].shape), atol=1e-12)  # held
    err = np.linalg.norm(x - target, axis=1)
    print(f"tip to target [m]: {err[k_cmd]:.4f} at the command, {err[t >= t_cmd + 2.0].max():.2e} from 2 s after it")
    assert err[k_cmd] > 0.03 and err[t >= t_cmd + 2.0].max() < 1e-3
    # joint PD follows the joints: its target is n joint angles, within the joint limits
    pd = build(ExperimentSpec(scenario=PD_SCENARIO))
    with pytest.raises(msg.CommandError, match=r"target\.2 = 9\.0 rad is outside joint 2's limits \[-?\d"):
        pd.operator_target(np.array([0.0, 0.5, 9.0]))
    pd.operator_target(np.array([0.1, 0.5, 0.4]))
    np.testing.assert_allclose(pd.traj(10.0)[0], [0.1, 0.5, 0.4], atol=1e-12)


def _lockstep(scenario, ticks, rate=1000.0, sets=()):
    """The experiment ticked in this process on an exact clock (no sleeping, no misses)."""
    from server.realtime.experiment import ExperimentSpec, build

    exp = build(ExperimentSpec(scenario=scenario, rate=rate, overrides=list(sets)))
    T = 1.0 / rate
    return np.array([exp.tick(k, k * T, T if k else 0.0, (0.0, k * T, 0, 0)).copy() for k in range(ticks)]), exp.names()


@pytest.mark.parametrize("scenario", ["ch5-robust", "ch6-ofb", "pd-omni"])
def test_chapter_5_6_and_joint_pd_run_in_the_compiled_loop_as_in_lockstep(tmp_path, scenario):
    """Each further arm law family in the worker: the compiled loop is chosen, every tick is
    recorded, and the arm ends where the lockstep experiment does (within 3 % of its motion
    when the host made the loop miss ticks; record for record when it did not)."""
    sc = PD_SCENARIO if scenario == "pd-omni" else scenario
    data, cols, _, h = _run({"scenario": sc, "duration": 1.0, "out": str(tmp_path)})
    fin = h.finished
    assert h.info.compiled_loop
    h.close()
    assert fin.reason == "duration" and not fin.faults, fin
    _ticks_ok(data, cols, 1e-3, 1000, fin.missed)
    ref, ref_cols = _lockstep(sc, 1000)
    assert ref_cols == cols
    q, q_ref = _col(data, cols, "q"), _col(ref, cols, "q")
    span = np.abs(q_ref - q_ref[0]).max()
    assert span > 1e-3  # the arm moved
    assert np.abs(q[-1] - q_ref[-1]).max() <= 0.03 * span, (fin.missed, q[-1], q_ref[-1])
    if fin.missed == 0:
        keep = [j for j, c in enumerate(cols) if c not in ("wall", "late_us", "compute_us", "busy_us")]
        assert np.allclose(data[:, keep], ref[:, keep], rtol=1e-9, atol=1e-12)


def test_compiled_loop_runs_a_single_arm_as_the_lockstep_experiment(tmp_path):
    """ch3 in the worker: the compiled loop, every tick recorded, and the tracking error at the
    end that of the same experiment ticked in lockstep. With K_r = 0.8, which the zero-order
    hold at 1 kHz can hold (see test_compiled_arm_tick_equals_the_python_tick_with_the_numpy_law;
    with the thesis's K_r = 3 a single missed tick moved e(1 s) by 10 %)."""
    sets = ["gains.Kr=0.8"]
    data, cols, _, h = _run({"scenario": "ch3-emk-nullspace", "duration": 1.0, "overrides": sets, "out": str(tmp_path)})
    fin = h.finished
    assert h.info.compiled_loop
    h.close()
    assert fin.reason == "duration"
    _ticks_ok(data, cols, 1e-3, 1000, fin.missed)
    ref, ref_cols = _lockstep("ch3-emk-nullspace", 1000, sets=sets)
    assert ref_cols == cols

    def e(rows):
        return np.linalg.norm(_col(rows, cols, "x") - _col(rows, cols, "xd"), axis=1)

    assert e(data)[0] == pytest.approx(0.01784, abs=1e-5)
    assert e(data)[-1] == pytest.approx(e(ref)[-1], rel=0.03)  # 0.13-0.6 % apart seen with 2-80 missed ticks
    assert e(data)[-1] < 0.5 * e(data)[0]  # and it is tracking
    if fin.missed == 0:  # a run the host did not disturb is the lockstep run, record for record
        keep = [j for j, c in enumerate(cols) if c not in ("wall", "late_us", "compute_us", "busy_us")]
        assert np.allclose(data[:, keep], ref[:, keep], rtol=1e-9, atol=1e-12)


def test_a_flooded_worker_whose_events_nobody_reads_still_ends(tmp_path):
    """Every tick of a command flood gives an Applied event; the handle reads the worker's
    events in a thread of its own, so the worker never blocks on a full pipe (it could not exit
    before), and no event is lost."""
    # 2 s of flood: some 3000 commands here (0.6 s gave 956 in one clean-clone run, too close
    # to the 1000 that the assert below needs)
    h = WorkerHandle({"scenario": "ch7-teleop-offset", "duration": 2.0, "miss_run_limit": 500})
    h.start()
    sent, t_end = [], time.monotonic() + 30
    while h.alive and time.monotonic() < t_end:
        try:
            sent.append(h.send({"type": "resume"}))
        except CommandQueueFull:
            time.sleep(1e-4)
    assert h.wait(10), "the worker did not end"
    events = h.events()
    h.close()
    assert isinstance(events[-1], msg.Finished) and events[-1].reason == "duration"
    applied = [s for e in events if isinstance(e, msg.Applied) for s in e.seqs]
    assert len(sent) > 1000 and len(applied) > 500, (len(sent), len(applied))  # the pipe would have filled (64 KB) many times over
    assert applied == sorted(applied) and set(applied) <= set(sent)  # in order, none made up


@pytest.mark.skipif(not hasattr(os, "sched_getaffinity") or len(usable_cpus()) < 2, reason="needs two CPUs")
def test_a_second_worker_pins_the_same_cpu_and_the_parent_stays_off_it(tmp_path):
    """The parent moves itself off a worker's CPU; a second worker it starts later inherits the
    parent's narrowed CPU set, and used to pin itself to the parent's CPU (beside the server,
    with the first worker's CPU idle). Both workers take the last of the server's CPUs
    (server.realtime.cpus), and the parent is off it each time."""
    # a fresh process on all of the CPUs: this one's set was narrowed by the workers of the tests before
    code = (
        "import os, sys\n"
        "from server.realtime.handle import WorkerHandle\n"
        "got = []\n"
        "for _ in range(2):\n"
        "    h = WorkerHandle({'scenario': 'ch7-teleop-offset', 'duration': 0.05, 'miss_run_limit': 500})\n"
        "    info = h.start()\n"
        "    got.append((info.realtime.get('sched'), info.realtime.get('cpu'), sorted(os.sched_getaffinity(0))))\n"
        "    h.wait(20); h.close()\n"
        "print(got)\n"
    )
    cpus = usable_cpus()
    env = {k: v for k, v in os.environ.items() if k != "TELETUNE_CPUS"}  # the child notes its own
    p = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300, env=env,
                       cwd=str(tmp_path), preexec_fn=lambda: os.sched_setaffinity(0, cpus))
    assert p.returncode == 0, p.stderr[-3000:]
    got = eval(p.stdout.strip().splitlines()[-1])
    if got[0][0] == "other":
        pytest.skip("the OS refused SCHED_FIFO here (no privilege)")
    (_, c1, parent1), (_, c2, parent2) = got
    assert c1 == c2 == cpus[-1], got
    assert c1 not in parent1 and c2 not in parent2, got


def test_a_warm_up_longer_than_the_start_timeout_is_waited_for_and_reported():
    """A worker's warm-up loads its compiled code, or compiles it the first time (minutes on a
    fresh machine, so a 180 s start timeout failed first runs on a loaded host). It says so
    (Warming) once its experiment is built and its devices open; the parent then waits for the
    warm-up beyond its start timeout. Stand-in for a cold compile: a law whose three warm-up
    ticks take 3 s each (tests/faulty_laws.py), against a 6 s start timeout."""
    from faulty_laws import WARM_UP_S

    h = WorkerHandle({"scenario": "ch7-teleop-offset", "duration": 0.2, "miss_run_limit": 500},
                     WorkerConfig(law_wrapper="faulty_laws:slow_warm_up"))
    try:
        t0 = time.monotonic()
        info = h.start(timeout=6.0)
        waited = time.monotonic() - t0
        assert info.kind == "teleop" and h.warming_since is not None
        assert waited > 3 * WARM_UP_S > 6.0 and h.warming_since - t0 < 6.0, (waited, h.warming_since - t0)
        assert h.wait(20) and h.finished is not None and h.finished.reason == "duration"
    finally:
        h.close()
    # and a worker that never says it is warming is still held to the start timeout
    h = WorkerHandle({"scenario": "ch7-teleop-offset", "duration": 0.2})
    try:
        with pytest.raises(WorkerError, match=r"did not start within 0\.05 s"):
            h.start(timeout=0.05)
    finally:
        h.close()


def test_a_warm_up_ends_after_the_scenario_under_way_when_a_start_arrives(monkeypatch):
    """A warm worker loads (on a cold cache: compiles, minutes each) its scenarios one by one,
    the dashboard's default study first; a start that arrives meanwhile (``stop()`` true) ends
    the warm-up after the scenario under way instead of after all of them."""
    import server.realtime.experiment
    from server.realtime import worker
    built = []

    class Dummy:
        fast_capable = False

        def tick(self, *a):
            pass

        def close(self):
            pass

    def fake_build(spec, config=None):
        built.append(spec.scenario.id)
        return Dummy()

    monkeypatch.setattr(server.realtime.experiment, "build", fake_build)
    assert worker.WARM_SCENARIOS[0] == "ch8-teleop-redundant"
    worker._load_compiled_code(stop=lambda: len(built) >= 1)
    assert built == ["ch8-teleop-redundant"]
    built.clear()
    worker._load_compiled_code(stop=lambda: False)
    assert built == list(worker.WARM_SCENARIOS)
