"""A client's frames: the scene from the newest telemetry (or the replay), the plots, the
status line and the stability conditions."""

from __future__ import annotations

import time
from typing import TYPE_CHECKING, Any

import numpy as np

from .parts import (
    PALETTE,
    PLOT_POINTS,
    WINDOW_S,
    Scene,
    conditions,
    plot_specs,
)

if TYPE_CHECKING:
    pass


from .view_base import ViewBase


class Drawing(ViewBase):
    """A client's frames: the scene from the newest telemetry (or the replay), the plots, the (a part of ClientView)."""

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
        q = sc.block(row, "q")
        for name in sc.views:
            mesh = self.scene_handles.get(f"{name}/mesh")
            if mesh is not None:  # a URDF arm's meshes (server.dashboard.meshes)
                mesh.update(q if name == "arm" else q[: sc.n1] if name == "master" else q[sc.n1:])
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
            view = sc.views["arm"]
            pd = view.task_to_scene(xd)
            if view.has_pose and "task_frame" in self.scene_handles:  # the pose task's frames
                for key, pose in (("task_frame", x), ("desired_frame", xd)):
                    pos, wxyz = view.pose_to_scene(pose)
                    self.scene_handles[key].position = tuple(pos)
                    self.scene_handles[key].wxyz = tuple(wxyz)
            self.scene_handles["desired"].points = pd[None].astype(np.float32)
            self._target_handle_rides(view, xd, pd)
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
            self._handle_rides(xm_scene)  # on the master's end-effector: the coupling's target

    def _target_handle_rides(self, view: Any, xd: np.ndarray, pd: np.ndarray) -> None:
        """A single arm's target handle rides on the desired pose xd (scene point pd)."""
        if view.has_pose:
            self._handle_rides(*view.pose_to_scene(xd))
        else:
            self._handle_rides(pd)

    def _handle_rides(self, pos: np.ndarray, wxyz: np.ndarray | None = None) -> None:
        """The operator's handle rides on the scene pose (pos, wxyz) at 5 Hz, when it has moved
        by 2 mm or 2 mrad (an update in the middle of a drag would take the handle from the
        pointer), until it is first dragged; from then on it is the target and stays put."""
        g = self.scene_handles.get("operator")
        now = time.monotonic()
        if g is None or self._operator_grabbed or now - self._operator_moved_at <= 0.2:
            return
        turned = wxyz is not None and 2.0 * np.arccos(min(1.0, abs(float(np.dot(g.wxyz, wxyz))))) > 2e-3
        if turned or np.linalg.norm(np.asarray(g.position) - pos) > 2e-3:
            self._operator_moved_at = now
            g.position = tuple(pos)
            if wxyz is not None:
                g.wxyz = tuple(wxyz)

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


__all__ = ["Drawing"]
