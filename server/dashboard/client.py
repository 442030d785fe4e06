"""One browser's panel and 3D scene of the dashboard (:class:`ClientView`); see
:mod:`server.dashboard`."""

from __future__ import annotations

import collections
import contextlib
import logging
import sys
import threading
import time
from collections.abc import Callable
from typing import TYPE_CHECKING, Any, Protocol

import numpy as np

from ..lab import ExperimentRequest, LabError
from .controls import Controls
from .drawing import Drawing
from .parts import (
    ARM_COLOR,
    COMMAND_PERIOD_S,
    MASTER_COLOR,
    SLAVE_COLOR,
    SPEEDS,
    Replay,
    Scene,
    Throttle,
    client_name,
)
from .replaying import Replaying

log = logging.getLogger("teletune.dashboard")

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


class ClientView(Controls, Replaying, Drawing):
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
            self.full_meshes_cb = gui.add_checkbox("Full-detail meshes", False,
                                                   hint="a URDF arm's meshes as their files give them; unticked, a "
                                                        "tenth of the faces (for a browser without a GPU)")
            self.operator_cb = gui.add_checkbox("Operator drag handle", True,
                                                hint="drag it to move the master through the virtual coupling, or a single arm's target")
        self.overlay_cb.on_update(lambda _: self._rebuild())
        self.operator_cb.on_update(lambda _: self._rebuild())
        self.full_meshes_cb.on_update(lambda _: self._rebuild())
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
        """Look at the arms from the front (the scene's -y side), far enough to see them all; a
        z-up URDF arm (a Panda is about 1 m tall) from the middle of its home pose, at a distance
        that grows with its size."""
        center = np.mean([v.place.b for v in sc.views.values()], axis=0)
        d = 0.75 if sc.kind == "arm" else 1.05
        if any(getattr(v.skeleton.robot, "up", None) == "z" for v in sc.views.values()):
            pts = np.vstack([v.points(v.skeleton.robot.home) for v in sc.views.values()])
            lo, hi = pts.min(axis=0), pts.max(axis=0)
            center = 0.5 * (lo + hi)
            d = max(d, 1.8 * float(np.linalg.norm(hi - lo)))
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
                self._add_meshes(name, sc.views[name])
            self.scene_handles["trace"] = cs.add_line_segments("/trace/ee", np.zeros((1, 2, 3)), (20, 160, 80),
                                                               thickness=0.005)
            if sc.kind == "arm":
                self.scene_handles["desired_path"] = cs.add_line_segments(
                    "/trace/desired_path", np.zeros((1, 2, 3)), (220, 60, 60), thickness=0.003)
                self.scene_handles["desired"] = cs.add_point_cloud("/trace/desired", np.zeros((1, 3)), (220, 30, 30),
                                                                   point_size=0.015, point_shape="diamond")
                view = sc.views["arm"]
                if view.has_pose:  # a pose task: the task frame and the desired pose as axes
                    self.scene_handles["task_frame"] = cs.add_frame("/trace/task_frame", axes_length=0.08,
                                                                    axes_radius=0.003)
                    self.scene_handles["desired_frame"] = cs.add_frame("/trace/desired_frame", axes_length=0.06,
                                                                       axes_radius=0.002, origin_color=(220, 30, 30))
                if self.operator_cb.value and self.replay is None and not view.joint_space:
                    # the operator's target: it rides on the desired pose until dragged; a pose
                    # task's handle turns too (a full 6-DOF gizmo)
                    self._add_operator_handle(view, turns=view.has_pose)
            else:
                self.scene_handles["f_env"] = cs.add_line_segments("/force/env", np.zeros((1, 2, 3)), (220, 30, 30),
                                                                   thickness=0.006)
                self.scene_handles["f_op"] = cs.add_line_segments("/force/op", np.zeros((1, 2, 3)), (30, 120, 220),
                                                                  thickness=0.006)
                if sc.coupling and self.operator_cb.value and self.replay is None:
                    self._add_operator_handle(sc.views["master"], turns=False)
        self._gains(sc if self.replay is None else None)
        self._plots(sc)
        self._walls_changed()

    def _add_operator_handle(self, view: Any, turns: bool) -> None:
        """The operator's drag handle, moving along ``view``'s task axes (and turning, for a pose
        task): dragging it sends its pose as the target (``_operator_moved``)."""
        g = self.client.scene.add_transform_controls("/operator", scale=0.12, disable_rotations=not turns,
                                                     active_axes=view.plane_axes(), depth_test=False)
        self.scene_handles["operator"] = g
        g.on_update(lambda _h: self._operator_moved())

    def _add_meshes(self, name: str, view: Any) -> None:
        """A URDF arm's visual meshes over its primitives (server.dashboard.meshes); a URDF whose
        meshes cannot be read keeps the primitives, and the log says why."""
        from .meshes import MeshArm, has_meshes

        robot = view.skeleton.robot
        if not has_meshes(robot):
            return
        try:
            self.scene_handles[f"{name}/mesh"] = MeshArm(self.client, robot, view.place, name,
                                                         light=not self.full_meshes_cb.value)
        except Exception as exc:  # a missing or unreadable mesh file: the arm is drawn as primitives
            log.warning("the meshes of %s (%s) could not be drawn: %s: %s", robot.name, robot.urdf_path,
                        type(exc).__name__, exc)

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
                "operator_wxyz": None if self.scene_handles.get("operator") is None else
                [float(v) for v in self.scene_handles["operator"].wxyz],
                "operator_turns": bool(self.scene_handles.get("operator") is not None
                                       and not self.scene_handles["operator"].disable_rotations),
                "walls": {n: [float(v) for v in h["gizmo"].position] for n, h in self.wall_handles.items()},
                "meshes": {k.split("/")[0]: h.meshes for k, h in self.scene_handles.items() if k.endswith("/mesh")},
                "mesh_faces": {k.split("/")[0]: h.faces for k, h in self.scene_handles.items() if k.endswith("/mesh")},
                "frames": {k: [*map(float, self.scene_handles[k].position), *map(float, self.scene_handles[k].wxyz)]
                           for k in ("task_frame", "desired_frame") if k in self.scene_handles}}

    def close(self) -> None:
        self.throttle.close()
        if self.eid is not None:
            try:
                self.lab.release(self.eid, self.name)
            except Exception:
                pass


__all__ = ["ClientView"]
