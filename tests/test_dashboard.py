"""The viser dashboard in real headless Chromium (Debian's, driven by Playwright), against a real
``teletune serve`` on free ports with a realtime worker on the simulated device.

The page is found as docs/testing.md says: a slider by its label's ``for``
attribute, buttons by role and name. Server state persists between pages, so every test
starts its own experiment and stops everything at its end.
"""

from __future__ import annotations

import os
import re
import time
import warnings
from pathlib import Path

import numpy as np
import pytest

from tests.test_api import Server, wait_status

playwright = pytest.importorskip("playwright.sync_api")

CHROMIUM = "/usr/bin/chromium"
ARGS = ["--no-sandbox", "--disable-gpu", "--disable-background-networking", "--disable-component-update",
        "--disable-sync", "--no-first-run", "--disable-quic",
        # several pages at once: Chromium would otherwise stop rendering the ones behind the front one
        "--disable-renderer-backgrounding", "--disable-backgrounding-occluded-windows",
        "--disable-background-timer-throttling",
        # no shader or HTTP cache on disk: late in a full suite run the disk is busy with the
        # recordings of earlier tests (20 % I/O wait seen), and the software renderer's cache
        # writes then stalled the pages (screenshots "waiting for fonts", clicks that never ended)
        "--disable-gpu-shader-disk-cache", "--disk-cache-size=1", "--media-cache-size=1"]
VIEW = {"width": 1400, "height": 900}
#: ch8's operator (a virtual coupling) holding the master where it starts, for the page to move
HOLD = {"operator.waypoints": ["start"], "operator.times": [0.0]}


@pytest.fixture(scope="module")
def server(tmp_path_factory):
    # 5 frames a second. Each scene update makes viser draw every frame for the next 250 ms, and
    # a frame costs Chromium's software WebGL about 0.1 s of its GPU process here, so a page
    # draws about 10 frames a second however fast updates come. At 20 updates a second, in
    # full runs, the module's first three tests (ch8 pages) failed with pages that lagged the
    # server: the experiment's id not shown after 10 s, clicks waiting for a stable frame; the
    # later ones passed. A page falling behind the update rate for good is the likely reason
    # (measured: the frame cost and rate above; not proven: the page's message queue)
    s = Server(tmp_path_factory.mktemp("dash") / "data", "--dashboard-fps", "5")
    _SERVERS[:] = [s]
    yield s
    _SERVERS.clear()
    s.stop()


class Browser:
    """Headless Chromium, relaunched when its pages get no frames (see :func:`open_page`)."""

    def __init__(self, pw):
        self.pw = pw
        self.restarts = 0
        self.b = self._launch()

    def _launch(self):
        return self.pw.chromium.launch(executable_path=CHROMIUM, headless=True, args=ARGS)

    def new_page(self, **kw):
        return self.b.new_page(**kw)

    @property
    def contexts(self):
        return self.b.contexts

    def restart(self):
        try:
            self.b.close()
        except playwright.Error:
            pass
        self.restarts += 1
        self.b = self._launch()

    def close(self):
        self.b.close()


@pytest.fixture(scope="module")
def browser():
    if not os.path.exists(CHROMIUM):
        pytest.fail("chromium is missing: `make test` installs it (scripts/install-test-system-packages.sh)")
    with playwright.sync_playwright() as p:
        b = Browser(p)
        yield b
        if b.restarts:  # in the run's warnings summary: how often the browser had to be relaunched
            warnings.warn(f"Chromium was relaunched {b.restarts} time(s) in {__name__}: its pages got no frames",
                          stacklevel=1)
        b.close()


@pytest.fixture(autouse=True)
def _clean(server, browser):
    yield
    # a failed test's pages would otherwise stay open and rendering (software WebGL) through the
    # module's later tests, starving them on a 2-core host
    for ctx in list(browser.contexts):
        try:
            ctx.close()
        except playwright.Error:
            pass
    server.client.post("/api/estop")


#: a frame within this many ms, and the 3D canvas laid out: the page is alive
FRAME_JS = """(ms) => new Promise((done) => {
  setTimeout(() => done(false), ms);
  requestAnimationFrame(() => requestAnimationFrame(() => {
    done(Array.from(document.querySelectorAll("canvas")).some((c) => c.width > 0 && c.height > 0));
  }));
})"""


def open_page(browser, server, attempts=3):
    """The dashboard in a new page, its panel up and its 3D view drawing.

    A page whose 3D view gets no frame in 20 s (no requestAnimationFrame callback, no canvas
    laid out) is given up, Chromium is relaunched (counted, and a warning at the module's end
    says how often) and the page opened again, at most ``attempts`` times in all. Why: in full
    suite runs the module's first three tests failed with pages that seemed frozen (a canvas
    screenshot, then clicks in the next tests, timing out). The first of them was the test's own
    fault, found late: it took the screenshot of the page's 0 x 0 overlay canvas, which is now
    and then first in the document (see CANVAS); whether the next tests' stalls followed from
    that timed-out screenshot was not established, so the relaunch stays as a guard."""
    url = server.client.get("/api/health").json()["viser_url"]
    for attempt in range(attempts):
        page = browser.new_page(viewport=VIEW)
        try:
            page.goto(url)
            page.get_by_role("button", name="Start").wait_for(timeout=30000)
            alive = page.evaluate(FRAME_JS, 20000)
        except playwright.Error:
            alive = False
        if alive:
            break
        if attempt == attempts - 1:
            raise AssertionError(f"the dashboard page got no frame in 20 s, {attempts} times, "
                                 f"Chromium relaunched between them")
        browser.restart()
    close = page.locator(".mantine-Notification-closeButton")
    try:
        close.first.click(timeout=1500)
    except playwright.Error:
        pass
    return page


def views(server):
    return server.client.get("/api/dashboard").json()["views"]


def my_view(server, before: set[str]):
    """The dashboard's description of the page opened after ``before`` was taken."""
    deadline = time.monotonic() + 10
    while time.monotonic() < deadline:
        new = [v for v in views(server) if v["client"] not in before]
        if new:
            return new[0]["client"]
        time.sleep(0.1)
    raise AssertionError("the page did not connect to the dashboard")


def view_of(server, name):
    return next(v for v in views(server) if v["client"] == name)


#: the server under test, for the thread dump of a timed-out wait
_SERVERS: list = []


def wait_for(cond, timeout=15.0, what="condition"):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        v = cond()
        if v:
            return v
        time.sleep(0.1)
    dump = ""
    if _SERVERS and _SERVERS[0].proc.poll() is None:  # every thread's stack (faulthandler, SIGUSR1)
        import signal

        _SERVERS[0].proc.send_signal(signal.SIGUSR1)
        time.sleep(1.0)
        dump = _SERVERS[0].output()[-6000:]
    raise AssertionError(f"timed out waiting for {what}; the newest experiments: {newest_runs()}; "
                         f"the server's threads: {dump}")


def recorded(server, eid, signals, t0=None):
    """The experiment's recorded rows of ``signals`` from the file on disk (GET /data), as
    {column: array}; ``t0``: from that loop time [s] on."""
    params = {"format": "json", "signals": signals}
    if t0 is not None:
        params["t0"] = t0
    r = server.client.get(f"/api/experiments/{eid}/data", params=params)
    if r.status_code != 200:
        return {}
    d = r.json()
    a = np.array(d["rows"], dtype=float).reshape(-1, len(d["columns"]))
    return {c: a[:, i] for i, c in enumerate(d["columns"])}


def wait_recorded(server, eid, t_end, what="the recording"):
    """Wait until the experiment's recording reaches loop time ``t_end`` [s]: the loop's own
    clock, so a window of it is the same however slow the host runs the test."""
    return wait_for(lambda: (lambda d: d if len(d.get("t", ())) and d["t"][-1] >= t_end else None)(
        recorded(server, eid, "t")), timeout=60, what=what)


def newest_runs(n=3):
    """Status, reason, faults and stalls of the newest experiments (for failure messages)."""
    if not _SERVERS:
        return []
    rows = _SERVERS[0].client.get("/api/experiments", params={"limit": n}).json()["items"]
    out = []
    for r in rows:
        d = _SERVERS[0].client.get(f"/api/experiments/{r['id']}").json()
        out.append({k: d.get(k) for k in ("id", "scenario_id", "status", "reason", "faults")} |
                   {"stalls": (d.get("loop") or {}).get("stalls")})
    return out


def slider(page, label_start: str):
    """The thumb and the number box of the slider whose label starts with ``label_start``
    (the page brought to the front first: with two pages open, the one behind is slow to
    apply updates on this 2-core machine's software rendering)."""
    page.bring_to_front()
    lab = page.locator("label").filter(has_text=re.compile("^" + re.escape(label_start) + r"(\s|$)")).first
    uuid = lab.get_attribute("for", timeout=60000)
    root = page.locator(f'[id="{uuid}"]')
    return root.locator("[role=slider]"), root.locator("xpath=..").locator("input.mantine-NumberInput-input")


def start_rest(server, scenario, **kw):
    c = server.client
    r = c.post("/api/experiments", json={"scenario": scenario, "mode": "realtime", **kw})
    assert r.status_code == 201, r.text
    eid = r.json()["id"]
    assert c.post(f"/api/experiments/{eid}/start").status_code == 200
    return eid


def project(cam, p, size=(VIEW["width"], VIEW["height"])):
    """Pixel coordinates of the scene point ``p`` for a perspective camera (vertical fov)."""
    pos, at, up = (np.array(cam[k], float) for k in ("position", "look_at", "up"))
    f = at - pos
    f /= np.linalg.norm(f)
    r = np.cross(f, up)
    r /= np.linalg.norm(r)
    u = np.cross(r, f)
    d = np.asarray(p, float) - pos
    x, y, z = d @ r, d @ u, d @ f
    t = np.tan(cam["fov"] / 2)
    w, h = size
    return (w / 2 * (1 + x / (z * t * w / h)), h / 2 * (1 - y / (z * t)))


#: two frames drawn (or 5 s gone): the page has handled the pointer events before it
TWO_FRAMES_JS = """() => new Promise((done) => {
  setTimeout(() => done(false), 5000);
  requestAnimationFrame(() => requestAnimationFrame(() => done(true)));
})"""


def drag(page, a, b, steps=15, settle=0.0):
    """A mouse drag from pixel ``a`` to ``b``; with ``settle`` [s] the pointer comes onto ``a``
    from 20 px away and rests there, two frames and ``settle`` s, before and after the button
    goes down, and the release waits two frames after the last move. (A meshed page under
    load draws about one frame a second, and a button pressed before the frame after the
    hover may take no drag: the likely reason why, in a loaded suite run, six drags of the Panda's
    gizmo with the button down 0.15 s after the hover never started.)"""
    if settle:
        page.mouse.move(a[0] - 20, a[1] + 20)
        page.mouse.move(*a, steps=4)
        page.evaluate(TWO_FRAMES_JS)
        time.sleep(settle)
    else:
        page.mouse.move(*a)
    page.mouse.down()
    if settle:
        page.evaluate(TWO_FRAMES_JS)
        time.sleep(settle)
    for i in range(1, steps + 1):
        page.mouse.move(a[0] + (b[0] - a[0]) * i / steps, a[1] + (b[1] - a[1]) * i / steps)
        time.sleep(0.02)
    if settle:
        page.evaluate(TWO_FRAMES_JS)
    page.mouse.up()


#: the 3D view's canvas: the page also holds a 0 x 0 overlay canvas, first in the document now
#: and then (a screenshot of it waits for a visible size until it times out)
CANVAS = 'canvas:not([width="0"])'


def canvas_png(page):
    return page.locator(CANVAS).first.screenshot()


def pixels(png: bytes) -> np.ndarray:
    import io

    import matplotlib.image as mpimg

    return mpimg.imread(io.BytesIO(png), format="png")


def wait_view_changed(page, a, what):
    """Wait until the 3D view's canvas differs from the pixels ``a`` (a tenth of full scale, in
    more than 1e-4 of the pixels)."""
    def changed():
        b = pixels(canvas_png(page))
        return (np.abs(a[..., :3] - b[..., :3]).max(axis=2) > 0.1).mean() > 1e-4

    wait_for(changed, timeout=60, what=what)


def save_screenshot(page, name):
    """The whole page into $TELETUNE_SCREENSHOT_DIR/name when that is set (the docs' pictures),
    the software-WebGL notice closed first."""
    out = os.environ.get("TELETUNE_SCREENSHOT_DIR")
    if out:
        for b_ in page.locator(".mantine-Notification-closeButton").all():
            b_.click()
        time.sleep(0.5)
        page.screenshot(path=str(Path(out) / name))


def test_the_page_renders_the_moving_arm(server, browser, tmp_path):
    # ch8: the scripted operator moves the master, and the slave follows it along the wall
    eid = start_rest(server, "ch8-teleop-redundant", duration_s=600.0)  # outlives a slow page; stopped at the end
    before = {v["client"] for v in views(server)}
    page = open_page(browser, server)
    name = my_view(server, before)
    wait_for(lambda: view_of(server, name)["experiment"] == eid and view_of(server, name)["q"], what="the live view")
    # the module's first page: software WebGL compiles its shaders first (over 10 s was seen in
    # a full run), and the panel's text waits for that frame
    page.get_by_text(eid).wait_for(timeout=60000)
    a = pixels(canvas_png(page))  # the first one waits out software WebGL's shader compilation
    assert a.shape[0] > 500 and a[..., :3].std() > 0.05  # not blank: the grid and the arm

    wait_view_changed(page, a, "the 3D view to change while the arm moves")
    save_screenshot(page, "dashboard.png")
    page.close()


def test_a_panda_is_drawn_with_its_meshes_and_moves(server, browser):
    """A realtime Panda from a scenario model sent over REST (examples/scenarios/ch3-panda-pose.toml,
    its compiled chain's tick at 1 kHz with the example's gains; a cold cache compiles that tick
    first, 25-40 s here): the page draws it with its visual meshes (viser's URDF support), its
    pose task's frame where the drawn x puts it and the desired pose as a second frame, and the
    3D view changes as the arm moves. The experiment is stopped however the test ends, so that
    a failure here does not hold the simulated device for the tests after it."""
    import scenarios

    path = Path(__file__).resolve().parents[1] / "examples" / "scenarios" / "ch3-panda-pose.toml"
    base = scenarios.load(str(path))
    c = server.client
    r = c.post("/api/experiments", json={"scenario": base.model_dump(mode="json"), "mode": "realtime",
                                         "duration_s": 600.0, "rate_hz": 1000.0})
    assert r.status_code == 201, r.text
    eid = r.json()["id"]
    try:
        # the built-in scenarios' units are precompiled, this example's are not: on a cold cache
        # the start waits while the worker compiles its realtime loop (1-3 min on a loaded host)
        assert c.post(f"/api/experiments/{eid}/start", timeout=600).status_code == 200
        _the_panda_is_drawn(server, browser, eid)
    finally:
        c.post(f"/api/experiments/{eid}/stop")
    assert wait_status(c, eid)["status"] == "stopped"


def _the_panda_is_drawn(server, browser, eid):
    before = {v["client"] for v in views(server)}
    page = open_page(browser, server)
    name = my_view(server, before)
    wait_for(lambda: view_of(server, name)["experiment"] == eid and view_of(server, name)["q"], timeout=180,
             what="the live view of the Panda")
    v = view_of(server, name)
    assert len(v["q"]) == 7 and v["meshes"].get("arm", 0) >= 5, v["meshes"]
    assert 5000 < v["mesh_faces"]["arm"] < 30000, v["mesh_faces"]  # the light meshes (135 000 faces in the files)
    wait_for(lambda: view_of(server, name)["frames"].get("task_frame"), what="the pose task's frames")
    v = view_of(server, name)
    fr = v["frames"]
    assert set(fr) == {"task_frame", "desired_frame"}, fr
    np.testing.assert_allclose(fr["task_frame"][:3], v["x"][:3], atol=1e-6)  # the drawn x's position
    assert abs(np.linalg.norm(fr["task_frame"][3:]) - 1.0) < 1e-6  # a unit quaternion
    assert np.linalg.norm(np.subtract(fr["desired_frame"][:3], fr["task_frame"][:3])) < 0.05  # tracking
    page.get_by_text(eid).wait_for(timeout=60000)
    a = pixels(canvas_png(page))
    assert a.shape[0] > 500 and a[..., :3].std() > 0.05  # not blank

    wait_view_changed(page, a, "the 3D view to change while the Panda moves")
    save_screenshot(page, "dashboard-panda.png")
    _the_panda_follows_the_operators_target(server, page, name, eid)
    page.close()


def _the_panda_follows_the_operators_target(server, page, name, eid):
    """The pose task's operator handle is a 6-DOF gizmo riding on the desired pose. A target
    turned 0.2 rad about the home frame's z from the desired pose, sent over REST as the page's
    client (it holds the lease), turns the hand, and the handle rides to it and stays there.
    Dragged 4 cm down its z arrow, the handle then sends the pose it shows as the arm's
    target: the reference moves there (0.5 s) and holds it, and the hand settles on it
    (position and rotation vector within 2 mm / 2 mrad of the target from 2 s of the loop's
    time after each command on). The REST target comes first so that the drag grabs a still
    handle: riding on the path, it moves 5 times a second, and on a loaded host the page's
    drag start reached the server too late to stop it (an update of the handle from the
    server takes it from the pointer: six drags failed that way in one suite run)."""
    c = server.client
    wait_for(lambda: view_of(server, name)["operator"], what="the operator's handle")
    v = view_of(server, name)
    assert v["operator_turns"] is True  # a pose task: the handle turns as well as moves
    # it rides on the desired pose: where the desired frame is drawn (both refreshed at 5 Hz or more)
    assert np.linalg.norm(np.subtract(v["operator"], v["frames"]["desired_frame"][:3])) < 0.01, v

    def settles_on(target, t_cmd, i):
        wait_recorded(server, eid, t_cmd + 2.5, what="2.5 s of the loop after the target")
        d = recorded(server, eid, "x,xd", t0=t_cmd + 2.0)
        x = np.c_[[d[f"x.{j}"] for j in range(6)]].T
        xd = np.c_[[d[f"xd.{j}"] for j in range(6)]].T
        np.testing.assert_allclose(xd, np.broadcast_to(target, xd.shape), atol=1e-9)  # the reference holds it
        err = np.abs(x - target).max(axis=0)
        print(f"target {i}: |x - target| per coordinate {np.round(err, 5)} [m, rad]")
        assert err.max() < 2e-3, err

    # 1. the turn, over REST, as the page's client
    d = recorded(server, eid, "xd")
    turned = np.array([d[f"xd.{j}"][-1] for j in range(6)]) + np.array([0.0, 0.0, 0.0, 0.0, 0.0, 0.2])
    r = c.post(f"/api/experiments/{eid}/operator", json={"target": turned.tolist()}, headers={"X-Teletune-Client": name})
    assert r.status_code == 200, r.text
    settles_on(turned, recorded(server, eid, "t")["t"][-1], 0)
    # the handle has ridden to the held target (the 0.2 rad turn included)
    wait_for(lambda: np.linalg.norm(np.subtract(view_of(server, name)["operator"], turned[:3])) < 2e-3,
             what="the handle on the held target")
    z0 = view_of(server, name)["operator"][2]
    # 2. the drag: its z arrow is the hand's z, which points down at home (and after a turn
    # about it): 4 cm along it is 4 cm down
    name = _gizmo_drag(page, server, name, lambda n: view_of(server, n)["operator"], 2, 0.04,
                       lambda n: view_of(server, n)["operator_target"] is not None,
                       turn=lambda n: view_of(server, n)["operator_wxyz"], steps=4)  # a meshed page: 0.5 s a move here
    dragged = np.array(view_of(server, name)["operator_target"])
    assert len(dragged) == 6 and dragged[2] < z0 - 0.01, (z0, dragged)  # it went down
    t_drag = recorded(server, eid, "t")["t"][-1]
    wait_recorded(server, eid, t_drag + 0.5, what="the drag's last target")
    # the last target the page sent may land up to a throttle period after the first
    settles_on(np.array(view_of(server, name)["operator_target"]), t_drag, 1)
    assert c.post(f"/api/experiments/{eid}/operator", json={"target": [0.0, 0.0, 0.5, 0.0, 0.0, 3.0]},
                  headers={"X-Teletune-Client": name}).json()["detail"]["message"].endswith("at most 2.5 rad is allowed")


def test_a_slider_reaches_the_worker_and_the_recorded_torque(server, browser):
    """Kr[2] typed into the slider's box three times (0.5 -> 0.65 -> 0.5 -> 0.65): the REST
    experiment shows each value, and the recorded torque of joint 2 steps by dKr r_2 at the tick
    the worker applied it from ((3.9): tau = ... + K_r r), on top of the smooth change of the
    other terms. The simulated arm has joint friction the law does not model
    (``plant.friction``), so r stays away from 0 (|r_2| has a median of 1.2e-2 rad/s from 2 s
    on) however late a slow page applies the change; with the exact model r decays to 1e-8
    within 4 s. r_2 still crosses zero with the arm's motion: about 1 % of the time it is too
    small for the step to stand clear of the smooth change (a CI run failed so on joint 1,
    whose r is 100 times smaller). So every change must match dKr r_2, and at least one of the
    three must be visible (all three too small: about 1e-6). The changes wait until the run is
    past its first 2.5 s: from 2 s on |r_2| stays below 0.08 rad/s, so a step of 0.15 r_2 stays
    below the rate limit (0.015 N m per tick)."""
    c = server.client
    before = {v["client"] for v in views(server)}
    page = open_page(browser, server)
    name = my_view(server, before)
    eid = start_rest(server, "ch3-emk-nullspace", duration_s=600.0,  # outlives a slow page; stopped below
                     overrides={"gains.Kr": 0.5, "plant.friction": [0.5, 0.5, 0.5]})
    page.get_by_text(eid).wait_for(timeout=30000)
    thumb, box = slider(page, "Kr[2]")
    thumb.wait_for(timeout=10000)
    assert float(thumb.get_attribute("aria-valuenow")) == pytest.approx(0.5)
    # past the start's transient (|r_2| up to 1 rad/s in the first 2 s, where a step of 0.15 r_2
    # would meet the rate limit; a clean-clone run's did): from 2 s on |r_2| stays below 0.08
    wait_for(lambda: (view_of(server, name)["t"] or 0.0) > 2.5, timeout=30, what="the run past 2.5 s")
    changes = []  # (the applied tick, dKr)
    old, last_tick = 0.5, None
    for typed in ("0.65", "0.5", "0.65"):
        box.fill(typed)
        box.press("Enter")
        kr = wait_for(lambda: (lambda k: k if k[1] == pytest.approx(float(typed)) else None)(
            c.get(f"/api/experiments/{eid}").json()["gains"]["Kr"]), what=f"Kr[2] = {typed} in the REST experiment")
        assert kr[0] == kr[2] == 0.5  # the other joints' gains untouched
        tick = wait_for(lambda: (lambda t: t if t is not None and t != last_tick else None)(
            view_of(server, name)["gains_applied_tick"]), what=f"the applied tick of Kr[2] = {typed}")
        wait_for(lambda: (lambda d: len(d.get("tick", ())) and d["tick"][-1] >= tick + 5)(recorded(server, eid, "tick")),
                 what="five recorded ticks after the applied one")
        changes.append((tick, kr[1] - old))
        old, last_tick = kr[1], tick
    c.post(f"/api/experiments/{eid}/stop")
    assert wait_status(c, eid)["status"] == "stopped"
    data = c.get(f"/api/experiments/{eid}/data", params={"format": "json", "signals": "tick,tau,diag.r"}).json()
    cols = data["columns"]
    a = np.array(data["rows"], dtype=float)
    ticks = a[:, cols.index("tick")]
    tau = a[:, cols.index("tau.1")]
    r2 = a[:, cols.index("diag.r.1")]
    # the step over the smooth change, extrapolated across ticks a missed deadline skipped
    g = np.diff(ticks)
    d2 = np.zeros_like(tau)
    d2[2:] = (tau[2:] - tau[1:-1]) - (tau[1:-1] - tau[:-2]) * g[1:] / g[:-1]
    visible, prev_k = [], 1
    for tick, dk in changes:
        k = int(np.searchsorted(ticks, tick))  # the first recorded tick at or after the applied one
        assert ticks[k] >= tick and ticks[k - 1] < tick
        g1, g0 = g[k - 1], g[k - 2]
        step = d2[k]
        # the same difference on the last 60 rows before, each one tick after the two before it:
        # across a gap of g ticks the extrapolation is off by the curvature times g^2 (a loaded
        # clean-clone run failed on a 7e-5 N m "smooth" change, 500 times the usual 1e-7; 30 rows
        # cut out of a passing run's window give 8.4e-5)
        even = np.flatnonzero((np.arange(len(tau)) < k) & (np.arange(len(tau)) > prev_k + 1)  # not the last step
                              & np.r_[False, False, (g[1:] == 1) & (g[:-1] == 1)])
        assert len(even) >= 30, f"only {len(even)} evenly spaced rows before the applied tick"
        smooth = np.abs(d2[even[-60:]]).max()
        visible.append(abs(dk * r2[k]) > 40 * smooth)
        assert abs(tau[k] - tau[k - 1]) < 0.014  # below the rate limit of 0.015 N m per tick
        # A deadline missed right before the applied tick (g1 or g0 > 1, seen in CI) held the old
        # torque in the plant for a tick: the state then differs from the smooth path by about
        # dt * (the torque's change per tick) / M, and the law's feedback (K_r r, J^T e) turns
        # that into a change of tau of about 0.2 % of the step (measured: 5.5357e-05 against
        # 0.5 r = 5.5464e-05 after one missed tick). A relative 1 % covers it; a wrong gain
        # still fails.
        rtol = 0.01 if max(g1, g0) > 1 else 0.0
        np.testing.assert_allclose(step, dk * r2[k], rtol=rtol, atol=3 * smooth * max(g1, g0) ** 2,
                                   err_msg=f"dKr {dk:g} at tick {tick}: tick gaps before the step "
                                           f"{g[k - 5:k + 1]}, smooth {smooth:.3g}")
        prev_k = k
    assert any(visible), f"no step stood clear of the smooth change: dKr r_2 = {[dk * r2[int(np.searchsorted(ticks, t))] for t, dk in changes]}"
    page.close()


def test_start_pause_resume_stop_and_estop_from_the_page(server, browser):
    c = server.client
    page = open_page(browser, server)
    before = {d["id"] for d in c.get("/api/experiments").json()["items"]}
    page.get_by_role("button", name="Start").click()
    eid = wait_for(lambda: next((d["id"] for d in c.get("/api/experiments").json()["items"]
                                 if d["id"] not in before and d["status"] == "running"), None), what="a started run")
    assert c.get(f"/api/experiments/{eid}").json()["scenario_id"] == "ch8-teleop-redundant"
    page.get_by_role("button", name="Pause").click()
    wait_for(lambda: c.get(f"/api/experiments/{eid}").json()["status"] == "paused", what="paused")
    page.get_by_role("button", name="Resume").click()
    wait_for(lambda: c.get(f"/api/experiments/{eid}").json()["status"] == "running", what="running again")
    page.get_by_role("button", name="Stop", exact=True).click()
    assert wait_status(c, eid)["status"] == "stopped"
    page.get_by_role("button", name="Start").click()
    eid2 = wait_for(lambda: next((d["id"] for d in c.get("/api/experiments").json()["items"]
                                  if d["id"] not in before | {eid} and d["status"] == "running"), None),
                    what="a second run")
    page.get_by_role("button", name="EMERGENCY STOP").click()
    assert wait_status(c, eid2)["status"] == "stopped"
    page.close()


def _gizmo_drag(page, server, name, where, axis, dist, moved, turn=None, steps=15):
    """Drag a transform gizmo by its ``axis`` arrow over ``dist`` [m]; ``where(name)`` gives its
    scene position in the page's view ``name``, ``moved(name)`` tells when the server has seen
    the drag, ``turn(name)`` its orientation (w, x, y, z) when it turns (its arrows are its own
    axes then), in ``steps`` pointer moves. Returns the view's name (a new one if the page had to
    be reloaded).

    The arrow is found by projecting it onto the screen from the browser's camera; the pointer
    comes to rest over it before the button goes down. A grab that misses (the camera's last
    report lags, the handle follows the arm) is tried again a little further along the arrow.
    Now and then (1 in 4 module runs here) a freshly loaded page's gizmo takes no drag at
    all: the arrow lights up under the pointer, but no drag starts and nothing reaches the
    server, in every attempt, while the same drag works on the same page layout in the other
    runs (the cause is in the page's event handling under software WebGL, not found). The
    page is then reloaded once, as a user would, and the drag tried again."""
    e = np.zeros(3)
    e[axis] = 1.0
    for reload in (False, True):
        if reload:
            print(f"the gizmo of {name} took no drag in three attempts: reloading the page")
            before = {v["client"] for v in views(server)}
            page.reload()
            page.get_by_role("button", name="Start").wait_for(timeout=30000)
            name = my_view(server, before)
            wait_for(lambda: where(name) is not None and view_of(server, name)["camera"], what="the reloaded page's gizmo")
        # a turning gizmo's rotation arcs meet its arrows where they start (0.08 of 0.12 here):
        # it is grabbed near the arrow's head instead
        for along in ((0.08, 0.06, 0.1) if turn is None else (0.105, 0.11, 0.1)):
            cam = view_of(server, name)["camera"]
            if turn is not None:
                import viser.transforms as tf

                e = tf.SO3(np.asarray(turn(name), float)).as_matrix()[:, axis]
            grab = np.asarray(where(name)) + along * e  # on the arrow (it points along +axis)
            drag(page, project(cam, grab), project(cam, grab + dist * e), steps=steps, settle=0.15)
            deadline = time.monotonic() + 3.0
            while time.monotonic() < deadline:
                if moved(name):
                    return name
                time.sleep(0.1)
    raise AssertionError("six drags of the gizmo, three of them after a reload, did not reach the server")


def held_teleop_page(server, browser):
    """A 600 s ch8 run (stopped at the test's end) with its operator held at the start, shown in a new page with its
    operator handle: (experiment id, page, the page's client name)."""
    eid = start_rest(server, "ch8-teleop-redundant", duration_s=600.0, overrides=HOLD)  # outlives a slow page
    before = {v["client"] for v in views(server)}
    page = open_page(browser, server)
    name = my_view(server, before)
    wait_for(lambda: view_of(server, name)["operator"] and view_of(server, name)["camera"],
             what="the live view with its operator handle, and the page's camera")
    return eid, page, name


def test_a_wall_placed_in_3d_stops_the_panda_above_the_table(server, browser):
    """examples/scenarios/ch8-omni-panda.toml (the Omni teleoperating a meshed Panda in 3D at
    1 kHz; its operator a virtual coupling held at the start): a
    wall added in the page (a 10 cm cube 10 cm below the hand) and dragged by its gizmo 3 cm along the Panda's y, then
    8 cm up, is where GET /walls says (each drag along its own axis), 2 cm below the hand and
    3 cm above the table. The operator handle then pulls the master down: the Panda's hand
    comes down onto the new wall, not the table, and settles on its top pressed in by f/K."""
    import scenarios

    c = server.client
    path = Path(__file__).resolve().parents[1] / "examples" / "scenarios" / "ch8-omni-panda.toml"
    # the example's human damping, 10 N s/m: pressing on the page's soft wall (100 N/m, 1 N s/m),
    # the coupled arms have a slow, lightly damped mode (a 2 s period; the master's coupling and
    # the wall are its only dampers). With 2 N s/m (the example's before) its bounce was still
    # +-1.2 mm 10 s after the drag in one run of six (offline: 2 mm ptp at 15 s); with 10 N s/m
    # it is under 0.7 mm ptp from 8 s on (offline, the same drag)
    sc = scenarios.with_overrides(scenarios.load(str(path)), HOLD)
    assert sc.operator.damping == 10.0
    r = c.post("/api/experiments", json={"scenario": sc.model_dump(mode="json"), "mode": "realtime",
                                         "duration_s": 600.0})
    assert r.status_code == 201, r.text
    eid = r.json()["id"]
    try:
        # an example: on a cold cache its realtime loop compiles first (the built-ins' are precompiled)
        assert c.post(f"/api/experiments/{eid}/start", timeout=600).status_code == 200
        before = {v["client"] for v in views(server)}
        page = open_page(browser, server)
        name = my_view(server, before)
        wait_for(lambda: view_of(server, name)["operator"] and view_of(server, name)["camera"], timeout=120,
                 what="the live view with its operator handle, and the page's camera")
        assert view_of(server, name)["meshes"].get("slave", 0) >= 5  # the Panda drawn with its meshes
        _a_wall_in_3d(server, page, name, eid)
    finally:
        c.post(f"/api/experiments/{eid}/stop")


def _a_wall_in_3d(server, page, name, eid):
    c = server.client
    table = c.get(f"/api/experiments/{eid}/walls").json()["walls"]["table"]
    page.get_by_role("button", name="Add wall").click()
    w0 = wait_for(lambda: c.get(f"/api/experiments/{eid}/walls").json()["walls"].get("wall1"), what="wall1")
    xs0 = np.array(view_of(server, name)["x"][3:])  # the Panda's hand [m]
    np.testing.assert_allclose(np.add(w0["center"], np.array([0.0, 0.0, w0["half"][2]])), xs0 - np.array([0.0, 0.0, 0.1]), atol=0.01)

    def wall1():
        return c.get(f"/api/experiments/{eid}/walls").json()["walls"]["wall1"]

    def still():
        now = wall1()["center"]
        time.sleep(0.3)
        return wall1()["center"] == now

    wait_for(lambda: view_of(server, name)["walls"].get("wall1") is not None, what="the wall's gizmo in the page")
    for axis, dist in ((1, 0.03), (2, 0.08)):  # the Panda's y (no planar wall has it), then up
        w_before = np.array(wall1()["center"])
        name = _gizmo_drag(page, server, name, lambda n: view_of(server, n)["walls"].get("wall1"), axis, dist,
                           lambda n, a=axis, w=w_before: abs(wall1()["center"][a] - w[a]) > 0.5 * dist, steps=4)
        wait_for(still, what="the wall to stay where the drag left it")
        moved = np.array(wall1()["center"]) - w_before
        others = [i for i in range(3) if i != axis]
        assert abs(moved[axis] - dist) < 0.35 * dist and np.abs(moved[others]).max() < 2e-3, (axis, moved)
    w1 = wall1()
    top = w1["center"][2] + w1["half"][2]
    table_top = table["center"][2] + table["half"][2]
    print(f"hand z {xs0[2]:.4f} m, wall1 top {top:.4f} m, table top {table_top:.4f} m")
    assert xs0[2] - 0.04 < top < xs0[2] - 0.005 and top > table_top + 0.015
    # the master 3 cm down (the mapping doubles it: the hand is sent 6 cm down, through wall1's top)
    xm0 = np.array(view_of(server, name)["x"][:3])
    name = _gizmo_drag(page, server, name, lambda n: view_of(server, n)["operator"], 2, -0.03,
                       lambda n: view_of(server, n)["operator_target"] is not None, steps=4)
    t_drag = view_of(server, name)["t"]
    down = xm0[1] - view_of(server, name)["operator_target"][1]  # the Omni's Y is up
    print(f"the master's target {down * 1e3:.1f} mm down")
    assert down > 0.012  # far enough to send the hand through wall1's top (2 cm below it, at scale 2)
    # the slow mode of the coupled arms on the soft wall (see above) has decayed 10 s after the drag
    wait_recorded(server, eid, t_drag + 10.0, what="10 s of the loop after the drag")
    d = recorded(server, eid, "x,f_env", t0=t_drag + 9.0)
    z = d["x.5"]
    print(f"the hand's z over the last second: {z.min():.4f}-{z.max():.4f} m")
    assert np.ptp(z) < 2e-3  # it has settled
    hand = np.array([d[f"x.{i}"][-1] for i in range(3, 6)])
    f_z = d["f_env.2"][-1]
    pen = top - hand[2]
    print(f"the hand at z {hand[2]:.4f} m: {pen * 1e3:.2f} mm into wall1, f_env z {f_z:.4f} N")
    assert hand[2] > table_top + 0.005  # it did not reach the table
    assert hand[2] < xs0[2] - 0.015  # it came down
    assert -1e-3 < pen < 0.015 and f_z > 0.02  # and stopped on wall1's top, pushed back out
    np.testing.assert_allclose(pen, f_z / w1["stiffness"], atol=1e-3)
    page.close()


def test_the_operator_handle_moves_the_master_and_the_slave_follows(server, browser):
    """Dragging the handle sets the virtual coupling's target: the master settles at it (within
    the coupling's compliance) and the slave follows through the mapping (x_E -> 0)."""
    c = server.client
    eid, page, name = held_teleop_page(server, browser)
    x0 = np.array(view_of(server, name)["x"])
    name = _gizmo_drag(page, server, name, lambda n: view_of(server, n)["operator"], 2, -0.03,  # down: the task's Z
                       lambda n: view_of(server, n)["operator_target"] is not None)
    target = np.array(view_of(server, name)["operator_target"])
    assert (c.get(f"/api/experiments/{eid}").json()["lease"] or {}).get("holder") == name, newest_runs()
    # 8 s of the loop's own time after the drag (however slow the host runs this test)
    t_drag = view_of(server, name)["t"]
    wait_recorded(server, eid, t_drag + 8.0, what="8 s of the loop after the drag")
    d = recorded(server, eid, "x,xE_norm", t0=t_drag)
    t = d["t"]
    x = np.c_[[d[f"x.{i}"] for i in range(4)]].T
    dist = np.linalg.norm(x[:, :2] - target, axis=1)
    x1 = x[-1]
    print("distance of the master to the target [m] each second:", np.round(dist[:: int(len(t) / 8) or 1], 4))
    assert np.linalg.norm(x1[:2] - x0[:2]) > 0.01  # the master moved
    # and settles at the dragged target through the soft coupling (2 N/m, 1 N s/m): measured
    # within 0.7 mm of it from 1 s after the drag on
    assert dist[t >= t_drag + 4.0].max() < 5e-3
    assert np.linalg.norm(x1[2:] - x0[2:]) > 0.01  # the slave moved too
    row = c.get(f"/api/experiments/{eid}").json()
    assert row["status"] == "running", newest_runs()
    # the slave follows: the coordination error stays small
    assert d["xE_norm"][t >= t[-1] - 0.5].max() < 0.01
    # closing the lease holder's page: the lease goes, the loop runs on, the slave holds still
    # over the next second of the loop's time
    page.close()
    wait_for(lambda: c.get(f"/api/experiments/{eid}").json()["lease"] is None, what="the lease released")
    t1 = recorded(server, eid, "t")["t"][-1]
    wait_recorded(server, eid, t1 + 1.0, what="a second of the loop after the page closed")
    d = recorded(server, eid, "x", t0=t1)
    xs = np.c_[d["x.2"], d["x.3"]]
    assert c.get(f"/api/experiments/{eid}").json()["status"] == "running", newest_runs()
    assert np.linalg.norm(xs[-1] - xs[0]) < 2e-3


def test_a_second_browser_gets_no_lease_while_the_first_holds_it(server, browser):
    c = server.client
    # long enough for two slow pages on this VM (a clean-clone run's 30 s ended before the checks)
    eid = start_rest(server, "ch3-emk-nullspace", duration_s=120.0, overrides={"gains.Kr": 0.5})
    before = {v["client"] for v in views(server)}
    p1 = open_page(browser, server)
    n1 = my_view(server, before)
    before.add(n1)
    p2 = open_page(browser, server)
    n2 = my_view(server, before)
    wait_for(lambda: any(x.startswith("ks") for x in view_of(server, n1)["sliders"]), what="the first page's sliders")
    _, box = slider(p1, "ks")
    box.fill("2.5")
    box.press("Enter")
    wait_for(lambda: c.get(f"/api/experiments/{eid}").json()["gains"]["ks"] == 2.5, what="the first page's gain")
    assert (c.get(f"/api/experiments/{eid}").json()["lease"] or {}).get("holder") == n1, newest_runs()
    renew = lambda: c.patch(f"/api/experiments/{eid}/gains", json={"ks": 2.5}, headers={"X-Teletune-Client": n1})  # noqa: E731
    assert renew().status_code == 200
    wait_for(lambda: view_of(server, n2)["read_only"], what="the second page read-only")
    thumb2, _ = slider(p2, "ks")
    wait_for(lambda: thumb2.get_attribute("aria-disabled") == "true", what="the disabled slider")
    p2.get_by_text(f"lease: {n1}").wait_for(timeout=5000)
    assert not view_of(server, n1)["read_only"]
    # the REST API refuses the second client too, and nothing changes. The lease ends 10 s after
    # its holder's last command, and on a loaded host the page checks above can take that long
    # (a CI run's PATCH got 200 for an expired lease), so the holder renews it (as n1) here and above
    assert renew().status_code == 200
    r = c.patch(f"/api/experiments/{eid}/gains", json={"ks": 3.0}, headers={"X-Teletune-Client": n2})
    assert r.status_code == 409 and n1 in r.json()["detail"]["message"]
    assert c.get(f"/api/experiments/{eid}").json()["gains"]["ks"] == 2.5
    p1.close()
    wait_for(lambda: not view_of(server, n2)["read_only"], what="the second page writable once the lease is released")
    p2.close()


def test_replay_shows_the_recorded_pose_at_the_chosen_time(server, browser):
    c = server.client
    eid = start_rest(server, "ch3-emk-nullspace", duration_s=2.0, overrides={"gains.Kr": 0.5})
    assert wait_status(c, eid)["status"] == "finished"
    before = {v["client"] for v in views(server)}
    page = open_page(browser, server)
    name = my_view(server, before)
    page.get_by_text("Replay").first.click()
    uuid = page.locator("label").filter(has_text=re.compile("^Finished experiment$")).first.get_attribute("for")
    option = page.get_by_role("option", name=re.compile(eid))

    def listed():  # refreshed, the list offers the finished run (the page may take its time to show it)
        page.get_by_role("button", name="Refresh list").click()
        page.locator(f'[id="{uuid}"]').click()
        try:
            option.wait_for(timeout=2000)
            return True
        except playwright.Error:
            page.keyboard.press("Escape")
            return False

    wait_for(listed, timeout=60, what=f"{eid} in the replay list")
    option.click()
    page.get_by_role("button", name="Load").click()
    wait_for(lambda: view_of(server, name)["mode"] == "replay", what="replay mode")
    _, box = slider(page, "time [s]")
    box.fill("1.25")
    box.press("Enter")
    v = wait_for(lambda: (lambda v: v if v["t"] is not None and abs(v["t"] - 1.25) < 2e-3 else None)(view_of(server, name)),
                 what="the replay cursor at 1.25 s")
    data = c.get(f"/api/experiments/{eid}/data", params={"format": "json", "signals": "t,q"}).json()
    a = np.array(data["rows"], dtype=float)
    i = int(np.searchsorted(a[:, 0], v["t"], side="right") - 1)
    np.testing.assert_allclose(v["q"], a[i, 1:4], atol=1e-12)
    page.close()


def test_the_landing_page_lists_experiments_with_figures_and_links(server, browser):
    c = server.client
    eid = start_rest(server, "ch3-emk-nullspace", duration_s=1.0, overrides={"gains.Kr": 0.5})
    assert wait_status(c, eid)["status"] == "finished"
    page = browser.new_page(viewport=VIEW)
    page.goto(server.url + "/")
    row = page.locator(f'tr[data-id="{eid}"]')
    row.wait_for(timeout=15000)
    assert "finished" in row.inner_text() and "e_final" in row.inner_text()
    img = row.locator("img.fig")
    wait_for(lambda: page.evaluate("(i) => i.complete && i.naturalWidth", img.element_handle()), what="the figure")
    assert page.evaluate("(i) => i.naturalWidth", img.element_handle()) > 300
    href = page.locator("#viser").get_attribute("href")
    assert href == c.get("/api/health").json()["viser_url"]
    assert page.locator('a[href="/docs"]').count() == 1
    csv = c.get(row.locator("a", has_text="csv").get_attribute("href"))
    assert csv.status_code == 200 and csv.text.startswith("t,")
    # a batch: its progress, downloads and one figure per metric
    r = c.post("/api/batches", json={"name": "kr", "scenario": "ch3-emk", "metrics": ["e_final"],
                                     "sweep": {"type": "grid", "params": {"gains.Kr": [0.5, 1.0, 2.0], "duration": [0.2]}}})
    assert r.status_code == 201, r.text
    bid = r.json()["id"]
    wait_for(lambda: c.get(f"/api/batches/{bid}").json()["status"] == "finished", timeout=120, what="the batch")
    brow = page.locator(f'tr[data-batch="{bid}"]')
    wait_for(lambda: brow.count() and "finished" in brow.inner_text(), what="the batch's row")
    assert "3/3" in brow.inner_text() and page.evaluate("(p) => p.value", brow.locator("progress").element_handle()) == 3
    bimg = brow.locator("img.fig")
    src = bimg.get_attribute("src")
    r = c.get(src)
    assert r.status_code == 200 and r.headers["content-type"] == "image/png", (src, r.status_code, r.text[:300])
    bimg.scroll_into_view_if_needed()  # below the experiments: a lazy image loads once it is in view
    wait_for(lambda: page.evaluate("(i) => i.complete && i.naturalWidth", bimg.element_handle()),
             what=f"the batch figure {src} in the page")
    assert page.evaluate("(i) => i.naturalWidth", bimg.element_handle()) > 300
    assert c.get(brow.locator("a", has_text="csv").get_attribute("href")).text.startswith('"index","gains.Kr"')
    # a running experiment has no figure yet, and says so
    eid2 = start_rest(server, "ch3-emk-nullspace", duration_s=30.0)
    r = c.get(f"/api/experiments/{eid2}/figure.png")
    assert r.status_code == 409 and "once it has ended" in r.json()["detail"]["message"]
    page.close()
