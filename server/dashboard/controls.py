"""The live controls of a client's panel: the gain sliders, the wall editor and the operator's
handle. Each sends its command through the Lab, as the REST API does."""

from __future__ import annotations

import time
from typing import TYPE_CHECKING, Any

import numpy as np

from ..lab import LabError
from .parts import (
    NEW_WALL,
    Scene,
    device_damping,
)
from .views import wall_box, wall_center

if TYPE_CHECKING:
    pass


from .view_base import ViewBase


class Controls(ViewBase):
    """The live controls of a client's panel: the gain sliders, the wall editor and the operator's (a part of ClientView)."""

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
        if sc.kind == "arm":  # a single arm's target: its task's coordinates
            view = sc.views["arm"]
            x = view.scene_to_pose(p, np.asarray(g.wxyz, float)) if view.has_pose else view.scene_to_task(p)
        elif self.overlay_cb.value and sc.overlay is not None:
            xs = sc.views["slave"].scene_to_task(p)
            x = sc.overlay.R.T @ (xs - sc.overlay.off) / sc.overlay.s
        else:
            x = sc.views["master"].scene_to_task(p)
        target = tuple(float(v) for v in x)

        def send() -> None:
            self.lab.operator(eid, target, client=self.name)
            self.last_target = list(target)

        self.throttle.submit("operator", send)


__all__ = ["Controls"]
