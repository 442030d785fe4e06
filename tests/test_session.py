"""The named telemetry layout, the worker's typed messages, the heartbeat in the ring's header,
and sessions (server/realtime/session.py) with a real worker process."""

import json
import time

import numpy as np
import pydantic
import pytest

from server.realtime import messages as msg
from server.realtime import telemetry
from server.realtime.session import DeviceBusy, Session, SessionManager
from server.realtime.spec import ExperimentSpec


def test_layout_addresses_columns_by_name():
    L = telemetry.Layout([*telemetry.HEADER_COLUMNS, ("q", 3), ("z", 0), ("g", 1)])
    assert L.width == 11 + 3 + 0 + 1
    assert L.names()[:2] == ["t", "tick"] and L.names()[11:15] == ["q.0", "q.1", "q.2", "g"]
    assert L.slice("q") == slice(11, 14) and L.slice("z") == slice(14, 14) and L.index("g") == 14
    assert L.offsets("t", "q", "g").tolist() == [0, 11, 14] and L.offsets("q").dtype == np.int64
    rows = np.arange(2 * L.width, dtype=float).reshape(2, L.width)
    assert np.array_equal(L.block(rows, "q"), rows[:, 11:14])
    with pytest.raises(KeyError, match="no telemetry column 'x'; columns: t, tick"):
        L.slice("x")
    with pytest.raises(ValueError, match="width 3: use slice"):
        L.index("q")
    with pytest.raises(ValueError, match="appears twice"):
        telemetry.Layout([("q", 1), ("q", 2)])
    assert L == telemetry.Layout(L.columns) and "q" in L and "x" not in L


def test_commands_are_frozen_validated_models():
    c = msg.COMMAND.validate_python({"type": "gains", "values": {"Kr": [1, 2, 3], "ks": 2}})
    assert isinstance(c, msg.SetGains) and c.values == {"Kr": (1.0, 2.0, 3.0), "ks": 2.0}
    w = msg.COMMAND.validate_python({"type": "wall_add", "name": "floor",
                                     "wall": {"type": "half_space", "point": [0, 0], "normal": [0, 1]}})
    assert w.wall.type == "half_space"
    u = msg.COMMAND.validate_python({"type": "wall_update", "name": "floor", "fields": {"stiffness": 5}})
    assert u.fields.given() == {"stiffness": 5.0}
    for bad in ({"type": "gains", "values": {}}, {"type": "gains", "values": {"Kr": float("inf")}},
                {"type": "operator_target", "target": []}, {"type": "wall_remove", "name": "bad name!"},
                {"type": "pause", "extra": 1}, {"type": "heartbeat"}):
        with pytest.raises(pydantic.ValidationError):
            msg.COMMAND.validate_python(bad)
    with pytest.raises(pydantic.ValidationError, match="frozen"):
        c.values = {}  # type: ignore[misc]
    assert json.loads(c.model_dump_json()) == {"type": "gains", "values": {"Kr": [1.0, 2.0, 3.0], "ks": 2.0}}


def test_the_heartbeat_is_a_time_stamp_in_the_ring_header():
    ring = telemetry.Ring.create(width=3, capacity=16)
    try:
        t0 = time.monotonic_ns()
        assert ring.last_beat(t0) is None
        ring.beat()
        other = telemetry.Ring.attach(ring.name)  # what the worker sees
        beat = other.last_beat(t0)
        assert beat is not None and 0.0 <= beat < (time.monotonic_ns() - t0) * 1e-9 + 1e-9
        other.close()
    finally:
        ring.close()


def test_a_session_runs_an_experiment_and_reports_like_the_command_line(tmp_path):
    spec = ExperimentSpec(scenario="ch3-emk-nullspace", overrides={"gains.Kr": 0.8}, duration=0.6, miss_run_limit=500)
    s = Session(spec, tmp_path)
    seen = []
    s.on_rows.append(lambda rows: seen.append(len(rows)))
    info = s.start()
    assert isinstance(info, msg.Started) and info.compiled_loop and info.columns == s.layout.names()
    seq = s.send({"type": "gains", "values": {"alpha": 3.0}})
    bad = s.send({"type": "wall_remove", "name": "nowhere"})  # an arm has no walls: the worker refuses it
    while s.running:
        s.pump()
        time.sleep(0.01)
    summary = s.finish()
    assert s.finish() is summary  # idempotent
    applied = {q: ev.tick for ev in s.events if isinstance(ev, msg.Applied) for q in ev.seqs}
    rejected = [ev for ev in s.events if isinstance(ev, msg.Rejected)]
    assert seq in applied and 0 < applied[seq] < 600
    assert [r.seq for r in rejected] == [bad] and "no environment" in rejected[0].message
    assert summary["stop_reason"] == "duration" and not s.failed
    for key in ("scenario", "realtime", "device", "rate_hz", "wall_time_s", "samples", "telemetry_lost", "tau_max",
                "sim_time_s", "e_final", "e_rms", "e_max", "ys_final", "loop", "os_realtime", "compiled_loop", "faults",
                "stop_reason", "files"):
        assert key in summary, key
    assert summary["loop"]["ticks"] + summary["loop"]["missed_ticks"] == 600 == summary["samples"] + summary["loop"]["missed_ticks"]
    assert sum(seen) == summary["samples"]
    assert json.loads((tmp_path / "summary.json").read_text()) == summary
    rows = np.fromfile(tmp_path / "telemetry.f64").reshape(-1, s.layout.width)
    e = np.linalg.norm(s.layout.block(rows, "diag.e")[-1])
    assert summary["e_final"] == pytest.approx(e, rel=1e-12)


def test_one_realtime_session_per_device(tmp_path):
    manager = SessionManager()
    spec = ExperimentSpec(scenario="ch7-teleop-offset", duration=30.0, miss_run_limit=500)
    first = manager.start(spec, tmp_path / "a")
    try:
        with pytest.raises(DeviceBusy, match="device 'sim' is in use by session 's1'"):
            manager.start(spec, tmp_path / "b")
        assert manager.get("s1") is first
        with pytest.raises(KeyError, match="no session 's9'; sessions: s1"):
            manager.get("s9")
        manager.stop_all()
        assert not first.running
        second = manager.start(spec.model_copy(update={"duration": 0.2}), tmp_path / "c")
        assert second.name == "s2"
        assert second.wait(30)  # runs its 0.2 s and ends
    finally:
        manager.close()
    assert first.summary["stop_reason"] == "stopped" and second.summary["stop_reason"] == "duration"


def test_a_warm_worker_runs_the_spec_it_is_given(tmp_path):
    """A worker spawned ahead (server.realtime.handle.WarmWorker) imports and loads the compiled code
    first, then runs whatever spec it gets, like a new one; it serves one run only."""
    from server.realtime.handle import WarmWorker, WorkerHandle

    warm = WarmWorker()
    try:
        assert warm.ready(timeout=120) and warm.warm_s > 0
        spec = ExperimentSpec(scenario="ch7-teleop-offset", duration=0.3, miss_run_limit=500)
        s = Session(spec, tmp_path / "warm", warm=warm)
        assert s.handle.proc is warm.proc  # no new process
        s.start()
        while s.running:
            s.pump()
            time.sleep(0.01)
        summary = s.finish()
        assert summary["stop_reason"] == "duration" and summary["compiled_loop"] is True
        assert summary["loop"]["ticks"] + summary["loop"]["missed_ticks"] == 300
        again = WorkerHandle(spec, warm=warm)  # used: the next handle spawns its own process
        assert again.warm is None and again.proc is not warm.proc
        again.close()
    finally:
        warm.close()


def test_the_session_manager_keeps_a_warm_worker_ready(tmp_path):
    manager = SessionManager(warm=True)
    try:
        first_warm = manager._warm
        assert first_warm is not None and first_warm.ready(timeout=120)
        s = manager.start(ExperimentSpec(scenario="ch3-emk-nullspace", duration=0.2, miss_run_limit=500), tmp_path)
        assert s.handle.warm is first_warm  # started on the one spawned ahead
        assert manager._warm is not None and manager._warm is not first_warm  # and the next one is coming
        assert s.wait(30)
    finally:
        manager.close()
    assert s.summary["stop_reason"] == "duration" and manager._warm is None


def test_a_stop_of_every_session_while_one_starts_stops_it_once_started(tmp_path):
    """The e-stop's stop_all during a start (a cold worker takes seconds to import) used to pass
    the starting session by (no process yet) and leave it running, or to kill its worker
    half-started (the start then failed). Now it stops as soon as it has started."""
    import threading

    manager = SessionManager()
    spec = ExperimentSpec(scenario="ch3-emk-nullspace", duration=30.0)
    got: list = []
    th = threading.Thread(target=lambda: got.append(manager.start(spec, tmp_path / "a", sid="x")))
    try:
        th.start()
        deadline = time.monotonic() + 30
        while "x" not in manager.sessions and time.monotonic() < deadline:
            time.sleep(0.005)
        assert manager.sessions["x"].info is None  # still starting (a cold worker imports for seconds)
        manager.stop_all()
        th.join(60)
        s = got[0]
        assert s.stopped_at_start
        assert s.wait(10) and not s.running
        summary = s.finish()
        assert summary["stop_reason"] == "stopped" and summary.get("sim_time_s", 0.0) < 2.0, summary
        assert s.info is not None  # it did start (not killed while starting)
        # a start after the stop runs normally
        later = manager.start(spec.model_copy(update={"duration": 0.2}), tmp_path / "b")
        assert not later.stopped_at_start and later.wait(30)
        assert later.finish()["stop_reason"] == "duration"
    finally:
        manager.close()


def test_the_lab_records_an_estop_during_a_start_as_stopped_by_it(tmp_path):
    import threading

    from server.lab import ExperimentRequest, Lab

    lab = Lab(tmp_path / "data", warm=False)
    try:
        eid = lab.create(ExperimentRequest(scenario="ch3-emk-nullspace", mode="realtime", duration_s=30.0))["id"]
        out: list = []
        th = threading.Thread(target=lambda: out.append(lab.start(eid)))
        th.start()
        deadline = time.monotonic() + 30
        while eid not in lab.sessions.sessions and time.monotonic() < deadline:
            time.sleep(0.005)
        assert lab.estop() == []  # not running yet: no experiment row to stop at once
        th.join(60)
        d = lab.describe(eid)
        assert d["status"] == "stopped" and d["reason"] == "stopped by the e-stop", d
        assert out[0]["status"] == "stopped"
    finally:
        lab.close()
