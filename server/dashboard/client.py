"""One browser's panel and 3D scene of the dashboard (:class:`ClientView`); see
:mod:`server.dashboard`."""

from __future__ import annotations

import collections
import contextlib
import sys
import threading
import time
from collections.abc import Callable
from typing import TYPE_CHECKING, Any, Protocol

import numpy as np

from ..lab import ExperimentRequest, LabError
from ..store import recording
from .parts import (
    ARM_COLOR,
    COMMAND_PERIOD_S,
    MASTER_COLOR,
    NEW_WALL,
    PALETTE,
    PLOT_POINTS,
    SLAVE_COLOR,
    SPEEDS,
    WINDOW_S,
    Replay,
    Scene,
    Throttle,
    client_name,
    conditions,
    device_damping,
    plot_specs,
)
from .views import wall_box, wall_center

#: the start notification's text: a first run compiles the kernels of its law and robots
STARTING_BODY = ("building it and loading its compiled code: {s:.0f} s so far. The first run of a law and robot "
                 "on this machine compiles that code, which takes a few minutes; later runs load it in about a "
                 "second.")

if TYPE_CHECKING:
    from ..lab import Lab
    from ..store.layout import Layout
    from .parts import Feed


class Dashboard(Protocol):
    """What a client's view uses of :class:`server.dashboard.service.Dashboard` (which makes
    the views: named here, not imported, so the two modules do not import each other)."""

    lab: Lab
    api_url: str
    frames: int
    latency: collections.deque[tuple[float, float]]

    def active(self) -> str | None: ...

    def feed(self, eid: str) -> Feed | None: ...

    def scene_of(self, eid: str, layout: Layout, rate: float) -> Scene: ...

    def geometry(self, sc: Scene, row: np.ndarray, overlay: bool) -> dict[str, np.ndarray]: ...


class ClientView:
    """One browser's panel and scene (see the module docstring)."""

    def __init__(self, dash: Dashboard, client: Any):
        self.dash, self.client, self.lab = dash, client, dash.lab
        #: one browser's scene is changed by the frame thread and by viser's callback threads
        #: (Start, the law picker, replay): they take turns (a rebuild under a draw raised KeyError)
        self._view_lock = threading.RLock()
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
        # no shadow maps: the default lights' shadows render the scene again for every cascade of
        # every frame, which a laptop's or a software renderer's GPU pays for at the arms' frame rate
        client.scene.configure_default_lights(enabled=True, cast_shadow=False)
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
            ids = self.lab.scenario_ids()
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
        """``fn`` (pause, resume, reset_fault) on the experiment shown, or else the one running
        (the frame thread may not have switched the view to a just-started run yet)."""
        eid = self.eid or self.dash.active()
        if eid is None:
            raise LabError("no running experiment")
        return fn(eid, client=self.name)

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
        with self._starting(self.scenario_dd.value):
            d = self.lab.create(req)
            self.lab.start(d["id"])
        self._replay_close()
        self.watch(d["id"])

    @contextlib.contextmanager
    def _starting(self, sid: str) -> Any:
        """A notification while a start is under way, with the time it has taken: loading the
        compiled code takes about a second, but the first run of a law and robot on this
        machine (or after an edit of the kernels) compiles it, which takes minutes, and the
        page must not look stuck meanwhile. It closes when the run starts (an error gets its
        own notification)."""
        t0 = time.monotonic()
        note = self.client.add_notification(title=f"Starting {sid}", body=STARTING_BODY.format(s=0), loading=True,
                                            with_close_button=False)
        done = threading.Event()

        def tick() -> None:
            while not done.wait(1.0):
                note.body = STARTING_BODY.format(s=time.monotonic() - t0)

        threading.Thread(target=tick, name="teletune-starting", daemon=True).start()
        try:
            yield
        finally:
            done.set()
            note.remove()

    # -- which experiment ------------------------------------------------------------------
    def watch(self, eid: str | None) -> None:
        with self._view_lock:  # the frame thread and viser's callback threads both come here
            return self._watch_unlocked(eid)

    def _watch_unlocked(self, eid: str | None) -> None:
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
            s = self.lab.session_of(eid)
            self.scene = self.dash.scene_of(eid, feed.layout, s.spec.rate if s is not None else 1000.0)
            self._frame_camera(self.scene)
        self._rebuild()

    def _frame_camera(self, sc: Scene) -> None:
        """Look at the arms from the front (the scene's -y side), far enough to see them all."""
        center = np.mean([v.place.b for v in sc.views.values()], axis=0)
        d = 0.75 if sc.kind == "arm" else 1.05
        self.client.camera.look_at = tuple(center)
        self.client.camera.position = tuple(center + np.array([0.0, -d, 0.2 * d]))

    def _rebuild(self) -> None:
        with self._view_lock:  # the frame thread and viser's callback threads both come here
            return self._rebuild_unlocked()

    def _rebuild_unlocked(self) -> None:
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
        ctl = self.lab.controls(self.eid)
        if ctl is None:
            return
        schema, gains, _walls = ctl
        self.gains_md.content = f"**{schema.law}** (the sliders act live; units in each label)"
        with self.gains_folder:
            for spec in schema.specs:
                if spec.name not in gains:
                    continue
                vals = np.atleast_1d(np.asarray(gains[spec.name], float))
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
        ctl = self.lab.controls(self.eid)
        return ctl[2] if ctl is not None else {}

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
        b = device_damping(self.scene)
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
        scenario, rate = self.lab.scenario_of(eid)
        self._replay_scene = Scene.of(scenario, info.layout, rate or 1000.0)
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
                    uplot.Series(label=lab, stroke=PALETTE[i % len(PALETTE)], width=1.5) for i, lab in enumerate(labels)]
                data = tuple([np.zeros(2)] * (len(labels) + 1))
                h = self.client.gui.add_uplot(data, tuple(series), title=title, aspect=2.0,
                                              scales={"x": uplot.Scale(time=False, auto=True), "y": uplot.Scale(auto=True)})
                self.plots[title] = (h, fn)

    # -- frames ----------------------------------------------------------------------------
    def frame(self, plots: bool, slow: bool) -> None:
        with self._view_lock:  # the frame thread and viser's callback threads both come here
            return self._frame_unlocked(plots, slow)

    def _frame_unlocked(self, plots: bool, slow: bool) -> None:
        if self.replay is None:
            if self.eid is None or self.lab.session_of(self.eid) is None:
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
        stalls = (d.get("loop") or {}).get("stalls") or []
        if stalls:
            lines.append(f"stalls: {len(stalls)} (longest {max(x['missed'] for x in stalls)} ticks; the simulator went on)")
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
        ctl = self.lab.controls(self.eid) if self.eid else None
        if ctl is None:
            return
        items = conditions(sc, ctl[1], row, ctl[2])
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


__all__ = ["ClientView"]
