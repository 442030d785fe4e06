"""The REST write routes and the security rules, each by its effect: the stored state, the
worker's telemetry or the recording, not only a status code (real ``teletune serve``)."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
import uuid
from pathlib import Path

import numpy as np
import pytest

from tests import leftovers
from tests.test_api import Server, wait_rows, wait_status

HERE = Path(__file__).resolve().parent
#: ch8's operator held where it starts (a virtual coupling), for the operator target to move
HOLD = {"operator.waypoints": ["start"], "operator.times": [0.0]}


def recorded(c, eid, signals, t0=None):
    """{column: array} of the recording on disk (GET /data as JSON)."""
    params = {"format": "json", "signals": signals, **({} if t0 is None else {"t0": t0})}
    r = c.get(f"/api/experiments/{eid}/data", params=params)
    if r.status_code == 404 and "no recording yet" in r.text:  # the worker is starting: nothing recorded yet
        return {col: np.zeros(0) for col in signals.split(",")}
    assert r.status_code == 200, r.text
    d = r.json()
    a = np.array(d["rows"], dtype=float).reshape(-1, len(d["columns"]))
    return {col: a[:, i] for i, col in enumerate(d["columns"])}


def wait_until(cond, timeout=60.0, what="the condition"):
    deadline = time.monotonic() + timeout
    while True:
        v = cond()
        if v:
            return v
        assert time.monotonic() < deadline, f"{what} did not happen within {timeout} s"
        time.sleep(0.05)


def wait_tick(c, eid, tick):
    """Until the recording reaches the loop's tick ``tick`` (the worker's own count)."""
    return wait_until(lambda: (lambda d: d if len(d["tick"]) and d["tick"][-1] >= tick else None)(recorded(c, eid, "tick")),
                      what=f"the recording at tick {tick}")


def wait_loop_time(c, eid, t_end):
    """Until the recording reaches the loop's time t_end [s] (the loop's own clock)."""
    return wait_until(lambda: (lambda d: d if len(d["t"]) and d["t"][-1] >= t_end else None)(recorded(c, eid, "t")),
                      what=f"the recording at t = {t_end:.2f} s")


@pytest.fixture(scope="module")
def server(tmp_path_factory):
    s = Server(tmp_path_factory.mktemp("routes") / "data", "--no-dashboard")
    yield s
    s.stop()


def test_put_walls_acts_in_the_telemetry(server):
    """ch8 with the operator held: a half-space PUT 3 cm below the slave (it starts outside, so
    the wall is armed), then the operator target pulls the master down: the slave comes down
    onto the wall and rests there pressed in by what the contact force and the stiffness
    imply (f = K d); GET /walls shows the wall; an empty PUT removes it and the slave goes on
    down with no contact force."""
    c = server.client
    eid = c.post("/api/experiments", json={"scenario": "ch8-teleop-redundant", "mode": "realtime", "duration_s": 600,
                                           "overrides": HOLD}).json()["id"]
    assert c.post(f"/api/experiments/{eid}/start").status_code == 200
    try:
        wait_rows(c, eid, 200)
        d = recorded(c, eid, "x,f_env")
        x0 = np.array([d[f"x.{i}"][-1] for i in range(4)])  # master (Y, Z), slave (X, Y) [m]
        top = x0[3] - 0.03
        K = 100.0
        wall = {"type": "half_space", "point": [x0[2], top], "normal": [0.0, 1.0], "stiffness": K, "damping": 2.0}
        r = c.put(f"/api/experiments/{eid}/walls", json={"walls": {"floor": wall}})
        assert r.status_code == 200 and r.json()["walls"]["floor"]["stiffness"] == K, r.text
        assert c.get(f"/api/experiments/{eid}/walls").json()["walls"]["floor"]["point"] == wall["point"]
        assert c.post(f"/api/experiments/{eid}/operator", json={"target": [x0[0], x0[1] - 0.12]}).status_code == 200
        t_cmd = recorded(c, eid, "t")["t"][-1]
        wait_loop_time(c, eid, t_cmd + 6.0)
        d = recorded(c, eid, "x,f_env", t0=t_cmd + 5.8)
        y, f = d["x.3"][-1], d["f_env.1"][-1]
        pen = top - y
        print(f"wall top {top:.4f} m, slave y {y:.4f} m, penetration {pen * 1e3:.2f} mm, f_env {f:.4f} N")
        assert f > 0.02 and 0.0 < pen < 0.01  # on the wall, pushed back out
        np.testing.assert_allclose(pen, f / K, atol=1e-3)  # f = K d at rest (damping: no speed)
        r = c.put(f"/api/experiments/{eid}/walls", json={"walls": {}}).json()
        assert r["walls"] == {} and isinstance(r["applied_tick"], int), r
        # from the tick the worker applied the removal on (the recording file lags the loop, so
        # its last row is no time reference under load)
        tick_off = r["applied_tick"]
        wait_tick(c, eid, tick_off + 2000)  # two seconds recorded after the removal
        d = recorded(c, eid, "tick,x,f_env")
        after = d["tick"] >= tick_off
        assert d["tick"][-1] >= tick_off + 2000 and (~after).sum() > 0
        before = d["f_env.1"][~after][-1]
        print(f"f_env.1 on the tick before the removal {before:.4f} N")
        assert before > 0.02  # still pressed until then: the tick is the removal's
        assert np.all(d["f_env.0"][after] == 0.0) and np.all(d["f_env.1"][after] == 0.0)  # removed
        assert d["x.3"][-1] < y - 0.005  # and the slave went on down
    finally:
        c.post(f"/api/experiments/{eid}/stop")


def test_post_operator_moves_the_master_to_the_target(server):
    """ch8 with the operator a virtual coupling held at the start: POST /operator moves its set
    point 2 cm down; the master settles there (within the coupling's compliance) and the slave
    follows."""
    c = server.client
    eid = c.post("/api/experiments", json={"scenario": "ch8-teleop-redundant", "mode": "realtime", "duration_s": 600,
                                           "overrides": HOLD}).json()["id"]
    assert c.post(f"/api/experiments/{eid}/start").status_code == 200
    try:
        wait_rows(c, eid, 200)
        d = recorded(c, eid, "x")
        x0 = np.array([d[f"x.{i}"][-1] for i in range(4)])
        target = x0[:2] + np.array([0.0, -0.02])
        r = c.post(f"/api/experiments/{eid}/operator", json={"target": list(target)})
        assert r.status_code == 200 and r.json()["target"] == list(target), r.text
        t_cmd = recorded(c, eid, "t")["t"][-1]
        wait_loop_time(c, eid, t_cmd + 6.0)
        d = recorded(c, eid, "x,xE_norm", t0=t_cmd + 5.0)
        xm = np.c_[d["x.0"], d["x.1"]]
        assert np.linalg.norm(xm - target, axis=1).max() < 5e-3  # settled at the target (0.7 mm seen in the page test)
        assert np.linalg.norm(np.array([d["x.2"][-1], d["x.3"][-1]]) - x0[2:]) > 0.01  # the slave moved with it
        assert d["xE_norm"].max() < 0.01
        r = c.post(f"/api/experiments/{eid}/operator", json={"target": [0.0]})
        assert r.status_code == 422 and "target" in r.text  # the task's size, named
    finally:
        c.post(f"/api/experiments/{eid}/stop")


def test_delete_of_a_running_experiment_is_refused_and_nothing_changes(server):
    c = server.client
    eid = c.post("/api/experiments", json={"scenario": "ch3-emk", "mode": "realtime", "duration_s": 600}).json()["id"]
    assert c.post(f"/api/experiments/{eid}/start").status_code == 200
    wait_rows(c, eid, 100)
    r = c.delete(f"/api/experiments/{eid}")
    assert r.status_code == 409 and "stop it before deleting it" in r.json()["detail"]["message"]
    assert c.get(f"/api/experiments/{eid}").json()["status"] == "running"
    n = len(wait_rows(c, eid, 200))
    assert len(wait_rows(c, eid, n + 100)) > n  # the recording goes on
    assert c.post(f"/api/experiments/{eid}/stop").json()["status"] == "stopped"
    folder = server.data_dir / "experiments" / eid
    assert (folder / "recording.mcap").exists()
    assert c.delete(f"/api/experiments/{eid}").status_code == 204
    assert c.get(f"/api/experiments/{eid}").status_code == 404 and not folder.exists()


def test_a_cancelled_batch_keeps_its_rows_and_stops_its_runs(tmp_path):
    mark = uuid.uuid4().hex
    s = Server(tmp_path / "data", "--no-dashboard", env=dict(os.environ, **{leftovers.MARKER: mark}))
    try:
        c = s.client
        r = c.post("/api/batches", json={"scenario": "ch3-emk", "metrics": ["e_final"],
                                         "sweep": {"type": "grid", "params": {"gains.Kr": [0.5 + 0.01 * i for i in range(300)]}}})
        assert r.status_code == 201, r.text
        bid = r.json()["id"]
        wait_until(lambda: c.get(f"/api/batches/{bid}").json()["done"] >= 2, what="two runs done")
        d = c.post(f"/api/batches/{bid}/cancel").json()
        assert d["status"] == "cancelled"
        d = c.get(f"/api/batches/{bid}").json()
        done = d["done"]
        assert d["status"] == "cancelled" and 2 <= done < 300 and d["total"] == 300
        assert [x["index"] for x in d["results"]] == sorted(x["index"] for x in d["results"])
        assert len(d["results"]) == done and all(x["status"] == "finished" for x in d["results"])
        # the runs under way ended: none of the pool's processes is left (the server and its
        # resource tracker remain), and no row comes later
        server_pid = s.proc.pid

        def pool_gone():
            return [p for p, cmd in leftovers.left_running(mark, leftovers.ancestors())
                    if p != server_pid and "resource_tracker" not in cmd] == []

        wait_until(pool_gone, timeout=30, what="the pool's processes to end")
        assert c.get(f"/api/batches/{bid}").json()["done"] == done
        assert c.post(f"/api/batches/{bid}/cancel").status_code == 409  # only a running batch cancels
    finally:
        s.stop()


def test_a_bug_in_the_worker_is_a_500_with_its_traceback_and_bad_input_stays_a_422(tmp_path):
    """A law whose gain change fails in the worker with a plain ValueError (a bug, not bad
    input): PATCH gains answers 500 naming a fault of the server, the server logs the
    traceback, the loop goes on with the old gains; a gain out of range is still a 422."""
    env = dict(os.environ, PYTHONPATH=str(HERE) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    s = Server(tmp_path / "data", "--no-dashboard", "--law-wrapper", "faulty_laws:buggy_gains", env=env)
    try:
        c = s.client
        eid = c.post("/api/experiments", json={"scenario": "ch3-emk", "mode": "realtime", "duration_s": 600,
                                               "overrides": {"gains.Kr": 0.5}}).json()["id"]
        assert c.post(f"/api/experiments/{eid}/start").status_code == 200
        wait_loop_time(c, eid, 0.1)
        bad = c.patch(f"/api/experiments/{eid}/gains", json={"Kr": -1})
        assert bad.status_code == 422 and "'Kr'" in bad.json()["detail"]["message"], bad.text
        r = c.patch(f"/api/experiments/{eid}/gains", json={"Kr": 0.6})
        assert r.status_code == 500, r.text
        assert "fault of the server" in r.json()["detail"]["message"] and "ValueError" in r.json()["detail"]["message"]
        log = s.output()
        assert "Traceback" in log and "a bug in with_gains" in log, log[-3000:]
        d = c.get(f"/api/experiments/{eid}").json()
        assert d["status"] == "running" and d["gains"]["Kr"] == [0.5, 0.5, 0.5], d  # nothing changed
        t0 = recorded(c, eid, "t")["t"][-1]
        wait_loop_time(c, eid, t0 + 0.2)  # the loop goes on
    finally:
        c.post("/api/estop")
        s.stop()


def test_reset_fault_over_rest_clears_the_fault(tmp_path):
    """A server whose realtime laws are wrapped to return NaN for 0.3 s <= t < 0.5 s (the
    server decides a wrapper, never a client): the fault latches (zero torque), POST
    reset_fault clears it, and the recorded fault bit is 0 from the tick the reset applied on."""
    env = dict(os.environ, PYTHONPATH=str(HERE) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    s = Server(tmp_path / "data", "--no-dashboard", "--law-wrapper", "faulty_laws:nan_between", env=env)
    try:
        c = s.client
        eid = c.post("/api/experiments", json={"scenario": "ch7-teleop-offset", "mode": "realtime",
                                               "duration_s": 600}).json()["id"]
        assert c.post(f"/api/experiments/{eid}/start").status_code == 200
        wait_loop_time(c, eid, 0.6)  # past the bad half second
        d = c.get(f"/api/experiments/{eid}").json()
        assert [f["fault"] for f in d["faults"]] == ["law_nonfinite"], d["faults"]
        rec = recorded(c, eid, "t,fault,tau")
        assert rec["fault"][-1] == 1 and all(rec[k][-1] == 0.0 for k in rec if k.startswith("tau"))  # zero torque
        r = c.post(f"/api/experiments/{eid}/reset_fault")
        assert r.status_code == 200, r.text
        tick = r.json()["applied_tick"]  # the recording file lags the loop: the worker's tick is the reference
        wait_tick(c, eid, tick + 200)  # 0.2 s recorded after the reset
        rec = recorded(c, eid, "tick,fault")
        after = rec["tick"] >= tick
        assert (~after).sum() and rec["fault"][~after][-1] == 1  # latched until the reset's tick
        assert np.all(rec["fault"][after] == 0)  # cleared from it on, and it stays
        assert c.get(f"/api/experiments/{eid}").json()["status"] == "running"
        c.post(f"/api/experiments/{eid}/stop")
    finally:
        s.stop()


# -- off loopback ----------------------------------------------------------------------------
def test_off_loopback_a_token_guards_every_route_the_websocket_cors_and_bodies(tmp_path):
    """``teletune serve --host 10.254.0.1`` (an address of a private network namespace's own
    loopback device, so nothing leaves the machine: ``unshare -rn``, run by
    tests/offloopback_check.py inside it) generates and prints a token; the check asserts what
    docs/rest.md's security rules say, and prints one line per rule."""
    import shutil

    if shutil.which("unshare") is None:
        pytest.fail("unshare (util-linux) is needed for the off-loopback test")
    script = HERE / "offloopback_check.py"
    cmd = ["unshare", "-rn", "sh", "-c",
           f"ip link set lo up && ip addr add 10.254.0.1/32 dev lo && exec {sys.executable} {script} {tmp_path}"]
    p = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
    print(p.stdout[-3000:])
    assert p.returncode == 0, p.stdout[-4000:] + p.stderr[-4000:]
    rules = json.loads(p.stdout.strip().splitlines()[-1])
    assert rules == {"token printed": True, "health without token": 200, "routes without token": "all 401",
                     "routes with token": "none 401", "websocket header token": True, "websocket query token": True,
                     "websocket no token": "refused", "websocket bad host": "refused", "cors allowed origin": True,
                     "cors other origin": False, "chunked 2 MB body": 413}, rules


# -- PostgreSQL through the server -------------------------------------------------------------
def test_the_server_on_postgresql_runs_exports_and_recovers_after_a_kill(tmp_path, postgres_url):
    data = tmp_path / "data"
    s = Server(data, "--no-dashboard", "--db", postgres_url)
    try:
        c = s.client
        assert c.get("/api/health").json()["store"] == "postgresql"
        eid = c.post("/api/experiments", json={"scenario": "ch3-emk", "mode": "simulate", "duration_s": 0.5}).json()["id"]
        assert c.post(f"/api/experiments/{eid}/start").status_code == 200
        d = wait_status(c, eid)
        assert d["status"] == "finished" and d["metrics"]["sim_time_s"] == pytest.approx(0.5, abs=1e-9), d
        csv = c.get(f"/api/experiments/{eid}/data", params={"format": "csv"}).text.splitlines()
        assert csv[0].startswith("t,") and len(csv) - 1 == 501  # 0.5 s at dt = 1 ms, both ends
        rt = c.post("/api/experiments", json={"scenario": "ch3-emk", "mode": "realtime", "duration_s": 600}).json()["id"]
        assert c.post(f"/api/experiments/{rt}/start").status_code == 200
        wait_rows(c, rt, 300)
        os.kill(s.proc.pid, signal.SIGKILL)
        s.proc.wait(10)
        s.client.close()
        s.log.close()
    finally:
        if s.proc.poll() is None:
            s.stop()
    s2 = Server(data, "--no-dashboard", "--db", postgres_url)
    try:
        c = s2.client
        d = c.get(f"/api/experiments/{rt}").json()
        assert d["status"] == "failed" and d["reason"] == "server stopped while running", d
        assert "marked 1 experiment(s)" in s2.output()
        assert c.get(f"/api/experiments/{eid}").json()["status"] == "finished"  # the finished one is as it was
        assert len(recorded(c, rt, "t")["t"]) >= 300  # its recording up to the kill reads
    finally:
        s2.stop()


# -- serve --precompile ---------------------------------------------------------------------
def test_serve_precompile_compiles_in_the_background_and_health_shows_its_progress(tmp_path):
    """``teletune serve --precompile`` (what ``make run`` starts): the API answers at once, a
    background ``teletune precompile`` at nice 10 goes through every unit, /api/health's
    ``kernels`` shows its progress and its end; a server without the flag says null."""
    s = Server(tmp_path / "data", "--no-dashboard", "--precompile")
    try:
        c = s.client
        k = c.get("/api/health").json()["kernels"]
        assert k is not None and k["error"] is None, k
        seen = []

        def finished():
            k = c.get("/api/health").json()["kernels"]
            seen.append(k["done"])
            return k if k["finished"] and not k["running"] else None  # its last write, then its exit

        k = wait_until(finished, timeout=600, what="the background precompile's end")
        assert k["error"] is None and not k["running"] and k["total"] > 20 and k["done"] == k["total"], k
        assert k["last"] == "checked" and k["seconds"] > 0
        assert seen == sorted(seen)  # progress only goes forward
    finally:
        s.stop()
    s2 = Server(tmp_path / "data2", "--no-dashboard")
    try:
        assert s2.client.get("/api/health").json()["kernels"] is None
    finally:
        s2.stop()
