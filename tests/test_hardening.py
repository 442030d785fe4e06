"""The server keeps files, processes and inputs in bounds (a real ``teletune serve`` each).

* Path confinement: every way a client can make the server build a scenario (an inline
  scenario, overrides, POST /api/scenarios, a batch's base, a batch's runs) x every field that
  names a file (a URDF robot, master, slave; a CSV trajectory; a recorded operator) x every
  way out of the data directory ('..', an absolute path, '~', a symlink in the data directory
  that points out): 422 naming the field, and the file is never opened, watched with inotify
  on the directory that holds it. Errors about files inside the directory name the file and the
  line, never what it holds.
* Query parameters: integers bounded to what the store holds, date-times only as date-times,
  NaN and infinity refused.
* A killed server leaves no process behind (server.realtime.lifeline): SIGKILL mid-batch, mid-simulate
  and mid-realtime (a cold and a warm worker); 2 s later no process it started is alive,
  found by walking /proc for the environment mark every child inherits.
"""

from __future__ import annotations

import ctypes
import os
import shutil
import signal
import struct
import time
import uuid
from pathlib import Path

import pytest

import scenarios
from tests import leftovers
from tests.test_api import Server, wait_rows

SECRET = "SECRET-CONTENT-7f3a"
IN_OPEN, IN_ACCESS = 0x20, 0x01


class OpenWatch:
    """inotify on a directory: whether any file in it (or the directory) was opened or read."""

    def __init__(self, folder: Path):
        self.libc = ctypes.CDLL(None, use_errno=True)
        self.fd = self.libc.inotify_init1(os.O_NONBLOCK | os.O_CLOEXEC)
        assert self.fd >= 0, ctypes.get_errno()
        assert self.libc.inotify_add_watch(self.fd, str(folder).encode(), IN_OPEN | IN_ACCESS) >= 0

    def events(self) -> list[str]:
        out = []
        try:
            buf = os.read(self.fd, 65536)
        except BlockingIOError:
            return out
        i = 0
        while i < len(buf):
            _, mask, _, n = struct.unpack_from("iIII", buf, i)
            name = buf[i + 16 : i + 16 + n].rstrip(b"\0").decode()
            out.append(f"{name or '.'}:{mask:#x}")
            i += 16 + n
        return out

    def close(self) -> None:
        os.close(self.fd)


@pytest.fixture(scope="module")
def gate(tmp_path_factory):
    """A server whose data directory holds good files, a malformed CSV and symlinks out, and a
    folder beside it with the files a probe would like to read."""
    base = tmp_path_factory.mktemp("gate")
    data, out = base / "data", base / "outside"
    data.mkdir()
    out.mkdir()
    urdf = Path(scenarios.__file__).resolve().parent.parent / "robots" / "urdf" / "planar_rrr.urdf"
    shutil.copy(urdf, out / "arm.urdf")  # a valid URDF: opened, it would load
    (out / "traj.csv").write_text(f"t,x,y\n{SECRET},1,2\n")
    shutil.copy(urdf, data / "arm.urdf")
    (data / "traj.csv").write_text("t,x,y\n" + "".join(f"{i},{0.01 * i},0.15\n" for i in range(6)))
    (data / "forces.csv").write_text("t,f1,f2\n" + "".join(f"{i},0,0\n" for i in range(6)))
    (data / "bad.csv").write_text(f"t,x,y\n0,0,0\n1,{SECRET},0\n")
    (data / "link.csv").symlink_to(out / "traj.csv")
    (data / "link.urdf").symlink_to(out / "arm.urdf")
    s = Server(data, "--no-dashboard")
    yield s, data, out
    s.stop()


def _forms(out: Path, suffix: str) -> dict[str, str]:
    name = "arm.urdf" if suffix == "urdf" else "traj.csv"
    return {"dotdot": f"../outside/{name}", "absolute": str(out / name), "home": f"~/{name}",
            "symlink": f"link.{suffix}"}


ARM = scenarios.load("ch3-emk").model_dump(mode="json")
TELEOP = scenarios.load("ch7-teleop").model_dump(mode="json")
#: every field that names a file: (kind, override path, the value for a path, the file's suffix)
FIELDS = [
    ("arm", "robot", lambda p: f"urdf:{p}", "urdf"),
    ("arm", "trajectory", lambda p: {"type": "csv", "path": p}, "csv"),
    ("teleop", "master", lambda p: f"urdf:{p}", "urdf"),
    ("teleop", "slave", lambda p: f"urdf:{p}", "urdf"),
    ("teleop", "operator", lambda p: {"type": "recorded", "path": p}, "csv"),
]
ENTRIES = ["inline", "overrides", "stored", "batch-base", "batch-run"]


def test_the_model_marks_every_field_that_names_a_file():
    """The gate finds its fields from the models' FileRef marks: these are all there are."""
    arm = scenarios.parse({**ARM, "robot": "urdf:a.urdf", "trajectory": {"type": "csv", "path": "t.csv"}})
    tele = scenarios.parse({**TELEOP, "master": "urdf:m.urdf", "slave": "urdf:s.urdf",
                            "operator": {"type": "recorded", "path": "f.csv"}})
    assert [loc for loc, _, _ in scenarios.named_files(arm)] == ["robot", "trajectory.path"]
    assert [loc for loc, _, _ in scenarios.named_files(tele)] == ["master", "slave", "operator.path"]
    assert scenarios.named_files(scenarios.load("ch3-emk")) == []  # built-in robots name no file


def _request(entry, kind, field, value):
    """(route, body) that makes the server build a scenario whose ``field`` is ``value``."""
    base_id, base = ("ch3-emk", ARM) if kind == "arm" else ("ch7-teleop", TELEOP)
    sc = {**base, "id": "probe", field: value}
    if entry == "inline":
        return "/api/experiments", {"scenario": sc, "mode": "simulate"}
    if entry == "overrides":
        return "/api/experiments", {"scenario": base_id, "mode": "simulate", "overrides": {field: value}}
    if entry == "stored":
        return "/api/scenarios", {**sc, "id": f"probe-{uuid.uuid4().hex[:8]}"}
    if entry == "batch-base":
        return "/api/batches", {"scenario": sc, "sweep": {"type": "list", "runs": [{"duration": 0.01}]}}
    # a run of a batch whose base is good: the sweep names the file (a sweep's values are plain,
    # so the path itself is swept: robot, or trajectory.path / operator.path of a good base)
    if isinstance(value, dict):
        good = {**base, "id": "probe", field: {**value, "path": "traj.csv" if field == "trajectory" else "forces.csv"}}
        return "/api/batches", {"scenario": good, "sweep": {"type": "list", "runs": [{f"{field}.path": value["path"]}]}}
    return "/api/batches", {"scenario": base_id, "sweep": {"type": "list", "runs": [{field: value}]}}


@pytest.mark.parametrize("entry", ENTRIES)
def test_no_entry_makes_the_server_open_a_file_outside_its_data_directory(gate, entry):
    s, _, out = gate
    watch = OpenWatch(out)
    try:
        for kind, field, make, suffix in FIELDS:
            for form, p in _forms(out, suffix).items():
                route, body = _request(entry, kind, field, make(p))
                r = s.client.post(route, json=body)
                what = f"{entry} {field} {form} ({p})"
                assert r.status_code == 422, (what, r.status_code, r.text)
                msg = r.json()["detail"]["message"]
                assert SECRET not in r.text and "data directory" in msg, (what, msg)
                assert (field in msg) or (f"{field}.path" in msg), (what, msg)
        assert watch.events() == [], "a probe made the server open a file outside its data directory"
    finally:
        watch.close()
    assert s.client.get("/api/scenarios").status_code == 200  # the server is fine


def test_files_inside_the_data_directory_work_and_errors_never_quote_them(gate):
    s, _, _ = gate
    c = s.client
    ok = {**ARM, "id": "mine", "trajectory": {"type": "csv", "path": "traj.csv"}}
    assert c.post("/api/scenarios", json=ok).status_code in (200, 201)
    assert c.get("/api/scenarios/mine").json()["trajectory"]["path"] == "traj.csv"  # stored as given
    r = c.post("/api/experiments", json={"scenario": "mine", "mode": "simulate", "duration_s": 0.05})
    assert r.status_code == 201, r.text
    # a URDF arm inside (joint PD, whose path has one coordinate per joint)
    r = c.post("/api/experiments", json={"scenario": "ch3-emk", "mode": "simulate", "duration_s": 0.05, "overrides": {
        "robot": "urdf:arm.urdf", "robot_options": {"axes": "xy"}, "law": {"type": "joint-pd"}, "gains": {},
        "subtasks": [], "trajectory": {"type": "sines", "constants": [0.0, 1.5, 1.5], "terms": []}}})
    assert r.status_code == 201, r.text
    # a malformed file inside: named with its line, its contents never shown
    r = c.post("/api/experiments", json={"scenario": "ch3-emk", "mode": "simulate",
                                         "overrides": {"trajectory": {"type": "csv", "path": "bad.csv"}}})
    assert r.status_code == 422 and "bad.csv, line 3: expected numbers" in r.text and SECRET not in r.text, r.text
    # a batch sweeping files inside the data directory runs them
    r = c.post("/api/batches", json={"scenario": ok, "metrics": ["e_final"],
                                     "sweep": {"type": "list", "runs": [{"trajectory.path": "traj.csv", "duration": 0.05}]}})
    assert r.status_code == 201, r.text
    bid = r.json()["id"]
    deadline = time.monotonic() + 120
    while (d := c.get(f"/api/batches/{bid}").json())["status"] == "running":
        assert time.monotonic() < deadline, d
        time.sleep(0.2)
    assert d["status"] == "finished" and d["results"][0]["status"] == "finished", d
    assert d["results"][0]["trajectory.path"] == "traj.csv"  # the row shows the value as given


# -- query parameters ----------------------------------------------------------------------
def test_query_parameters_are_typed_and_bounded(gate):
    s, _, _ = gate
    c = s.client
    r = c.get("/api/batches", params={"limit": 667, "offset": 178316887795595050933295083683840})
    assert r.status_code == 422 and "offset" in r.text and "less than or equal to 9223372036854775807" in r.text, r.text
    assert c.get("/api/batches", params={"offset": 2**63 - 1}).json()["items"] == []  # the largest the store holds
    assert c.get("/api/experiments", params={"offset": 2**63 - 1}).status_code == 200
    for bad in ({"limit": 0}, {"limit": 1001}, {"offset": -1}, {"limit": "ten"}):
        for route in ("/api/batches", "/api/experiments"):
            r = c.get(route, params=bad)
            assert r.status_code == 422 and next(iter(bad)) in r.json()["detail"]["message"], (route, bad, r.text)
    r = c.get("/api/experiments", params={"until": 0.5})
    assert r.status_code == 422 and "until" in r.text and "ISO 8601" in r.text, r.text
    assert c.get("/api/experiments", params={"until": "2026-12-17T15:00:00Z"}).status_code == 200
    assert c.get("/api/experiments", params={"since": "2026-12-17"}).status_code == 200
    eid = c.post("/api/experiments", json={"scenario": "ch3-emk", "mode": "simulate", "duration_s": 0.05}).json()["id"]
    for t in ("nan", "inf", "-inf", "1e400"):
        r = c.get(f"/api/experiments/{eid}/data", params={"t0": t})
        assert r.status_code == 422 and "t0" in r.text, (t, r.text)
        r = c.get(f"/api/experiments/{eid}/data", params={"t1": t})
        assert r.status_code == 422 and "t1" in r.text, (t, r.text)


# -- orphans -------------------------------------------------------------------------------
def _marked_server(tmp_path, *extra, warm=False):
    mark = uuid.uuid4().hex
    env = dict(os.environ, **{leftovers.MARKER: mark})
    return Server(tmp_path / "data", "--no-dashboard", *extra, env=env, warm=warm), mark


def _cpu_s(pid):
    """The CPU time [s] a process has used (user + system), 0 if it is gone."""
    try:
        fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    except OSError:
        return 0.0
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")  # utime, stime (fields 14, 15)


def _kill_and_count(s, mark):
    """SIGKILL the server; 2 s later, the processes that carry its mark (not zombies)."""
    started = leftovers.left_running(mark, leftovers.ancestors())
    assert len(started) >= 2, started  # the server and what it started
    os.kill(s.proc.pid, signal.SIGKILL)
    s.proc.wait(10)
    s.client.close()
    s.log.close()
    time.sleep(2.0)  # the bound: every child gone within 2 s of the server's death
    return started, leftovers.left_running(mark, leftovers.ancestors())


@pytest.mark.parametrize("what", ["batch", "simulate", "realtime", "realtime-warm", "precompile"])
def test_a_killed_server_leaves_no_process_behind(tmp_path, what):
    s, mark = _marked_server(tmp_path, *(["--precompile"] if what == "precompile" else []),
                             warm=what == "realtime-warm")
    left: list = []
    try:
        c = s.client
        if what == "precompile":  # serve --precompile: the background teletune precompile and its pool
            deadline = time.monotonic() + 120
            while (c.get("/api/health").json()["kernels"] or {}).get("total") is None:
                assert time.monotonic() < deadline, "the background precompile did not start"
                time.sleep(0.1)
            time.sleep(1.0)  # its pool's processes are spawned
            assert c.get("/api/health").json()["kernels"]["running"]
        elif what == "batch":
            r = c.post("/api/batches", json={"scenario": "ch3-emk", "metrics": ["e_final"],
                                             "sweep": {"type": "grid", "params": {"gains.Kr": [0.5 + 0.01 * i for i in range(200)]}}})
            assert r.status_code == 201, r.text
            bid = r.json()["id"]
            deadline = time.monotonic() + 120
            while c.get(f"/api/batches/{bid}").json()["done"] < 1:  # the pool is at work
                assert time.monotonic() < deadline
                time.sleep(0.1)
        elif what == "simulate":
            eid = c.post("/api/experiments", json={"scenario": "ch3-emk-nullspace", "mode": "simulate",
                                                   "duration_s": 3600.0}).json()["id"]
            assert c.post(f"/api/experiments/{eid}/start").status_code == 200
            # mid-run: its process has used 3 s of CPU (imports and kernels take about 2 s). Its
            # progress is no sign: a compiled simulation reports it only at its end (about 50 s).
            deadline = time.monotonic() + 120
            while not any(_cpu_s(pid) > 3.0 for pid, _ in leftovers.left_running(mark, leftovers.ancestors())
                          if pid != s.proc.pid):
                assert time.monotonic() < deadline, "the simulate run's process did not get going"
                time.sleep(0.1)
            assert c.get(f"/api/experiments/{eid}").json()["status"] == "running"
        else:
            eid = c.post("/api/experiments", json={"scenario": "ch3-emk", "mode": "realtime",
                                                   "duration_s": 600.0}).json()["id"]
            assert c.post(f"/api/experiments/{eid}/start").status_code == 200
            wait_rows(c, eid, 200)
        started, left = _kill_and_count(s, mark)
        print(f"{what}: {len(started)} processes before the kill: {[cmd[:80] for _, cmd in started]}")
        assert left == [], left
    finally:
        for pid, _ in left:
            os.kill(pid, signal.SIGKILL)
        if s.proc.poll() is None:
            s.stop()
