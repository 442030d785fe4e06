"""The viser dashboard: the arms in 3D, live gain sliders, walls, mouse teleoperation, plots,
status and replay, one page per browser.

The dashboard computes no control. It sends the same typed commands as the REST API, through
the same :class:`server.lab.Lab` (create, start, pause, stop, e-stop, gains, walls, operator
target, fault reset), and it reads each running experiment's telemetry as the session's
recorder delivers it (:attr:`server.session.Session.on_rows`): a rolling window of
:data:`WINDOW_S` seconds per experiment. The scene shows the newest sample only, at up to
``fps`` (60) frames a second; each frame is one batched update (``client.atomic()``).

Each browser (a viser client) has its own panel and scene, so each watches or replays on its
own. Its commands go out as the lease client ``viser-<client id>``: while another client holds
an experiment's operator lease, this client's controls are read-only and its panel names the
holder. A client that closes its page releases its lease; the loop runs on, and the slave
holds where the operator left it. The e-stop button works for everyone, always.

Gain sliders come from the law's gain schema (:class:`controllers.base.GainSchema`): one slider
per component (``Kr[1]``, ``Kr[2]``, ... for a diagonal gain, ``ks`` for a scalar), its label
starting with the schema name; a gain the schema marks ``log_scale`` moves in log10. A slider
spans the schema's lower bound to the smaller of its upper bound and 10x the value at the
start (so it is fine enough to tune); the REST API takes any value in the schema's range.
Changes go to the worker rate-limited: the newest value at most every
:data:`COMMAND_PERIOD_S`.

Display geometry is in :mod:`server.views`. Replay reads a finished experiment's MCAP
recording.
"""

from __future__ import annotations

import collections
import dataclasses
import sys
import threading
import time
from collections.abc import Callable
from typing import Any

import numpy as np

import scenarios

from . import recording
from .lab import ExperimentRequest, Lab, LabError
from .telemetry import Layout, Reader
from .views import ArmView, Overlay, wall_box, wall_center

#: seconds of telemetry kept per running experiment (traces and plots)
WINDOW_S = 5.0
#: the fastest a client's gain, wall or operator commands go to the worker [s]
COMMAND_PERIOD_S = 0.02
PLOT_POINTS = 250
#: the most of the time the frame loop may be busy
DUTY = 0.35
#: a wall added in the page: a box of this half size [m], stiffness [N/m] and damping [N s/m],
#: its top 10 cm below the slave's end-effector (move it with its gizmo)
NEW_WALL = {"half": 0.05, "stiffness": 100.0, "damping": 1.0}
SPEEDS = ("0.1", "0.25", "0.5", "1", "2", "5", "10")
MASTER_COLOR, SLAVE_COLOR, ARM_COLOR = (90, 140, 230), (230, 120, 60), (60, 110, 210)


def client_name(client_id: int) -> str:
    return f"viser-{client_id}"


class Feed:
    """The newest :data:`WINDOW_S` seconds of one experiment's telemetry (rows as recorded)."""

    def __init__(self, layout: Layout, rate: float, clock_t0_ns: Callable[[], int | None], ring: Any = None):
        self.layout = layout
        self.reader = Reader(ring) if ring is not None else None
        self.cap = max(64, int(WINDOW_S * rate))
        self.buf = np.zeros((self.cap, layout.width))
        self.n = 0
        self.lock = threading.Lock()
        self.clock_t0_ns = clock_t0_ns

    def push(self, rows: np.ndarray) -> None:
        rows = rows[-self.cap:]
        k = len(rows)
        with self.lock:
            i = self.n % self.cap
            first = min(k, self.cap - i)
            self.buf[i:i + first] = rows[:first]
            if k > first:
                self.buf[: k - first] = rows[first:]
            self.n += k

    def window(self) -> np.ndarray:
        with self.lock:
            if self.n <= self.cap:
                return self.buf[: self.n].copy()
            i = self.n % self.cap
            return np.vstack([self.buf[i:], self.buf[:i]])

    def newest(self) -> np.ndarray | None:
        """The newest tick, read from the worker's shared ring itself (the recorder delivers
        rows in blocks of 50 ms; the scene must not wait for them); None once it has closed."""
        if self.reader is not None:
            try:
                return self.reader.latest()
            except (TypeError, AttributeError):  # the ring was closed: the run has ended
                self.reader = None
        return self.latest()

    def latest(self) -> np.ndarray | None:
        with self.lock:
            return None if self.n == 0 else self.buf[(self.n - 1) % self.cap].copy()


class Throttle:
    """Runs the newest of the submitted calls, at most one every ``period`` s, on its own thread,
    so a dragged slider or gizmo never queues commands behind the loop."""

    def __init__(self, period: float, on_error: Callable[[Exception], None]):
        self.period = period
        self.on_error = on_error
        self._pending: dict[str, Callable[[], Any]] = {}
        self._cv = threading.Condition()
        self._stop = False
        self._thread = threading.Thread(target=self._run, name="teletune-dash-cmd", daemon=True)
        self._thread.start()

    def submit(self, key: str, fn: Callable[[], Any]) -> None:
        with self._cv:
            self._pending[key] = fn
            self._cv.notify()

    def _run(self) -> None:
        while True:
            with self._cv:
                while not self._pending and not self._stop:
                    self._cv.wait()
                if self._stop:
                    return
                key = next(iter(self._pending))
                fn = self._pending.pop(key)
            t0 = time.monotonic()
            try:
                fn()
            except Exception as exc:
                self.on_error(exc)
            time.sleep(max(0.0, self.period - (time.monotonic() - t0)))

    def close(self) -> None:
        with self._cv:
            self._stop = True
            self._cv.notify()


@dataclasses.dataclass
class Scene:
    """What one experiment looks like: its arms (views) and how its telemetry maps onto them."""

    kind: str
    layout: Layout
    views: dict[str, ArmView]
    n1: int
    m: int
    overlay: Overlay | None
    law: Any
    robot: Any
    rate: float
    coupling: bool
    #: xi >= ||J_hat||_inf of (5.22)-(5.23), computed once (robust laws)
    xi: float | None = None

    @classmethod
    def of(cls, scenario: dict[str, Any], layout: Layout, rate: float) -> Scene:
        sc = scenarios.parse(scenario)
        built: Any = scenarios.build(sc)
        if sc.kind == "teleop":
            pair = built.teleop.pair
            spread = 0.25
            views = {"master": ArmView(pair.master, (-spread, 0.0, 0.0)), "slave": ArmView(pair.slave, (spread, 0.0, 0.0))}
            overlay = Overlay(views["master"], views["slave"], getattr(built.teleop.law, "mapping", None))
            return cls("teleop", layout, views, pair.n1, pair.master.m, overlay, built.teleop.law, pair, rate,
                       built.teleop.coupling is not None)
        return cls("arm", layout, {"arm": ArmView(built.robot)}, built.robot.n, built.robot.m, None, built.law,
                   built.robot, rate, False)

    def block(self, row: np.ndarray, name: str) -> np.ndarray:
        return row[self.layout.slice(name)]


class Replay:
    """A finished experiment's recording, for the time scrubber."""

    def __init__(self, eid: str, rows: np.ndarray, layout: Layout):
        self.eid, self.rows, self.layout = eid, rows, layout
        self.t = rows[:, layout.index("t")]
        self.cursor = float(self.t[0]) if len(self.t) else 0.0
        self.playing = False
        self.speed = 1.0
        self.last = time.monotonic()

    def advance(self) -> None:
        now = time.monotonic()
        if self.playing:
            self.cursor = min(float(self.t[-1]), self.cursor + (now - self.last) * self.speed)
            if self.cursor >= self.t[-1]:
                self.playing = False
        self.last = now

    def index(self) -> int:
        return int(np.clip(np.searchsorted(self.t, self.cursor, side="right") - 1, 0, len(self.t) - 1))


class Dashboard:
    """See the module docstring. ``api_url`` is the REST server's base URL (for download
    links)."""

    def __init__(self, lab: Lab, host: str = "127.0.0.1", port: int = 8080, api_url: str = "",
                 fps: float = 60.0, plot_hz: float = 30.0):
        import viser

        self.lab = lab
        self.api_url = api_url.rstrip("/")
        self.fps, self.plot_hz = fps, plot_hz
        self.server = viser.ViserServer(host=host, port=port, label="teletune", verbose=False)
        shown = f"[{host}]" if ":" in host else host
        self.url = f"http://{shown}:{self.server.get_port()}"
        self.clients: dict[int, ClientView] = {}
        self.feeds: dict[str, Feed] = {}
        self.scenes: dict[str, Scene] = {}
        self._geo: dict[tuple[int, float, bool], dict[str, np.ndarray]] = {}
        self._lock = threading.RLock()
        self._stop = threading.Event()
        #: (send time, telemetry-to-scene latency) of the frames sent [s], CLOCK_MONOTONIC: from the
        #: wake of the newest tick drawn to the frame's hand-over to viser
        self.latency: collections.deque[tuple[float, float]] = collections.deque(maxlen=20000)
        self.frames = 0
        self.server.on_client_connect(self._connect)
        self.server.on_client_disconnect(self._disconnect)
        self._thread = threading.Thread(target=self._run, name="teletune-dashboard", daemon=True)
        self._thread.start()

    # -- clients ---------------------------------------------------------------------------
    def _connect(self, client: Any) -> None:
        cv = ClientView(self, client)
        with self._lock:
            self.clients[client.client_id] = cv

    def _disconnect(self, client: Any) -> None:
        with self._lock:
            cv = self.clients.pop(client.client_id, None)
        if cv is not None:
            cv.close()

    # -- telemetry -------------------------------------------------------------------------
    def feed(self, eid: str) -> Feed | None:
        """The rolling window of a running realtime experiment (attached on first use)."""
        with self._lock:
            f = self.feeds.get(eid)
            if f is not None:
                return f
            lv = self.lab.live.get(eid)
            s = lv.session if lv is not None else None
            if s is None:
                return None
            f = Feed(s.layout, s.spec.rate, lambda: s.clock_t0_ns, s.handle.ring)
            if len(s.live.buf):
                f.push(np.asarray(s.live.buf))
            s.on_rows.append(f.push)
            self.feeds[eid] = f
            return f

    def scene_of(self, eid: str, layout: Layout, rate: float) -> Scene:
        with self._lock:
            sc = self.scenes.get(eid)
        if sc is None:
            row = self.lab._row(eid)
            sc = Scene.of(row.request["scenario"], layout, rate)
            with self._lock:
                self.scenes[eid] = sc
        return sc

    def active(self) -> str | None:
        """The newest running realtime experiment, if any."""
        with self._lock:
            ids = [eid for eid, lv in self.lab.live.items() if lv.session is not None]
        return ids[-1] if ids else None

    def geometry(self, sc: Scene, row: np.ndarray, overlay: bool) -> dict[str, np.ndarray]:
        """The scene points of every arm of ``sc`` at telemetry ``row``, computed once per tick
        for all the clients that draw it."""
        key = (id(sc), float(row[sc.layout.index("t")]), overlay)
        with self._lock:
            hit = self._geo.get(key)
        if hit is not None:
            return hit
        q = sc.block(row, "q")
        out = {}
        for name, view in sc.views.items():
            if name == "arm":
                out[name] = view.points(q)
            elif name == "master":
                ov = sc.overlay
                out[name] = ov.points(q[: sc.n1]) if overlay and ov is not None else view.points(q[: sc.n1])
            else:
                out[name] = view.points(q[sc.n1:])
        with self._lock:
            if len(self._geo) > 64:
                self._geo.clear()
            self._geo[key] = out
        return out

    def _run(self) -> None:
        """The frame loop: at most ``fps`` a second, and never busier than :data:`DUTY` of the
        time (the frames of several browsers must leave the interpreter to viser's sender, the
        API and the recorder): with many clients, each gets fewer frames, never late ones."""
        period = 1.0 / self.fps
        next_t = time.monotonic()
        last_plot = last_slow = 0.0
        while not self._stop.is_set():
            t0 = time.monotonic()
            plots = t0 - last_plot >= 1.0 / self.plot_hz
            slow = t0 - last_slow >= 0.25
            last_plot = t0 if plots else last_plot
            last_slow = t0 if slow else last_slow
            with self._lock:
                clients = list(self.clients.values())
                for eid in [e for e in self.feeds if e not in self.lab.live or self.lab.live[e].session is None]:
                    self.feeds.pop(eid, None)
            for cv in clients:
                try:
                    cv.frame(plots, slow)
                except Exception:  # one client's failure must not stop the others' frames
                    import traceback

                    traceback.print_exc()
            now = time.monotonic()
            next_t = max(next_t + period, now + (now - t0) * (1.0 / DUTY - 1.0))
            self._stop.wait(max(0.0, next_t - now))

    def stats(self, since_s: float | None = None) -> dict[str, Any]:
        """Clients, frames and the telemetry-to-scene latency [ms] of the frames sent since
        ``since_s`` (CLOCK_MONOTONIC [s]; default all kept)."""
        lat = np.array([lt for t, lt in list(self.latency) if since_s is None or t >= since_s]) * 1e3
        with self._lock:
            views = [cv.describe() for cv in self.clients.values()]
        return {"url": self.url, "clients": len(self.clients), "frames": self.frames, "views": views,
                "latency_p50_ms": float(np.percentile(lat, 50)) if len(lat) else None,
                "latency_p95_ms": float(np.percentile(lat, 95)) if len(lat) else None}

    def close(self) -> None:
        self._stop.set()
        self._thread.join(2)
        for cv in list(self.clients.values()):
            cv.close()
        self.server.stop()


def _fmt(x: float) -> str:
    return f"{x:.4g}"


class ClientView:
    """One browser's panel and scene (see the module docstring)."""

    def __init__(self, dash: Dashboard, client: Any):
        self.dash, self.client, self.lab = dash, client, dash.lab
        self.name = client_name(client.client_id)
        self.throttle = Throttle(COMMAND_PERIOD_S, self._error)
        self.eid: str | None = None
        self.scene: Scene | None = None
        self.replay: Replay | None = None
        self.read_only = False
        self.gain_handles: list[tuple[str, int, bool, Any]] = []
        self.wall_handles: dict[str, dict[str, Any]] = {}
        self.scene_handles: dict[str, Any] = {}
        self.plots: dict[str, tuple[Any, Callable[[np.ndarray], list[np.ndarray]]]] = {}
        #: the end-effector's and the desired point's paths over the last 300 frames (scene, [m])
        self.trace: collections.deque[np.ndarray] = collections.deque(maxlen=300)
        self.desired_trace: collections.deque[np.ndarray] = collections.deque(maxlen=300)
        self._suppress = False
        self.shown: tuple[float, list[float], list[float]] | None = None
        self.last_target: list[float] | None = None
        self._operator_grabbed = False
        self._operator_moved_at = 0.0
        #: the tick from which the worker applied this client's last gain change
        self.last_applied_tick: int | None = None
        self.last_applied_s: float | None = None
        #: when the slider's update reached this server (CLOCK_MONOTONIC [s])
        self.last_received_s: float | None = None
        self._build_panel()
        client.scene.add_grid("/grid", width=1.0, height=1.0, cell_size=0.05, section_size=0.25, plane="xy",
                              position=(0.0, 0.0, -0.3))
        client.camera.position = (0.0, -0.9, 0.2)
        client.camera.look_at = (0.0, 0.0, 0.0)

    # -- the panel -------------------------------------------------------------------------
    def _build_panel(self) -> None:
        gui = self.client.gui
        self.estop = gui.add_button("EMERGENCY STOP", color="red", icon=None, hint="stops every realtime experiment now")
        self.estop.on_click(lambda _: self._do(self._estop))
        self.status_md = gui.add_markdown("connecting ...")
        with gui.add_folder("Experiment"):
            ids = scenarios.available() + [s for s in self.lab.store.scenario_ids() if s not in scenarios.available()]
            self.scenario_dd = gui.add_dropdown("Scenario", ids, initial_value="ch8-teleop-redundant" if
                                                "ch8-teleop-redundant" in ids else ids[0])
            from robots import available_robots

            self.robot_dd = gui.add_dropdown("Robot", ["(scenario's)"] + [r for r in available_robots() if r != "urdf:PATH"],
                                             hint="an arm scenario's robot; the law's sizes follow it")
            from controllers import LAWS

            self.law_dd = gui.add_dropdown("Law", ["(scenario's)"] + [n for n in LAWS if n != "ch7-passive-decomposition"],
                                           hint="an arm scenario's law, with its default gains (a law that does not "
                                                "fit the robot or sub-tasks is refused with the reason)")
            self.device_dd = gui.add_dropdown("Device", ["sim", "omni"])
            self.duration = gui.add_number("Duration [s] (0: until stopped)", 0.0, min=0.0, max=7 * 86400.0, step=1.0)
            self.start_b = gui.add_button("Start", color="green")
            self.pause_b = gui.add_button("Pause")
            self.resume_b = gui.add_button("Resume")
            self.stop_b = gui.add_button("Stop")
            self.reset_b = gui.add_button("Reset fault")
        self.start_b.on_click(lambda _: self._do(self._start))
        self.pause_b.on_click(lambda _: self._do(lambda: self._lab_call(self.lab.pause)))
        self.resume_b.on_click(lambda _: self._do(lambda: self._lab_call(self.lab.resume)))
        self.stop_b.on_click(lambda _: self._do(lambda: self.eid and self.lab.stop(self.eid)))
        self.reset_b.on_click(lambda _: self._do(lambda: self._lab_call(self.lab.reset_fault)))
        self.gains_folder = gui.add_folder("Gains")
        with self.gains_folder:
            self.gains_md = gui.add_markdown("no running experiment")
        self.cond_folder = gui.add_folder("Stability conditions")
        with self.cond_folder:
            self.cond_html = gui.add_html("")
        self.walls_folder = gui.add_folder("Walls", visible=False)
        with self.walls_folder:
            self.wall_dd = gui.add_dropdown("Wall", ["(none)"])
            self.wall_add = gui.add_button("Add wall")
            self.wall_remove = gui.add_button("Remove wall")
            self.wall_k = gui.add_slider("stiffness [N/m]", 0.0, 2000.0, 1.0, 100.0)
            self.wall_b = gui.add_slider("damping [N s/m]", 0.0, 50.0, 0.1, 1.0)
            self.wall_size = gui.add_slider("half size [m]", 0.01, 0.5, 0.005, 0.1)
            self.wall_md = gui.add_markdown("")
        self.wall_add.on_click(lambda _: self._do(self._add_wall))
        self.wall_remove.on_click(lambda _: self._do(self._remove_wall))
        for h in (self.wall_k, self.wall_b, self.wall_size):
            h.on_update(lambda _: self._wall_fields())
        with gui.add_folder("View"):
            self.overlay_cb = gui.add_checkbox("Overlay through the mapping", False)
            self.operator_cb = gui.add_checkbox("Operator drag handle", True,
                                                hint="drag it to move the master through the virtual coupling")
        self.overlay_cb.on_update(lambda _: self._rebuild())
        self.operator_cb.on_update(lambda _: self._rebuild())
        self.plots_folder = gui.add_folder("Plots")
        with gui.add_folder("Replay", expand_by_default=False):
            self.replay_dd = gui.add_dropdown("Finished experiment", ["(none)"])
            self.replay_refresh = gui.add_button("Refresh list")
            self.replay_load = gui.add_button("Load")
            self.replay_t = gui.add_slider("time [s]", 0.0, 1.0, 0.001, 0.0)
            self.replay_play = gui.add_button("Play / pause")
            self.replay_speed = gui.add_dropdown("speed", SPEEDS, initial_value="1")
            self.replay_live = gui.add_button("Back to live")
        self.replay_refresh.on_click(lambda _: self._do(self._replay_list))
        self.replay_load.on_click(lambda _: self._do(self._replay_open))
        self.replay_play.on_click(lambda _: self._replay_toggle())
        self.replay_live.on_click(lambda _: self._replay_close())
        self.replay_t.on_update(lambda _: self._replay_seek())
        self.replay_speed.on_update(lambda _: self._replay_speed())
        self._replay_list()

    # -- commands --------------------------------------------------------------------------
    def _error(self, exc: Exception) -> None:
        msg = str(exc) if isinstance(exc, LabError) else f"{type(exc).__name__}: {exc}"
        print(f"teletune dashboard: {self.name}: {msg}", file=sys.stderr, flush=True)
        try:
            self.client.add_notification(title="teletune", body=msg, color="red", auto_close_seconds=6.0)
        except Exception:
            pass

    def _do(self, fn: Callable[[], Any]) -> None:
        try:
            fn()
        except Exception as exc:
            self._error(exc)

    def _lab_call(self, fn: Callable[..., Any]) -> Any:
        if self.eid is None:
            raise LabError("no running experiment")
        return fn(self.eid, client=self.name)

    def _estop(self) -> None:
        stopped = self.lab.estop()
        self.client.add_notification(title="E-stop", body=f"stopped {len(stopped)} experiment(s)", color="yellow",
                                     auto_close_seconds=4.0)

    def _start(self) -> None:
        overrides: dict[str, Any] = {}
        if self.robot_dd.value != "(scenario's)":
            overrides["robot"] = self.robot_dd.value
        if self.law_dd.value != "(scenario's)":
            overrides["law"] = {"type": self.law_dd.value}
            overrides["gains"] = {}
        dur = float(self.duration.value)
        req = ExperimentRequest(scenario=self.scenario_dd.value, mode="realtime", device=self.device_dd.value,
                                duration_s=dur if dur > 0 else None, overrides=overrides)
        d = self.lab.create(req)
        self.lab.start(d["id"])
        self._replay_close()
        self.watch(d["id"])

    # -- which experiment ------------------------------------------------------------------
    def watch(self, eid: str | None) -> None:
        if eid == self.eid and (eid is None or self.scene is not None):
            return
        self.eid = eid
        self.scene = None
        self.trace.clear()
        self.desired_trace.clear()
        if eid is not None:
            feed = self.dash.feed(eid)
            if feed is None:
                return
            lv = self.lab.live.get(eid)
            self.scene = self.dash.scene_of(eid, feed.layout, lv.session.spec.rate if lv and lv.session else 1000.0)
            self._frame_camera(self.scene)
        self._rebuild()

    def _frame_camera(self, sc: Scene) -> None:
        """Look at the arms from the front (the scene's -y side), far enough to see them all."""
        center = np.mean([v.place.b for v in sc.views.values()], axis=0)
        d = 0.75 if sc.kind == "arm" else 1.05
        self.client.camera.look_at = tuple(center)
        self.client.camera.position = tuple(center + np.array([0.0, -d, 0.2 * d]))

    def _rebuild(self) -> None:
        """The scene objects, gain sliders, walls and plots for the watched experiment."""
        sc = self.replay_scene() if self.replay is not None else self.scene
        cs = self.client.scene
        self._operator_grabbed = False
        with self.client.atomic():
            for h in self.scene_handles.values():
                h.remove()
            self.scene_handles.clear()
            for w in self.wall_handles.values():
                for h in w.values():
                    h.remove()
            self.wall_handles.clear()
            if sc is None:
                self._gains(None)
                return
            for name in sc.views:
                color = {"master": MASTER_COLOR, "slave": SLAVE_COLOR}.get(name, ARM_COLOR)
                if name == "master" and self.overlay_cb.value and sc.overlay is not None:
                    color = (150, 170, 240)
                self.scene_handles[f"{name}/links"] = cs.add_line_segments(
                    f"/{name}/links", np.zeros((1, 2, 3)), color, thickness=0.012)
                self.scene_handles[f"{name}/joints"] = cs.add_point_cloud(
                    f"/{name}/joints", np.zeros((1, 3)), (40, 40, 40), point_size=0.02, point_shape="circle")
            self.scene_handles["trace"] = cs.add_line_segments("/trace/ee", np.zeros((1, 2, 3)), (20, 160, 80),
                                                               thickness=0.005)
            if sc.kind == "arm":
                self.scene_handles["desired_path"] = cs.add_line_segments(
                    "/trace/desired_path", np.zeros((1, 2, 3)), (220, 60, 60), thickness=0.003)
                self.scene_handles["desired"] = cs.add_point_cloud("/trace/desired", np.zeros((1, 3)), (220, 30, 30),
                                                                   point_size=0.015, point_shape="diamond")
            else:
                self.scene_handles["f_env"] = cs.add_line_segments("/force/env", np.zeros((1, 2, 3)), (220, 30, 30),
                                                                   thickness=0.006)
                self.scene_handles["f_op"] = cs.add_line_segments("/force/op", np.zeros((1, 2, 3)), (30, 120, 220),
                                                                  thickness=0.006)
                if sc.coupling and self.operator_cb.value and self.replay is None:
                    view = sc.views["master"]
                    g = cs.add_transform_controls("/operator", scale=0.12, disable_rotations=True,
                                                  active_axes=view.plane_axes(), depth_test=False)
                    self.scene_handles["operator"] = g
                    g.on_update(lambda _h: self._operator_moved())
        self._gains(sc if self.replay is None else None)
        self._plots(sc)
        self._walls_changed()

    # -- gains -----------------------------------------------------------------------------
    def _gains(self, sc: Scene | None) -> None:
        for _n, _i, _log, h in self.gain_handles:
            h.remove()
        self.gain_handles.clear()
        if sc is None or self.eid is None:
            self.gains_md.content = "no running experiment" if self.replay is None else "replaying"
            return
        lv = self.lab.live.get(self.eid)
        if lv is None:
            return
        schema = lv.schema
        self.gains_md.content = f"**{schema.law}** (the sliders act live; units in each label)"
        with self.gains_folder:
            for spec in schema.specs:
                if spec.name not in lv.gains:
                    continue
                vals = np.atleast_1d(np.asarray(lv.gains[spec.name], float))
                for i, v in enumerate(vals):
                    label = spec.name if len(vals) == 1 and schema.sizes[spec.name] == 1 else f"{spec.name}[{i + 1}]"
                    if spec.log_scale:
                        lo = np.log10(max(spec.lo, 1e-12))
                        hi = np.log10(spec.hi)
                        x0 = float(np.clip(np.log10(max(v, 10 ** lo)), lo, hi))
                        h = self.client.gui.add_slider(f"{label} log10 {spec.unit}".rstrip(), float(lo), float(hi),
                                                       (hi - lo) / 400, x0, hint=f"{spec.description} {spec.equation}")
                    else:
                        hi = float(min(spec.hi, max(10.0 * v, 1e-3 + spec.lo, 1.0 if v == 0 else 0.0)))
                        step = (hi - spec.lo) / 1000.0
                        h = self.client.gui.add_slider(f"{label} {spec.unit}".rstrip(), float(spec.lo), hi, step,
                                                       float(np.clip(v, spec.lo, hi)),
                                                       hint=f"{spec.description} {spec.equation}; allowed "
                                                            f"[{spec.lo:g}, {spec.hi:g}]")
                    h.on_update(lambda _e, n=spec.name: self._gain_moved(n))
                    self.gain_handles.append((spec.name, i, spec.log_scale, h))

    def _gain_moved(self, name: str) -> None:
        if self._suppress or self.eid is None:
            return
        vals = [(10 ** h.value if log else h.value) for n, _i, log, h in self.gain_handles if n == name]
        value: Any = vals[0] if len(vals) == 1 else vals
        eid = self.eid
        received = time.monotonic()

        def send() -> None:
            r = self.lab.set_gains(eid, {name: value}, client=self.name)
            self.last_applied_tick = r["applied_tick"]
            self.last_received_s = received
            rate = self.scene.rate if self.scene is not None else 1000.0
            if r.get("clock_t0_s") is not None:  # the applied tick's deadline on CLOCK_MONOTONIC [s]
                self.last_applied_s = r["clock_t0_s"] + r["applied_tick"] / rate

        self.throttle.submit(f"gain:{name}", send)

    # -- walls -----------------------------------------------------------------------------
    def _walls(self) -> dict[str, dict[str, Any]]:
        if self.replay is not None or self.eid is None:
            return {}
        lv = self.lab.live.get(self.eid)
        return dict(lv.walls) if lv is not None else {}

    def _walls_changed(self) -> None:
        sc = self.scene
        walls = self._walls()
        is_teleop = sc is not None and sc.kind == "teleop" and self.replay is None
        self.walls_folder.visible = is_teleop
        if not is_teleop or sc is None:
            return
        names = list(walls)
        self.wall_dd.options = names or ["(none)"]
        if self.wall_dd.value not in names and names:
            self.wall_dd.value = names[0]
        cs = self.client.scene
        view = sc.views["slave"]
        for name in [n for n in self.wall_handles if n not in walls]:
            for h in self.wall_handles.pop(name).values():
                h.remove()
        for name, w in walls.items():
            geo = wall_box(w, view)
            hs = self.wall_handles.get(name)
            if hs is None:
                box = cs.add_box(f"/walls/{name}", color=(200, 60, 60), dimensions=tuple(geo["dimensions"]),
                                 position=tuple(geo["position"]), wxyz=tuple(geo["wxyz"]), opacity=0.35)
                gz = cs.add_transform_controls(f"/wall_gizmo/{name}", scale=0.1, disable_rotations=True,
                                               active_axes=view.plane_axes(), position=tuple(view.task_to_scene(np.asarray(wall_center(w)))),
                                               depth_test=False)
                gz.on_update(lambda _h, n=name: self._wall_moved(n))
                self.wall_handles[name] = {"box": box, "gizmo": gz}
            else:
                hs["box"].position = tuple(geo["position"])
                hs["box"].dimensions = tuple(geo["dimensions"])
                hs["box"].wxyz = tuple(geo["wxyz"])
        self._wall_panel()

    def _wall_panel(self) -> None:
        walls = self._walls()
        w = walls.get(self.wall_dd.value)
        if w is None or self.scene is None:
            self.wall_md.content = "no walls"
            return
        self._suppress = True
        try:
            self.wall_k.value = float(np.clip(w["stiffness"], self.wall_k.min, self.wall_k.max))
            self.wall_b.value = float(np.clip(w["damping"], self.wall_b.min, self.wall_b.max))
            if w["type"] == "box":
                self.wall_size.value = float(np.clip(max(w["half"]), self.wall_size.min, self.wall_size.max))
        finally:
            self._suppress = False
        b = _device_damping(self.scene)
        need = w["stiffness"] / (2.0 * self.scene.rate) + abs(w["damping"])
        ok = b > need
        self.wall_md.content = (f"**{self.wall_dd.value}**: {'passive' if ok else '**not passive at this rate**'} "
                                f"(Colgate: needs device damping b > K T/2 + |B| = {need:.3g} N s/m; the slave has "
                                f"{b:.3g})")

    def _put_walls(self, walls: dict[str, dict[str, Any]]) -> None:
        eid = self.eid
        if eid is None:
            return
        def put() -> None:
            self.lab.put_walls(eid, walls, client=self.name)
            self._walls_changed()

        self.throttle.submit("walls", put)

    def _add_wall(self) -> None:
        sc = self.scene
        if sc is None or sc.kind != "teleop" or self.eid is None:
            raise LabError("walls apply to a running teleoperation experiment")
        walls = self._walls()
        feed = self.dash.feed(self.eid)
        row = feed.latest() if feed is not None else None
        m = sc.m
        xs = row[sc.layout.slice("x")][m:] if row is not None else np.zeros(m)
        k = 1
        while f"wall{k}" in walls:
            k += 1
        center = xs + np.r_[np.zeros(m - 1), -0.15]
        walls[f"wall{k}"] = {"type": "box", "center": center.tolist(), "half": [NEW_WALL["half"]] * m,
                             "stiffness": NEW_WALL["stiffness"], "damping": NEW_WALL["damping"]}
        self.lab.put_walls(self.eid, walls, client=self.name)
        self.wall_dd.options = list(walls)
        self.wall_dd.value = f"wall{k}"
        self._walls_changed()

    def _remove_wall(self) -> None:
        walls = self._walls()
        if self.wall_dd.value in walls and self.eid is not None:
            walls.pop(self.wall_dd.value)
            self.lab.put_walls(self.eid, walls, client=self.name)
            self._walls_changed()

    def _wall_fields(self) -> None:
        if self._suppress:
            return
        walls = self._walls()
        w = walls.get(self.wall_dd.value)
        if w is None:
            return
        w = dict(w, stiffness=float(self.wall_k.value), damping=float(self.wall_b.value))
        if w["type"] == "box":
            w["half"] = [float(self.wall_size.value)] * len(w["half"])
        walls[self.wall_dd.value] = w
        self._put_walls(walls)

    def _wall_moved(self, name: str) -> None:
        walls = self._walls()
        if name not in walls or self.scene is None:
            return
        g = self.wall_handles[name]["gizmo"]
        x = self.scene.views["slave"].scene_to_task(np.asarray(g.position, float))
        key = "center" if walls[name]["type"] == "box" else "point"
        walls[name] = dict(walls[name], **{key: [float(v) for v in x]})
        self._put_walls(walls)

    # -- the operator ----------------------------------------------------------------------
    def _operator_moved(self) -> None:
        sc, eid = self.scene, self.eid
        g = self.scene_handles.get("operator")
        if sc is None or eid is None or g is None or self._suppress:
            return
        self._operator_grabbed = True
        p = np.asarray(g.position, float)
        if self.overlay_cb.value and sc.overlay is not None:
            xs = sc.views["slave"].scene_to_task(p)
            x = sc.overlay.R.T @ (xs - sc.overlay.off) / sc.overlay.s
        else:
            x = sc.views["master"].scene_to_task(p)
        target = tuple(float(v) for v in x)

        def send() -> None:
            self.lab.operator(eid, target, client=self.name)
            self.last_target = list(target)

        self.throttle.submit("operator", send)

    # -- replay ----------------------------------------------------------------------------
    def _replay_list(self) -> None:
        page = self.lab.page(status=["finished", "stopped", "failed"], limit=50)
        ids = [f"{d['id']} {d['scenario_id']} ({d['status']})" for d in page["items"] if d.get("mode") == "realtime"
               or d.get("recording")]
        self.replay_dd.options = ids or ["(none)"]

    def _replay_open(self) -> None:
        choice = self.replay_dd.value
        if not choice or choice == "(none)":
            raise LabError("no finished experiment chosen")
        eid = choice.split()[0]
        path = self.lab.folder(eid) / "recording.mcap"
        if not path.exists():
            raise LabError(f"experiment {eid} has no recording")
        info = recording.info(path)
        rows = recording.read_all(path)
        if not len(rows):
            raise LabError(f"experiment {eid}'s recording is empty")
        self.replay = Replay(eid, rows, info.layout)
        row = self.lab._row(eid)
        self._replay_scene = Scene.of(row.request["scenario"], info.layout, row.rate_hz or 1000.0)
        self._suppress = True
        try:
            self.replay_t.min, self.replay_t.max = float(self.replay.t[0]), float(self.replay.t[-1])
            self.replay_t.step = max(1e-3, float(self.replay.t[-1] - self.replay.t[0]) / 1000)
            self.replay_t.value = float(self.replay.t[0])
        finally:
            self._suppress = False
        self.scene = self._replay_scene
        self._rebuild()

    def replay_scene(self) -> Scene | None:
        return getattr(self, "_replay_scene", None) if self.replay is not None else None

    def _replay_toggle(self) -> None:
        if self.replay is not None:
            self.replay.playing = not self.replay.playing
            self.replay.last = time.monotonic()

    def _replay_seek(self) -> None:
        if self.replay is not None and not self._suppress:
            self.replay.cursor = float(self.replay_t.value)

    def _replay_speed(self) -> None:
        if self.replay is not None:
            self.replay.speed = float(self.replay_speed.value)

    def _replay_close(self) -> None:
        if self.replay is not None:
            self.replay = None
            self.scene = None
            self.eid = None

    # -- plots -----------------------------------------------------------------------------
    def _plots(self, sc: Scene | None) -> None:
        from viser import uplot

        for h, _fn in self.plots.values():
            h.remove()
        self.plots.clear()
        if sc is None:
            return
        with self.plots_folder:
            for title, labels, fn in plot_specs(sc):
                series = [uplot.Series(label="t [s]")] + [
                    uplot.Series(label=lab, stroke=_PALETTE[i % len(_PALETTE)], width=1.5) for i, lab in enumerate(labels)]
                data = tuple([np.zeros(2)] * (len(labels) + 1))
                h = self.client.gui.add_uplot(data, tuple(series), title=title, aspect=2.0,
                                              scales={"x": uplot.Scale(time=False, auto=True), "y": uplot.Scale(auto=True)})
                self.plots[title] = (h, fn)

    # -- frames ----------------------------------------------------------------------------
    def frame(self, plots: bool, slow: bool) -> None:
        if self.replay is None:
            if self.eid is None or self.eid not in self.lab.live or self.lab.live[self.eid].session is None:
                nxt = self.dash.active()
                if nxt != self.eid:
                    self.watch(nxt)
            elif self.scene is None:
                self.watch(self.eid)
        sc = self.scene
        if sc is None:
            if slow:
                self._status(None, None)
            return
        if self.replay is not None:
            self.replay.advance()
            win = self.replay.rows[max(0, self.replay.index() - int(WINDOW_S * sc.rate)): self.replay.index() + 1]
            if self.replay.playing:
                self._suppress = True
                try:
                    self.replay_t.value = float(self.replay.cursor)
                finally:
                    self._suppress = False
            t0_ns = None
        else:
            feed = self.dash.feed(self.eid) if self.eid else None
            if feed is None:
                return
            t0_ns = feed.clock_t0_ns()
            newest = feed.newest()
            if plots or slow:  # the window (a copy of seconds of rows) only when it is drawn
                win = feed.window()
                if newest is not None:
                    win = np.vstack([win, newest[None]]) if len(win) else newest[None]
            else:
                win = newest[None] if newest is not None else np.zeros((0, feed.layout.width))
        if not len(win):
            return
        row = win[-1]
        self.shown = (float(row[sc.layout.index("t")]), [float(v) for v in sc.block(row, "q")],
                      [float(v) for v in sc.block(row, "x")])
        with self.client.atomic():
            self._draw(sc, row)
            if plots:
                self._draw_plots(sc, win)
        if t0_ns is not None:
            now = time.monotonic()
            self.dash.latency.append((now, now - (t0_ns * 1e-9 + row[sc.layout.index("wall")])))
        self.dash.frames += 1
        if slow:
            self._status(sc, win)

    def _draw(self, sc: Scene, row: np.ndarray) -> None:
        x = sc.block(row, "x")
        ov = sc.overlay if self.overlay_cb.value else None
        tip = None
        geo = self.dash.geometry(sc, row, ov is not None)
        for name in sc.views:
            pts = geo[name]
            if name == "slave":
                tip = pts[-1]
            h = self.scene_handles.get(f"{name}/links")
            if h is not None and len(pts) > 1:
                h.points = np.stack([pts[:-1], pts[1:]], axis=1).astype(np.float32)
                self.scene_handles[f"{name}/joints"].points = pts.astype(np.float32)
            if name == "arm":
                tip = pts[-1]
        if tip is not None:
            self.trace.append(tip)
            if len(self.trace) > 1:
                tr = np.array(self.trace)
                self.scene_handles["trace"].points = np.stack([tr[:-1], tr[1:]], axis=1).astype(np.float32)
        if sc.kind == "arm" and "diag.e" in sc.layout:
            xd = x + sc.block(row, "diag.e")
            pd = sc.views["arm"].task_to_scene(xd)
            self.scene_handles["desired"].points = pd[None].astype(np.float32)
            self.desired_trace.append(pd)
            if len(self.desired_trace) > 1:
                tr = np.array(self.desired_trace)
                self.scene_handles["desired_path"].points = np.stack([tr[:-1], tr[1:]], axis=1).astype(np.float32)
        elif sc.kind == "teleop":
            m = sc.m
            slave, master = sc.views["slave"], sc.views["master"]
            xs_scene = slave.task_to_scene(x[m:])
            f_env = slave.vector_to_scene(sc.block(row, "f_env"))
            self.scene_handles["f_env"].points = np.array([[xs_scene, xs_scene + 0.05 * f_env]], np.float32)
            xm_scene = ov.task_to_scene(x[:m]) if ov is not None else master.task_to_scene(x[:m])
            f_op = master.vector_to_scene(sc.block(row, "f_op"))
            self.scene_handles["f_op"].points = np.array([[xm_scene, xm_scene + 0.05 * f_op]], np.float32)
            g = self.scene_handles.get("operator")
            now = time.monotonic()
            if (g is not None and not self._operator_grabbed and now - self._operator_moved_at > 0.2
                    and np.linalg.norm(np.asarray(g.position) - xm_scene) > 2e-3):
                # the handle rides on the master's end-effector (at 5 Hz, when it has moved) until
                # it is first dragged; from then on it is the coupling's target and stays put
                self._operator_moved_at = now
                g.position = tuple(xm_scene)

    def _draw_plots(self, sc: Scene, win: np.ndarray) -> None:
        if len(win) < 3:
            return
        step = max(1, len(win) // PLOT_POINTS)
        w = win[::step]
        t = w[:, sc.layout.index("t")]
        for h, fn in self.plots.values():
            h.data = (t, *[np.nan_to_num(v) for v in fn(w)])

    def _status(self, sc: Scene | None, win: np.ndarray | None) -> None:
        eid = self.replay.eid if self.replay is not None else self.eid
        if eid is None:
            self.status_md.content = "**idle**: no running experiment. Pick a scenario and press Start."
            self._set_read_only(False)
            return
        d = self.lab.describe_live(eid) or self.lab.describe(eid)
        lines = [f"**{d['scenario_id']}** `{eid}`: **{d['status']}**" + (" (replay)" if self.replay is not None else "")]
        if sc is not None and win is not None and len(win) > 1 and self.replay is None:
            L = sc.layout
            t = win[:, L.index("t")]
            rate = (len(t) - 1) / max(t[-1] - t[0], 1e-9)
            missed = int(win[-1, L.index("missed")])
            lines.append(f"loop {rate:.0f} Hz, missed {missed}, compute {win[-1, L.index('compute_us')]:.0f} us")
        faults = d.get("faults") or []
        if faults:
            lines.append("faults: " + ", ".join(f["fault"] for f in faults))
        lease = d.get("lease")
        holder = lease["holder"] if lease else None
        if holder is not None:
            lines.append(f"lease: **{'you' if holder == self.name else holder}**")
        rec = "recording" if d["status"] in ("running", "paused") else "recorded"
        base = self.dash.api_url
        lines.append(f"{rec}: " + " ".join(f"[{f}]({base}/api/experiments/{eid}/data?format={f})"
                                           for f in ("mcap", "csv", "parquet", "mat")))
        self.status_md.content = "  \n".join(lines)
        self._set_read_only(holder is not None and holder != self.name)
        if sc is not None and self.replay is None and win is not None:
            self._conditions(sc, win[-1])
            self._walls_changed_if_needed()

    def _walls_changed_if_needed(self) -> None:
        walls = self._walls()
        if set(walls) != set(self.wall_handles):
            self._walls_changed()

    def _set_read_only(self, ro: bool) -> None:
        if ro == self.read_only:
            return
        self.read_only = ro
        for _n, _i, _log, h in self.gain_handles:
            h.disabled = ro
        for h in (self.pause_b, self.resume_b, self.reset_b, self.wall_add, self.wall_remove, self.wall_k, self.wall_b,
                  self.wall_size):
            h.disabled = ro
        g = self.scene_handles.get("operator")
        if g is not None:
            g.visible = not ro

    def _conditions(self, sc: Scene, row: np.ndarray) -> None:
        lv = self.lab.live.get(self.eid) if self.eid else None
        if lv is None:
            return
        items = conditions(sc, lv.gains, row, lv.walls)
        html = "".join(
            f'<div style="color:{"#1a7f37" if ok else "#cf222e"};font-size:0.85em;margin:2px 0">'
            f'{"✓" if ok else "⚠"} <b>{eq}</b> {text}</div>' for eq, ok, text in items)
        self.cond_html.content = html or "<i>no live conditions for this law</i>"

    def describe(self) -> dict[str, Any]:
        """What this client shows: its lease name, the experiment, live or replay, the time and
        joints of the drawn sample, and its camera (for tests and support)."""
        cam = self.client.camera
        t, q, x = self.shown if self.shown is not None else (None, None, None)
        return {"client": self.name, "experiment": self.replay.eid if self.replay is not None else self.eid,
                "mode": "replay" if self.replay is not None else "live", "t": t, "q": q, "x": x,
                "operator_target": self.last_target, "gains_applied_tick": self.last_applied_tick,
                "gains_applied_monotonic_s": self.last_applied_s, "gains_received_monotonic_s": self.last_received_s,
                "read_only": self.read_only, "sliders": [h.label for _n, _i, _l, h in self.gain_handles],
                "camera": {"position": [float(v) for v in cam.position], "look_at": [float(v) for v in cam.look_at],
                           "up": [float(v) for v in cam.up_direction], "fov": float(cam.fov)},
                "operator": None if self.scene_handles.get("operator") is None else
                [float(v) for v in self.scene_handles["operator"].position],
                "walls": {n: [float(v) for v in h["gizmo"].position] for n, h in self.wall_handles.items()}}

    def close(self) -> None:
        self.throttle.close()
        if self.eid is not None:
            try:
                self.lab.release(self.eid, self.name)
            except Exception:
                pass


def plot_specs(sc: Scene) -> list[tuple[str, list[str], Callable[[np.ndarray], list[np.ndarray]]]]:
    """The plots of an experiment: (title, series labels, rows -> one array per series)."""
    L = sc.layout
    specs: list[tuple[str, list[str], Callable[[np.ndarray], list[np.ndarray]]]] = []

    def signal(title: str, name: str, unit: str) -> None:
        if name in L:
            w = L.size(name)
            def fn(rows: np.ndarray, name: str = name) -> list[np.ndarray]:
                return list(L.block(rows, name).reshape(len(rows), -1).T)

            specs.append((f"{title} [{unit}]" if unit else title, [f"{name}[{i + 1}]" if w > 1 else name for i in range(w)],
                          fn))

    if sc.kind == "arm":
        signal("task error e", "diag.e", "m")
        signal("torque", "tau", "N m")
        signal("sub-task y_s", "diag.ys", "")
    else:
        signal("coordination error x_E", "xE", "m")
        signal("contact force (slave)", "f_env", "N")
        signal("operator force (master)", "f_op", "N")
        if "E_op" in L and "E_env" in L:
            def energies(rows: np.ndarray) -> list[np.ndarray]:
                return [rows[:, L.index("E_op")], rows[:, L.index("E_env")]]

            specs.append(("port energies [J]", ["E_op", "E_env"], energies))
        signal("torque", "tau", "N m")

    def rate(rows: np.ndarray) -> list[np.ndarray]:
        """Executed ticks per second between the plotted rows (the deadlines passed less the
        ones missed, over the wall time)."""
        wall, tick, missed = (rows[:, L.index(k)] for k in ("wall", "tick", "missed"))
        r = np.full(len(rows), np.nan)
        dw = np.diff(wall)
        done = np.diff(tick) - np.diff(missed)
        r[1:] = np.where(dw > 0, done / np.where(dw > 0, dw, 1.0), np.nan)
        r[0] = r[1]
        return [r]

    def misses(rows: np.ndarray) -> list[np.ndarray]:
        return [rows[:, L.index("missed")]]

    specs.append(("loop rate [Hz]", ["executed ticks/s"], rate))
    specs.append(("missed ticks (so far)", ["missed"], misses))
    return specs


_PALETTE = ("#1f77b4", "#ff7f0e", "#2ca02c", "#d62728", "#9467bd", "#8c564b")


def _device_damping(sc: Scene) -> float:
    """The slave's joint viscous friction as a task-space damping [N s/m] (the smallest)."""
    robot = sc.robot.slave if sc.kind == "teleop" else sc.robot
    fd = np.asarray(getattr(robot, "fd", np.zeros(robot.n)), float)
    if not np.any(fd > 0):
        return 0.0
    return float(fd[fd > 0].min())


def conditions(sc: Scene, gains: dict[str, Any], row: np.ndarray,
               walls: dict[str, dict[str, Any]] | None = None) -> list[tuple[str, bool, str]]:
    """The live stability checks of the watched experiment at its newest sample ``row``:
    (equation, holds, text). For single-arm laws: the sampled-loop bound
    lambda_max(M(q)^-1 K) T < 2 on the joint damping gain K (K_r, K_d or K; model-notes.md),
    (3.16) from the recorded ||J_s (I - J^+ J)||^2, and (5.22)-(5.23) with the law's xi. For
    teleoperation: each wall's Colgate-Schenkel bound b > K T/2 + |B| (b the slave's damping)."""
    out: list[tuple[str, bool, str]] = []
    L = sc.layout
    T = 1.0 / sc.rate
    if sc.kind != "arm":
        b = _device_damping(sc)
        for name, w in (walls or {}).items():
            need = w["stiffness"] * T / 2 + abs(w["damping"])
            out.append(("Colgate", b > need, f"wall {name}: b = {b:.3g} N s/m, must be > K T/2 + |B| = {need:.3g}"))
        return out
    q = row[L.slice("q")]
    specs = {s.name: s for s in type(sc.law).gain_specs}
    for name in ("Kr", "Kd", "K"):
        spec = specs.get(name)
        if name not in gains or spec is None or "rad" not in spec.unit:
            continue
        K = np.diag(np.broadcast_to(np.asarray(gains[name], float), (sc.robot.n,)))
        lam = float(np.max(np.real(np.linalg.eigvals(np.linalg.solve(sc.robot.mass(q), K)))))
        out.append(("sampled loop", lam * T < 2.0, f"lambda_max(M^-1 {name}) T = {lam * T:.3g}, must be < 2 at "
                                                   f"{sc.rate:g} Hz"))
        break
    if "diag.js_null_sq" in L:
        v = float(row[L.index("diag.js_null_sq")])
        eps = float(np.asarray(gains.get("eps", 1e-6), float))
        out.append(("(3.16)", v > eps ** 2, f"||J_s (I - J+ J)||^2 = {v:.3g}, must be > eps^2 = {eps ** 2:.3g}"))
    if hasattr(sc.law, "gain_conditions"):
        if sc.xi is None:
            sc.xi = float(sc.law.gain_conditions()["xi_J_hat"])
        for eq, name in (("(5.22)", "alpha"), ("(5.23)", "Gamma")):
            if name in gains:
                lo = float(np.min(gains[name]))
                out.append((eq, lo > sc.xi / 2, f"lambda_min({name}) = {lo:.3g}, must be > xi/2 = {sc.xi / 2:.3g}"))
    return out


__all__ = ["COMMAND_PERIOD_S", "WINDOW_S", "ClientView", "Dashboard", "Feed", "Scene", "Throttle", "client_name",
           "conditions"]
