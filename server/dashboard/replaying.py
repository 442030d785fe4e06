"""A client's replay of a finished experiment's recording: the list, open, play, seek, speed."""

from __future__ import annotations

import time
from typing import TYPE_CHECKING

from ..lab import LabError
from ..store import recording
from .parts import (
    Replay,
    Scene,
)

if TYPE_CHECKING:
    pass


from .view_base import ViewBase


class Replaying(ViewBase):
    """A client's replay of a finished experiment's recording: the list, open, play, seek, speed (a part of ClientView)."""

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


__all__ = ["Replaying"]
