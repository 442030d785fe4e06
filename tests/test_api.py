"""The REST API on a real uvicorn server (``teletune serve`` in a process of its own, a free
loopback port, a real SQLite file in its data directory), through plain httpx."""

import json
import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import httpx
import numpy as np
import pytest

from tests.conftest import free_port
from tests.openapi_check import client as checked_client


class Server:
    def __init__(self, data_dir: Path, *extra: str, env: dict[str, str] | None = None, warm: bool = False):
        self.port = free_port()
        self.data_dir = data_dir
        self.url = f"http://127.0.0.1:{self.port}"
        self.viser_port = None if "--no-dashboard" in extra else free_port()
        dash = [] if self.viser_port is None else ["--viser-port", str(self.viser_port)]
        cmd = [sys.executable, "-m", "teletune.cli", "serve", "--port", str(self.port), "--data-dir", str(data_dir),
               *([] if warm else ["--no-warm"]), *dash, *extra]
        self.log = open(data_dir.parent / f"serve-{self.port}.log", "w")
        self.proc = subprocess.Popen(cmd, stdout=self.log, stderr=subprocess.STDOUT, start_new_session=True, env=env)
        deadline = time.monotonic() + 120
        while True:
            try:
                if httpx.get(self.url + "/api/health", timeout=2).status_code == 200:
                    break
            except httpx.HTTPError:
                pass
            if self.proc.poll() is not None or time.monotonic() > deadline:
                raise RuntimeError(f"teletune serve did not come up: {self.output()}")
            time.sleep(0.2)
        # every JSON answer the tests get is checked against the server's OpenAPI document
        self.client, self.conformance = checked_client(self.url, timeout=60)

    def output(self) -> str:
        if not self.log.closed:
            self.log.flush()
        return (self.data_dir.parent / f"serve-{self.port}.log").read_text()

    def stop(self) -> None:
        self.client.close()
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(60)
            except subprocess.TimeoutExpired:
                os.killpg(self.proc.pid, signal.SIGKILL)
                self.proc.wait(10)
        self.log.close()


@pytest.fixture(scope="module")
def server(tmp_path_factory):
    s = Server(tmp_path_factory.mktemp("serve") / "data")
    yield s
    s.stop()


def wait_status(c, eid, done=("finished", "stopped", "failed"), timeout=120.0):
    deadline = time.monotonic() + timeout
    while True:
        d = c.get(f"/api/experiments/{eid}").json()
        if d["status"] in done:
            return d
        assert time.monotonic() < deadline, f"experiment {eid} still {d['status']} after {timeout} s"
        time.sleep(0.1)


def wait_rows(c, eid, n, timeout=60.0):
    """Wait until experiment eid's recording holds at least n rows (the recorder has written
    them to disk: GET /data reads the file); returns their ticks."""
    deadline = time.monotonic() + timeout
    while True:
        r = c.get(f"/api/experiments/{eid}/data", params={"format": "json", "signals": "tick"})
        rows = r.json()["rows"] if r.status_code == 200 else []
        if len(rows) >= n:
            cols = r.json()["columns"]
            return [row[cols.index("tick")] for row in rows]
        assert time.monotonic() < deadline, f"experiment {eid} recorded {len(rows)} < {n} rows in {timeout} s"
        time.sleep(0.05)


def test_reference_routes(server):
    c = server.client
    h = c.get("/api/health").json()
    assert h["status"] == "ok" and h["store"] == "sqlite" and "sim" in h["devices"]
    assert (server.data_dir / "teletune.db").exists()
    names = {r["name"] for r in c.get("/api/robots").json()}
    assert {"omni", "planar_rrr", "urdf:PATH"} <= names
    laws = {law["name"]: law for law in c.get("/api/controllers", params={"robot": "planar_rrr"}).json()}
    ks = laws["ch3-null-space"]["gains"]["properties"]["ks"]
    assert ks["x-size"] == 1 and ks["anyOf"][0]["minimum"] == 0.0 and ks["x-equation"] == "(3.15)"
    assert laws["ch3-null-space"]["gains"]["properties"]["Kr"]["x-size"] == 3  # n of planar_rrr
    assert any(cond["equation"] == "(3.16)" for cond in laws["ch3-null-space"]["conditions"])
    assert {cond["equation"] for cond in laws["ch5-robust"]["conditions"]} >= {"(5.21)", "(5.22)", "(5.23)"}
    ids = {s["id"] for s in c.get("/api/scenarios").json()}
    assert "ch3-emk-nullspace" in ids and "ch7-teleop" in ids
    full = c.get("/api/scenarios/ch3-emk-nullspace").json()
    assert full["law"]["type"] == "ch3-null-space"
    assert c.get("/openapi.json").json()["paths"]["/api/experiments/{eid}/gains"]["patch"]


def test_user_scenarios_are_validated_and_stored(server):
    c = server.client
    body = c.get("/api/scenarios/ch3-emk").json()
    body["id"] = "my-ch3"
    body["duration"] = 0.5
    r = c.post("/api/scenarios", json=body)
    assert r.status_code == 201, r.text
    assert c.get("/api/scenarios/my-ch3").json()["duration"] == 0.5
    assert any(s["id"] == "my-ch3" and s["source"] == "stored" for s in c.get("/api/scenarios").json())
    bad = dict(body, id="bad", bogus=1)
    r = c.post("/api/scenarios", json=bad)
    assert r.status_code == 422 and "unknown key 'bogus'" in r.json()["detail"]["message"]
    r = c.post("/api/scenarios", json=dict(body, id="ch3-emk"))
    assert r.status_code == 409
    r = c.post("/api/scenarios", json=dict(body, id="evil", robot="urdf:/etc/passwd"))
    assert r.status_code == 422 and "only the built-in robots and files inside the data directory" in r.text
    assert c.get("/api/scenarios/evil").status_code == 404


def test_a_simulate_experiment_from_creation_to_its_downloads(server, tmp_path):
    import pyarrow.parquet as pq
    import scipy.io

    c = server.client
    r = c.post("/api/experiments", json={"scenario": "ch3-emk-nullspace", "duration_s": 1.5,
                                         "overrides": {"gains.ks": 3.0}})
    assert r.status_code == 201, r.text
    eid = r.json()["id"]
    assert r.json()["status"] == "created" and r.json()["gains"]["ks"] == 3.0
    assert c.post(f"/api/experiments/{eid}/start").json()["status"] == "running"
    assert c.post(f"/api/experiments/{eid}/start").status_code == 409  # only a created one starts
    d = wait_status(c, eid)
    assert d["status"] == "finished", d
    assert d["progress"] == 1.0 and d["recording_bytes"] > 0
    m = d["metrics"]
    assert m["sim_time_s"] == pytest.approx(1.5, abs=1e-9) and m["e_final"] < 1e-2

    csv = c.get(f"/api/experiments/{eid}/data", params={"format": "csv", "signals": "diag.e,tau"})
    assert csv.status_code == 200 and csv.headers["content-type"].startswith("text/csv")
    lines = csv.text.splitlines()
    head = lines[0].split(",")
    assert head[:3] == ["t", "diag.e.0", "diag.e.1"]
    rows = np.array([[float(v) for v in line.split(",")] for line in lines[1:]])
    e_cols = [i for i, h in enumerate(head) if h.startswith("diag.e.")]
    tau_cols = [i for i, h in enumerate(head) if h.startswith("tau.")]
    en = np.linalg.norm(rows[:, e_cols], axis=1)
    assert en[-1] == pytest.approx(m["e_final"], rel=1e-12)
    assert en.max() == pytest.approx(m["e_max"], rel=1e-12)
    assert np.abs(rows[:, tau_cols]).max() == pytest.approx(m["tau_max"], rel=1e-12)

    mat = tmp_path / "x.mat"
    mat.write_bytes(c.get(f"/api/experiments/{eid}/data", params={"format": "mat"}).content)
    mm = scipy.io.loadmat(mat)
    assert mm["t"][-1, 0] == pytest.approx(1.5) and np.array_equal(mm["diag_e_0"][:, 0], rows[:, e_cols[0]])
    import io

    table = pq.read_table(io.BytesIO(c.get(f"/api/experiments/{eid}/data", params={"format": "parquet"}).content))
    assert np.array_equal(table.column("diag.e.1").to_numpy(), rows[:, e_cols[1]])
    mcap = tmp_path / "x.mcap"
    mcap.write_bytes(c.get(f"/api/experiments/{eid}/data", params={"format": "mcap"}).content)
    from server.store import recording

    assert np.array_equal(recording.read_all(mcap)[:, recording.info(mcap).layout.slice("diag.e")], rows[:, e_cols])
    win = c.get(f"/api/experiments/{eid}/data", params={"format": "json", "signals": "q", "t0": 0.5, "t1": 0.502}).json()
    assert [r[0] for r in win["rows"]] == pytest.approx([0.5, 0.501, 0.502])

    page = c.get("/api/experiments", params={"status": "finished", "scenario": "ch3-emk-nullspace"}).json()
    assert eid in [i["id"] for i in page["items"]]
    assert c.delete(f"/api/experiments/{eid}").status_code == 204
    assert c.get(f"/api/experiments/{eid}").status_code == 404
    assert not (server.data_dir / "experiments" / eid).exists()


def test_a_simulate_teleoperation_runs_on_the_compiled_loop_and_records_every_field(server):
    """ch8-teleop-redundant for 2 s in simulate mode: the realtime worker's compiled loop run free
    (server/realtime/offline.py; its equality with the Python loop: tests/test_offline_teleop.py).
    The summary says so, and the recording holds the Python loop's fields (the observer's state,
    the measured torques, the law's null-space torque) with the metrics read from it."""
    c = server.client
    eid = c.post("/api/experiments", json={"scenario": "ch8-teleop-redundant", "duration_s": 2.0}).json()["id"]
    assert c.post(f"/api/experiments/{eid}/start").status_code == 200
    d = wait_status(c, eid)
    assert d["status"] == "finished", d
    m = d["metrics"]
    assert m["loop"] == "compiled" and m["engine"] == "teleop" and m["sim_time_s"] == pytest.approx(2.0, abs=1e-9)
    csv = c.get(f"/api/experiments/{eid}/data", params={"format": "csv"}).text.splitlines()
    head = csv[0].split(",")
    for col in ("z.0", "ref.0", "diag.tau_null.0", "diag.Mbar_offdiag", "diag.tau_f_hat.0", "diag.E_fix"):
        assert col in head, (col, head)
    rows = np.array([[float(v) for v in line.split(",")] for line in csv[1:]])
    assert len(rows) == 2001
    xe = rows[:, head.index("diag.xE_norm")]
    assert xe[-1] == pytest.approx(m["xE_final"], rel=1e-12) and xe.max() == pytest.approx(m["xE_max"], rel=1e-12)
    assert np.abs(rows[:, head.index("z.0")]).max() > 0  # the observer's state moved


def test_bad_input_is_refused_naming_field_value_and_range_and_changes_nothing(server):
    c = server.client
    before = c.get("/api/experiments").json()["total"]
    raw = {"content-type": "application/json"}
    cases = [
        ('{"scenario": "ch3-emk", "duration_s": NaN}', "duration_s = nan"),
        ('{"scenario": "ch3-emk", "duration_s": Infinity}', "duration_s = inf"),
        ('{"scenario": "ch3-emk", "duration_s": -1}', "duration_s = -1: allowed: greater than 0"),
        ('{"scenario": "ch3-emk", "rate_hz": 1e9}', "rate_hz = 1000000000.0: allowed: less than or equal to 20000"),
        ('{"scenario": "ch3-emk", "mode": "fast"}', "mode = 'fast'"),
        ('{"scenario": "ch3-emk", "bogus": 1}', "bogus: unknown field"),
        ('{"scenario": "ch3-emk", "overrides": {"gains.Kr": NaN}}', "gains.Kr = nan"),
        ('{"scenario": "ch3-emk", "overrides": {"gains.Kr": -5}}', "gain 'Kr' = -5.0 is not allowed; allowed: a number or a list of 3 numbers, each finite in [0, 1000] N m s/rad"),
    ]
    for body, message in cases:
        r = c.post("/api/experiments", content=body, headers=raw)
        assert r.status_code == 422, (body, r.text)
        assert message in r.json()["detail"]["message"], (body, r.json())
    r = c.post("/api/experiments", json={"scenario": "no-such"})
    assert r.status_code == 404 and "ch3-emk" in r.json()["detail"]["built_in"]
    assert c.get("/api/experiments/nothex").status_code == 404
    assert c.get("/api/experiments/0123456789ab").status_code == 404
    assert c.get("/api/experiments", params={"status": "lost"}).status_code == 400
    r = c.post("/api/experiments", json={"scenario": "ch3-emk", "mode": "realtime", "duration_s": 6 * 86400})
    assert r.status_code == 422 and "GiB" in r.json()["detail"]["message"] and r.json()["detail"]["estimate_bytes"] > 0
    big = json.dumps({"scenario": "ch3-emk", "overrides": {"notes": "x" * (1 << 20)}})
    assert c.post("/api/experiments", content=big, headers=raw).status_code == 413
    assert c.get("/api/experiments").json()["total"] == before  # a rejected request changes nothing


def test_a_realtime_experiment_on_a_urdf_arm_runs_at_a_rate_its_python_tick_can_hold(server):
    """A URDF arm without a compiled chain (the planar RRR's with robot_options.compiled = false:
    the law's NumPy reference on pinocchio, 0.5-1.5 ms an evaluation here even for the 3-joint
    arm): at 20 kHz a realtime experiment is a 422 at creation naming rate_hz, the tick's cost
    and the highest rate that fits (nothing stored).
    At a third of that rate (at most 50 Hz; the bound depends on the machine's load), with K_r
    scaled to the rate (lambda_max(M^-1 K_r) T = 0.7), it runs in the realtime worker, the
    simulated device stepping the plant through pinocchio, and tracks; the same scenario runs
    as a simulate experiment too."""
    c = server.client
    before = c.get("/api/experiments").json()["total"]
    body = {"scenario": "ch3-emk", "overrides": {"robot": "planar_rrr_urdf", "robot_options.compiled": False,
                                                 "gains.Kr": 0.1}, "duration_s": 1.5}
    r = c.post("/api/experiments", json={**body, "mode": "realtime", "rate_hz": 20000.0})
    assert r.status_code == 422, r.text
    d = r.json()["detail"]
    assert d["field"] == "rate_hz" and d["value"] == 20000.0, d
    assert "'planar_rrr_urdf' has no compiled tick" in d["message"] and "mode = simulate" in d["message"], d
    most = int(re.search(r"at most (\d+) Hz", d["message"]).group(1))
    assert 20 <= most < 20000, d["message"]
    assert c.get("/api/experiments").json()["total"] == before
    rate = float(min(50, most // 3))
    run = {**body, "overrides": {**body["overrides"], "gains.Kr": 0.1 * rate / 100.0}}
    r = c.post("/api/experiments", json={**run, "mode": "realtime", "rate_hz": rate})
    assert r.status_code == 201, r.text
    eid = r.json()["id"]
    assert c.post(f"/api/experiments/{eid}/start").status_code == 200
    done = wait_status(c, eid)
    assert done["status"] == "finished" and not done["faults"], done
    loop = done["loop"]
    # a Python tick of milliseconds on a loaded 2-core machine misses a deadline now and then
    # (reported, not a fault): the loop still runs at about its rate
    assert loop["ticks"] >= 1.2 * rate and loop["rate_hz"] == pytest.approx(rate, rel=0.2), loop
    data = c.get(f"/api/experiments/{eid}/data", params={"format": "json", "signals": "t,diag.e"}).json()
    a = np.array(data["rows"], dtype=float)
    e = np.linalg.norm(a[:, 1:], axis=1)
    assert a[-1, 0] > 1.4 and e.max() < 0.02 and e[-1] < 5e-3, (rate, a[-1, 0], e.max(), e[-1])  # the thesis path
    eid = c.post("/api/experiments", json=body).json()["id"]
    assert c.post(f"/api/experiments/{eid}/start").status_code == 200
    done = wait_status(c, eid)
    assert done["status"] == "finished" and done["metrics"]["e_final"] < 0.05, done


def test_the_host_header_is_checked_against_dns_rebinding(server):
    r = httpx.get(server.url + "/api/health", headers={"Host": "evil.example:80"})
    assert r.status_code == 421 and "not a name this server is bound to" in r.text
    assert httpx.get(server.url + "/api/health", headers={"Host": f"localhost:{server.port}"}).status_code == 200
    # two Host headers (a good one and another): which one a proxy and the server read may differ
    import socket

    with socket.create_connection(("127.0.0.1", server.port), timeout=30) as sk:
        sk.sendall(f"GET /api/health HTTP/1.1\r\nHost: 127.0.0.1:{server.port}\r\nHost: evil.example\r\n"
                   "Connection: close\r\n\r\n".encode())
        reply = b""
        while chunk := sk.recv(65536):
            reply += chunk
    assert reply.startswith(b"HTTP/1.1 400") and b"exactly one is allowed" in reply, reply[:300]


def test_a_realtime_experiment_tuned_live(server):
    """A gain PATCH on a running experiment: validated, applied by the worker from a given
    tick, and seen in the recorded torque at that tick as (3.9) says. K_r = 0.5 and 1.0 keep
    lambda_max(M^-1 K_r) T below 2 at 1 kHz (the thesis's 3 does not: docs/model-notes.md)."""
    c = server.client
    r = c.post("/api/experiments", json={"scenario": "ch3-emk-nullspace", "mode": "realtime", "duration_s": 3.0,
                                         "overrides": {"gains.Kr": 0.5}})
    assert r.status_code == 201, r.text
    eid = r.json()["id"]
    assert c.patch(f"/api/experiments/{eid}/gains", json={"Kr": 5}).status_code == 409  # not running yet
    assert c.post(f"/api/experiments/{eid}/start").status_code == 200
    other = c.post("/api/experiments", json={"scenario": "ch3-emk", "mode": "realtime", "duration_s": 1.0}).json()["id"]
    busy = c.post(f"/api/experiments/{other}/start")
    assert busy.status_code == 409 and "in use" in busy.json()["detail"]["message"]
    wait_rows(c, eid, 300)  # under way
    bad = c.patch(f"/api/experiments/{eid}/gains", json={"Kr": [1, 2]})
    assert bad.status_code == 422 and "a number or a list of 3 numbers" in bad.json()["detail"]["message"], \
        (bad.text, c.get(f"/api/experiments/{eid}").json())
    bad = c.patch(f"/api/experiments/{eid}/gains", content='{"ks": NaN}', headers={"content-type": "application/json"})
    assert bad.status_code == 422 and "'ks'" in bad.json()["detail"]["message"]
    bad = c.patch(f"/api/experiments/{eid}/gains", json={"kz": 1})
    assert bad.status_code == 422 and "valid gains: alpha, Kr, ks" in bad.json()["detail"]["message"]
    r = c.patch(f"/api/experiments/{eid}/gains", json={"Kr": [1.0, 1.0, 1.0]})
    assert r.status_code == 200, r.text
    assert r.json()["gains"]["Kr"] == [1.0, 1.0, 1.0] and r.json()["gains"]["ks"] == 2.0
    tick = r.json()["applied_tick"]
    assert c.get(f"/api/experiments/{eid}").json()["gains"]["Kr"] == [1.0, 1.0, 1.0]
    assert c.post(f"/api/experiments/{eid}/pause").json()["status"] == "paused"
    assert c.post(f"/api/experiments/{eid}/resume").json()["status"] == "running"
    d = wait_status(c, eid)
    assert d["status"] == "finished", d
    # every deadline of the 3 s either ran or was counted as missed (a loaded CI host missed a
    # quarter of them once); most of them ran
    assert d["loop"]["ticks"] + d["loop"]["missed_ticks"] == 3000, d["loop"]
    assert d["loop"]["ticks"] > 1500 and d["faults"] == [] and d["recording_error"] is None
    data = c.get(f"/api/experiments/{eid}/data", params={"format": "json", "signals": "tick,tau,diag.r"}).json()
    cols = data["columns"]
    a = np.array(data["rows"], dtype=float)
    ticks = a[:, cols.index("tick")]
    # the first recorded tick that uses the new gain: the applied one, or a later one when the
    # loop missed (skipped) that deadline
    k = int(np.searchsorted(ticks, tick))
    assert ticks[k] >= tick and ticks[k - 1] < tick
    tau = a[:, [i for i, n in enumerate(cols) if n.startswith("tau.")]]
    rr = a[:, [i for i, n in enumerate(cols) if n.startswith("diag.r.")]]
    # (3.9) tau = Y phi + K_r r + J^T e - y_s J_s^T: a step of K_r by 0.5 steps tau by 0.5 r at tick
    # k, on top of the smooth change of the other terms (extrapolated over the ticks between the
    # rows, which a missed deadline makes two). The safety layer then limits the change per
    # tick to tau_max / 0.02 s * T = 0.3 / 0.02 * 1e-3 = 0.015 N m (server/realtime/safety.py), times the
    # ticks since the last executed one (a rate in N m/s: 0.03 across a missed deadline, seen in
    # a loaded run): an early PATCH, while r is still large, is clipped there, and that is checked too.
    g1, g0 = ticks[k] - ticks[k - 1], ticks[k - 1] - ticks[k - 2]
    smooth = np.abs(np.diff(tau[k - 60:k], n=2, axis=0)).max()
    assert np.abs(rr[k]).max() > 40 * smooth  # the step is visible
    predicted = (tau[k - 1] - tau[k - 2]) * g1 / g0 + 0.5 * rr[k]
    np.testing.assert_allclose(tau[k] - tau[k - 1], np.clip(predicted, -0.015 * g1, 0.015 * g1),
                               atol=3 * smooth * max(g1, g0) ** 2 + 1e-12, err_msg=f"tick gaps {g0:g}, {g1:g}")
    assert c.get(f"/api/experiments/{other}").json()["status"] == "created"


def test_estop_stops_every_realtime_experiment(server):
    c = server.client
    eid = c.post("/api/experiments", json={"scenario": "ch3-emk", "mode": "realtime"}).json()["id"]
    assert c.post(f"/api/experiments/{eid}/start").status_code == 200
    wait_rows(c, eid, 101)
    r = c.post("/api/estop")
    assert r.status_code == 200 and eid in r.json()["stopped"]
    d = c.get(f"/api/experiments/{eid}").json()
    assert d["status"] == "stopped" and d["metrics"]["samples"] > 100


def test_the_estop_zeroes_an_omni_worker_within_10_ms(tmp_path, fake_lib):
    """POST /api/estop on an experiment whose master is the (stand-in) Omni: the run ends
    stopped, the loop zeroed the torque within 10 ms of the request (the summary's
    stop_latency_ms), and the device's last frame with a non-zero torque came within 10 ms of it
    too (the stand-in's log, written when its scheduler stops)."""
    log = tmp_path / "hd.log"
    env = dict(os.environ, TELETUNE_LIBHD=fake_lib, FAKE_HD_LOG=str(log), FAKE_HD_HAND="0.5")
    s = Server(tmp_path / "data", "--no-dashboard", env=env)
    try:
        c = s.client
        r = c.post("/api/experiments", json={"scenario": "ch7-teleop-offset", "mode": "realtime", "device": "omni",
                                             "duration_s": 60})
        assert r.status_code == 201, r.text
        eid = r.json()["id"]
        assert c.post(f"/api/experiments/{eid}/start").status_code == 200, s.output()[-2000:]
        deadline = time.monotonic() + 30
        while len(c.get(f"/api/experiments/{eid}/data", params={"format": "json", "signals": "tick"}).json()["rows"]) < 200:
            assert time.monotonic() < deadline, "the Omni run recorded fewer than 200 ticks in 30 s"
            time.sleep(0.05)
        r = c.post("/api/estop")
        assert r.status_code == 200 and r.json()["stopped"] == [eid]
        d = c.get(f"/api/experiments/{eid}").json()
        assert d["status"] == "stopped" and d["device"] == "omni", d
        assert 0 < d["loop"]["stop_latency_ms"] < 10.0, d["loop"]
        first = log.read_text().splitlines()[0].split()
        assert [float(v) for v in first[:3]] == [0.0, 0.0, 0.0]  # the device was last sent zero
        assert (int(first[5]) - d["loop"]["stop_requested_ns"]) * 1e-6 < 10.0
    finally:
        s.stop()


def test_a_token_guards_every_route_but_health(tmp_path):
    s = Server(tmp_path / "data", "--token", "s3cret")
    try:
        assert httpx.get(s.url + "/api/health").status_code == 200
        r = httpx.get(s.url + "/api/experiments")
        assert r.status_code == 401 and "Authorization: Bearer" in r.text
        assert httpx.get(s.url + "/api/experiments", headers={"Authorization": "Bearer wrong"}).status_code == 401
        assert httpx.get(s.url + "/api/experiments", headers={"Authorization": "Bearer s3cret"}).status_code == 200
    finally:
        s.stop()


def test_a_server_killed_while_recording_leaves_a_readable_recording_and_is_marked_failed_on_restart(tmp_path):
    from server.store import recording

    data = tmp_path / "data"
    s = Server(data)
    c = s.client
    eid = c.post("/api/experiments", json={"scenario": "ch3-emk-nullspace", "mode": "realtime", "duration_s": 60}).json()["id"]
    assert c.post(f"/api/experiments/{eid}/start").status_code == 200
    seen = wait_rows(c, eid, 1500)  # read back from the recording on disk, just before the kill
    os.kill(s.proc.pid, signal.SIGKILL)
    s.proc.wait(10)
    s.client.close()
    s.log.close()
    path = data / "experiments" / eid / "recording.mcap"
    rows = recording.read_all(path)
    ticks = rows[:, recording.info(path).layout.index("tick")]
    # nothing the recorder had written is lost: every row a client had read back is still there,
    # as it was (the recorder closes an MCAP chunk at every pass, so a crash loses at most the
    # rows of the pass it was in)
    assert len(rows) >= len(seen) >= 1500
    np.testing.assert_array_equal(ticks[: len(seen)], seen)
    s2 = Server(data)
    try:
        d = s2.client.get(f"/api/experiments/{eid}").json()
        assert d["status"] == "failed" and d["reason"] == "server stopped while running"
        assert "marked 1 experiment(s)" in s2.output()
    finally:
        s2.stop()


def test_one_operator_lease_per_experiment(server):
    c = server.client
    eid = c.post("/api/experiments", json={"scenario": "ch3-emk", "mode": "realtime", "duration_s": 30,
                                           "overrides": {"gains.Kr": 0.5}}).json()["id"]
    assert c.post(f"/api/experiments/{eid}/start").status_code == 200
    try:
        a, b = {"X-Teletune-Client": "alice"}, {"X-Teletune-Client": "bob"}
        assert c.patch(f"/api/experiments/{eid}/gains", json={"Kr": 0.6}, headers=a).status_code == 200
        assert c.get(f"/api/experiments/{eid}").json()["lease"]["holder"] == "alice"
        r = c.patch(f"/api/experiments/{eid}/gains", json={"Kr": 0.7}, headers=b)
        assert r.status_code == 409 and r.json()["detail"]["holder"] == "alice"
        assert c.post(f"/api/experiments/{eid}/pause", headers=b).status_code == 409
        assert c.get(f"/api/experiments/{eid}").json()["gains"]["Kr"] == [0.6, 0.6, 0.6]  # nothing changed
        assert c.post(f"/api/experiments/{eid}/lease/release", headers=b).status_code == 409  # not bob's to give
        assert c.post(f"/api/experiments/{eid}/lease/release", headers=a).status_code == 200
        assert c.patch(f"/api/experiments/{eid}/gains", json={"Kr": 0.7}, headers=b).status_code == 200
        assert c.get(f"/api/experiments/{eid}").json()["lease"]["holder"] == "bob"
    finally:
        assert c.post(f"/api/experiments/{eid}/stop").json()["status"] == "stopped"  # anyone may stop


def test_a_command_flood_gets_429_and_the_loop_goes_on(server):
    from concurrent.futures import ThreadPoolExecutor

    c = server.client
    eid = c.post("/api/experiments", json={"scenario": "ch3-emk", "mode": "realtime", "duration_s": 30,
                                           "overrides": {"gains.Kr": 0.5}}).json()["id"]
    assert c.post(f"/api/experiments/{eid}/start").status_code == 200
    wait_rows(c, eid, 100)

    def patch(i):
        with httpx.Client(base_url=server.url, timeout=30) as cl:
            return cl.patch(f"/api/experiments/{eid}/gains", json={"ks": 1.0 + (i % 7) * 0.1}).status_code

    t0 = time.monotonic()
    with ThreadPoolExecutor(48) as pool:
        codes = list(pool.map(patch, range(240)))
    flood_s = time.monotonic() - t0
    assert set(codes) <= {200, 429} and codes.count(429) > 0 and codes.count(200) > 0, sorted(set(codes))
    d = c.post(f"/api/experiments/{eid}/stop").json()
    assert d["status"] == "stopped" and d["faults"] == []
    # the flood never held the loop up: a loop held by it would miss for as long as it lasts
    # (1-2 s here: over 1000 ticks in a row). The host's own stalls stay below the bound of 250
    # ticks: 10-30 ms here, 25 ticks seen in a loaded clean-clone run, one run of 100 ticks
    # (0.1 s) in a CI run.
    assert d["loop"]["longest_miss_run"] < 250, (d["loop"], flood_s)


def test_a_websocket_streams_the_newest_samples(server):
    from websockets.exceptions import ConnectionClosed
    from websockets.sync.client import connect

    c = server.client
    eid = c.post("/api/experiments", json={"scenario": "ch3-emk", "mode": "realtime", "duration_s": 1.5,
                                           "overrides": {"gains.Kr": 0.5}}).json()["id"]
    ws_url = server.url.replace("http", "ws") + f"/api/experiments/{eid}/stream"
    for bad in ("?rate=1000", "?rate=nan", "?rate=0"):
        with connect(ws_url + bad) as ws, pytest.raises(ConnectionClosed) as info:
            ws.recv(timeout=10)
        assert info.value.rcvd.code == 1008 and "rate" in info.value.rcvd.reason
    with connect(ws_url, additional_headers={"Origin": "http://evil.example"}) as ws, pytest.raises(ConnectionClosed) as info:
        ws.recv(timeout=10)
    assert info.value.rcvd.code == 1008 and "origin" in info.value.rcvd.reason
    assert c.post(f"/api/experiments/{eid}/start").status_code == 200
    frames = []
    with connect(ws_url + "?rate=50", additional_headers={"Origin": server.url}) as ws:
        while True:
            frame = json.loads(ws.recv(timeout=30))
            frames.append(frame)
            if frame["status"] not in ("running", "paused", "created"):
                break
    samples = [f["sample"] for f in frames if f["sample"] is not None]
    assert frames[-1]["status"] == "finished"
    ts = [smp["t"] for smp in samples]
    assert len(samples) > 20 and bool(np.all(np.diff(ts) >= 0))
    assert len(samples[0]["q"]) == 3 and "diag.e" in samples[0]
    # at 50 Hz over a 1.5 s run: about 75 frames, never the loop's 1500 samples
    assert len(samples) < 150


def test_sigterm_stops_running_experiments_and_closes_their_recordings(tmp_path):
    from mcap.reader import make_reader

    data = tmp_path / "data"
    s = Server(data)
    eid = s.client.post("/api/experiments", json={"scenario": "ch3-emk", "mode": "realtime"}).json()["id"]
    assert s.client.post(f"/api/experiments/{eid}/start").status_code == 200
    wait_rows(s.client, eid, 600)
    s.stop()  # SIGTERM
    assert s.proc.returncode == 0, s.output()
    assert "running experiments were stopped" in s.output()
    with open(data / "experiments" / eid / "recording.mcap", "rb") as fh:
        summary = make_reader(fh).get_summary()  # finished: summary and index written
    assert summary is not None and summary.statistics.message_count > 500
    s2 = Server(data)
    try:
        d = s2.client.get(f"/api/experiments/{eid}").json()
        tele = next(ch.id for ch in summary.channels.values() if ch.topic == "/telemetry")
        assert d["status"] == "stopped" and d["metrics"]["samples"] == summary.statistics.channel_message_counts[tele]
    finally:
        s2.stop()


def test_the_gain_sweep_example(server):
    root = Path(__file__).resolve().parents[1]
    out = subprocess.run([sys.executable, str(root / "examples" / "gain_sweep.py"), "--url", server.url, "--values",
                          "1,4", "--duration", "1.0", "--json"], capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr
    rows = json.loads(out.stdout)
    assert [r["ks"] for r in rows] == [1.0, 4.0] and all(r["status"] == "finished" for r in rows)
    for r in rows:  # the table's numbers are the server's
        assert server.client.get(f"/api/experiments/{r['id']}").json()["metrics"]["ys_final"] == r["ys_final"]
    assert rows[0]["ys_final"] != rows[1]["ys_final"]


def fuzz(url: str, cwd: Path, seed: int | None, examples: int, extra: tuple[str, ...] = ()) -> subprocess.CompletedProcess:
    """schemathesis over the server's OpenAPI document: every phase (examples, coverage, fuzzing,
    and the stateful one that follows the create routes' links), checking for no 5xx and that
    every answer's body matches the schema the document gives for its status."""
    import shutil

    st = shutil.which("schemathesis", path=str(Path(sys.executable).parent)) or shutil.which("schemathesis")
    assert st, "schemathesis is a test dependency (pip install -e .[test])"
    cmd = [st, "run", url + "/openapi.json", "--checks", "not_a_server_error,response_schema_conformance", "-n",
           str(examples),
           "--phases", "examples,coverage,fuzzing,stateful", "--no-color", *extra]
    if seed is not None:
        cmd += ["--seed", str(seed)]
    return subprocess.run(cmd, capture_output=True, text=True, timeout=900, cwd=cwd)


@pytest.mark.parametrize("seed", [1, 2, 3])
def test_a_fuzz_run_of_the_openapi_schema_finds_no_server_error(tmp_path, seed):
    """schemathesis generates requests from /openapi.json (seeded) and checks that none gets a
    5xx and that every body matches its response schema; through the links from the create routes its stateful phase reaches the routes that
    take an id with ids that exist (so they answer other than 404)."""
    s = Server(tmp_path / "data", "--no-dashboard")
    try:
        out = fuzz(s.url, tmp_path, seed, 10)
        assert out.returncode == 0, out.stdout[-4000:] + out.stderr[-2000:]
        assert " passed" in out.stdout and "failed" not in out.stdout.split("Test cases:")[-1], out.stdout[-2000:]
        assert "Stateful" in out.stdout or "stateful" in out.stdout, out.stdout[-3000:]
    finally:
        c = httpx.Client(base_url=s.url, timeout=60)
        c.post("/api/estop")
        c.close()
        s.stop()


def _json_2xx(doc):
    """(METHOD, path template, status) of every documented 2xx answer with a JSON body."""
    out = set()
    for path, item in doc["paths"].items():
        for method, op in item.items():
            for code, r in op["responses"].items():
                if code.startswith("2") and "application/json" in r.get("content", {}):
                    out.add((method.upper(), path, int(code)))
    return out


def test_every_2xx_answer_of_the_openapi_document_has_a_schema(server):
    """Every route's success answers are described: a schema for each media type (a model for
    JSON, a binary string for files); only a 204 has no body."""
    doc = server.client.get("/openapi.json").json()
    assert len(doc["paths"]) >= 25
    for path, item in doc["paths"].items():
        for method, op in item.items():
            ok = {c: r for c, r in op["responses"].items() if c.startswith("2")}
            assert ok, (method, path)
            for code, r in ok.items():
                if code == "204":
                    assert not r.get("content"), (method, path)
                    continue
                assert r.get("content"), (method, path, code)
                for media, entry in r["content"].items():
                    schema = entry.get("schema") or {}
                    assert schema.get("$ref") or schema.get("type") or schema.get("anyOf") or schema.get("oneOf"), \
                        (method, path, code, media, schema)
            # the error answers too, with the one error body
            for code in ("404", "422"):
                if code in op["responses"]:
                    assert op["responses"][code]["content"]["application/json"]["schema"] == {
                        "$ref": "#/components/schemas/ErrorBody"}, (method, path, code)
    assert doc["components"]["schemas"]["Experiment"]["additionalProperties"] is False


def test_the_checker_refuses_a_body_off_its_schema(server):
    """The response check of these tests (tests/openapi_check.py) is not blind: a body with a
    wrong type, one with an unknown key, or a status the document does not describe fail."""
    check = server.conformance
    good = server.client.get("/api/health").json()
    assert check.validate("GET", "/api/health", 200, "application/json", good) is None
    assert "does not match" in check.validate("GET", "/api/health", 200, "application/json", {**good, "version": 1})
    assert "does not match" in check.validate("GET", "/api/health", 200, "application/json", {**good, "extra": 1})
    assert "does not describe" in check.validate("GET", "/api/health", 299, "application/json", good)
    assert "does not match" in check.validate("GET", "/api/experiments/0123456789ab", 404, "application/json",
                                              {"detail": "Not Found"})


def test_every_json_route_answers_as_its_openapi_document_says(tmp_path):
    """One pass over every route with a JSON answer, on a server of its own with the dashboard:
    each 2xx body (and every error body met on the way) is validated against the document by
    the client's hook; then every documented JSON 2xx must have been met and checked."""
    s = Server(tmp_path / "data")
    c = s.client
    try:
        c.get("/api/health"), c.get("/api/dashboard"), c.get("/api/robots")
        c.get("/api/controllers"), c.get("/api/controllers", params={"robot": "planar_rrr"})
        c.get("/api/scenarios")
        body = c.get("/api/scenarios/ch3-emk").json()
        assert c.post("/api/scenarios", json={**body, "id": "mine", "duration": 0.3}).status_code == 201
        assert c.get("/api/experiments/0123456789ab").status_code == 404  # an error body, checked too
        sim = c.post("/api/experiments", json={"scenario": "mine"}).json()["id"]
        assert c.post(f"/api/experiments/{sim}/start").status_code == 200
        wait_status(c, sim)
        assert c.get(f"/api/experiments/{sim}/data", params={"format": "json", "signals": "t,q"}).status_code == 200
        c.get("/api/experiments", params={"limit": 5})
        eid = c.post("/api/experiments", json={"scenario": "ch8-teleop-redundant", "mode": "realtime",
                                               "duration_s": 600, "overrides": {
                                                   "operator.waypoints": ["start"], "operator.times": [0.0]}}).json()["id"]
        assert c.post(f"/api/experiments/{eid}/start").status_code == 200
        ticks = wait_rows(c, eid, 50)
        assert ticks
        c.get(f"/api/experiments/{eid}")
        assert c.post(f"/api/experiments/{eid}/pause").status_code == 200
        assert c.post(f"/api/experiments/{eid}/resume").status_code == 200
        assert c.patch(f"/api/experiments/{eid}/gains", json={"K_null": 1.2}).status_code == 200
        walls = c.get(f"/api/experiments/{eid}/walls").json()
        assert c.put(f"/api/experiments/{eid}/walls", json=walls).status_code == 200
        x = c.get(f"/api/experiments/{eid}/data", params={"format": "json", "signals": "x"}).json()["rows"][-1]
        assert c.post(f"/api/experiments/{eid}/operator", json={"target": x[:2]}).status_code == 200
        assert c.post(f"/api/experiments/{eid}/reset_fault").status_code == 200
        assert c.post(f"/api/experiments/{eid}/lease/release").status_code == 200
        assert c.post(f"/api/experiments/{eid}/stop").status_code == 200
        rt = c.post("/api/experiments", json={"scenario": "ch3-emk", "mode": "realtime"}).json()["id"]
        assert c.post(f"/api/experiments/{rt}/start").status_code == 200
        assert c.post("/api/estop").status_code == 200
        spec = {"scenario": "ch3-emk", "sweep": {"type": "grid", "params": {"gains.Kr": [0.5 + 0.01 * i for i in
                                                                                            range(200)]}}}
        bid = c.post("/api/batches", json=spec).json()["id"]
        assert c.post(f"/api/batches/{bid}/cancel").status_code == 200
        c.get(f"/api/batches/{bid}"), c.get("/api/batches"), c.get(f"/api/batches/{bid}/results")
        small = c.post("/api/batches", json={**spec, "sweep": {"type": "grid", "params": {"duration": [0.2]}}}).json()
        d = c.get(f"/api/batches/{small['id']}").json()
        deadline = time.monotonic() + 120
        while d["status"] == "running" and time.monotonic() < deadline:
            time.sleep(0.1)
            d = c.get(f"/api/batches/{small['id']}").json()
        assert d["status"] == "finished" and len(d["results"]) == 1, d
        doc = c.get("/openapi.json").json()
        met = {(m, p, st) for (m, p, st) in s.conformance.checked}
        assert _json_2xx(doc) <= met, sorted(_json_2xx(doc) - met)
    finally:
        c.post("/api/estop")
        s.stop()


def test_the_openapi_document_links_every_create_route_to_the_routes_of_its_id(server):
    doc = server.client.get("/openapi.json").json()
    ops = {op["operationId"]: (path, method) for path, item in doc["paths"].items() for method, op in item.items()}
    for path, param in (("/api/experiments", "eid"), ("/api/batches", "bid"), ("/api/scenarios", "sid")):
        links = doc["paths"][path]["post"]["responses"]["201"]["links"]
        takers = {op for op, (p, _) in ops.items() if "{" + param + "}" in p}
        assert set(links) == takers and takers, (path, set(links) ^ takers)
        for op, link in links.items():
            assert link["parameters"] == {param: "$response.body#/id"} and link["operationId"] == op


def test_a_bug_in_the_service_is_a_500_with_its_traceback_and_bad_input_a_422(tmp_path, monkeypatch, caplog):
    """The API maps exactly the input errors (server.inputs) to 4xx: a plain ValueError from
    the scenario's build (a bug) is a 500 in the one error body with its traceback logged,
    where it used to be a 422 that blamed the request; a ScenarioError there is a 422. A real
    uvicorn server on a free port, in this process so the build can be made to fail."""
    import logging
    import threading

    import uvicorn

    import server.lab.service as service
    from scenarios import ScenarioError
    from server.api import create_app
    from server.lab import Lab

    lab = Lab(tmp_path / "data")
    srv = uvicorn.Server(uvicorn.Config(create_app(lab), host="127.0.0.1", port=free_port(), log_config=None))
    th = threading.Thread(target=srv.run, daemon=True)
    th.start()
    try:
        deadline = time.monotonic() + 30
        while not srv.started:
            assert time.monotonic() < deadline and th.is_alive(), "uvicorn did not start"
            time.sleep(0.05)
        c, _check = checked_client(f"http://127.0.0.1:{srv.config.port}", timeout=30)

        def bug(sc):
            raise ValueError("a bug in the build")

        def bad(sc):
            raise ScenarioError("law.gains.Kr = -1: allowed: >= 0")

        monkeypatch.setattr(service.scenarios, "build", bug)
        with caplog.at_level(logging.ERROR):
            r = c.post("/api/experiments", json={"scenario": "ch3-emk"})
        assert r.status_code == 500, r.text
        assert "fault of the server (ValueError)" in r.json()["detail"]["message"]
        assert "a bug in the build" in caplog.text and "Traceback" in caplog.text
        assert c.get("/api/experiments").json()["total"] == 0  # nothing stored, and the connection still serves
        monkeypatch.setattr(service.scenarios, "build", bad)
        r = c.post("/api/experiments", json={"scenario": "ch3-emk"})
        assert r.status_code == 422 and "law.gains.Kr = -1" in r.json()["detail"]["message"], r.text
        c.close()
    finally:
        srv.should_exit = True
        th.join(10)
        lab.close()
