"""Sessions: one running realtime experiment each, and the manager that holds a process's sessions.

A :class:`Session` owns everything of one run in the realtime worker: the
:class:`server.realtime.handle.WorkerHandle`, the :class:`server.realtime.recorder.Recorder` writing its
telemetry to disk, the live loop statistics, the event pump (faults, holds, applied and
rejected commands) and, at the end, the summary (the keys of ``teletune run --realtime
--json``, its ``loop`` statistics among them), also written as ``summary.json``. The command
line, the REST API and the dashboard all run realtime experiments through it.

:class:`SessionManager` allows one running realtime session per device at a time: a second
start on a busy device raises :class:`DeviceBusy` naming the session that holds it.
"""

from __future__ import annotations

import itertools
import json
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from . import messages as msg
from .handle import WarmWorker, WorkerHandle
from .recorder import LiveStats, Recorder, loop_stats
from .spec import ExperimentSpec, SpecError, WorkerConfig, device_units
from .telemetry import Layout

#: how many stalls a session keeps (the newest)
STALLS_KEPT = 100

class DeviceBusy(RuntimeError):
    """A realtime session already runs on this device."""


class Session:
    """One realtime experiment: start, command, watch, stop, and its summary (see the module
    docstring). ``on_rows`` callbacks get every block of recorded rows (the recorder's thread)."""

    def __init__(self, spec: ExperimentSpec, out: str | Path, config: WorkerConfig | None = None,
                 on_rows: list[Callable[[np.ndarray], None]] | None = None, name: str | None = None,
                 warm: WarmWorker | None = None, mcap: bool = False, csv: bool = True,
                 meta: dict[str, Any] | None = None):
        self.spec = spec
        self.name = name or spec.scenario.id
        self.out = Path(out)
        self.mcap = mcap
        self.csv = csv
        self.meta = dict(meta or {})
        self._check_space()
        self.handle = WorkerHandle(spec, config, warm=warm)
        self.layout: Layout = self.handle.layout
        self.live = LiveStats(self.layout.names(), spec.rate)
        self.on_rows = list(on_rows or [])
        self.faults: list[dict[str, str]] = []
        #: the stalls the run went on after (the simulator's missed-tick runs), the newest
        #: :data:`STALLS_KEPT`, newest last
        self.stalls: list[dict[str, Any]] = []
        self.events: list[Any] = []
        self.recorder: Recorder | None = None
        self.info: msg.Started | None = None
        self.summary: dict[str, Any] | None = None
        self.t_start = 0.0
        #: set by :meth:`SessionManager.start` when a stop of every session (the e-stop) came
        #: while this one's worker was starting: it was stopped as soon as it had started
        self.stopped_at_start = False
        #: the loop's time origin (CLOCK_MONOTONIC ns): ``wall`` is seconds since it
        self.clock_t0_ns: int | None = None
        self._lock = threading.RLock()
        self._changed = threading.Condition(self._lock)

    def _check_space(self) -> None:
        """Refuse up front a run whose recording would not fit on the disk: the raw telemetry
        (8 bytes per value), its CSV (about 24) and its MCAP file (at most
        :data:`server.store.recording.BYTES_PER_VALUE`), as this session writes them. The command
        line's CSV also needs its rows in memory. A run without a duration is not checked (it
        is stopped by hand)."""
        import shutil

        from sim.simulator import check_recording

        from ..store.recording import BYTES_PER_VALUE

        if self.spec.duration is None:
            return
        from .experiment import probe

        width = probe(self.spec)["width"]
        rows = int(self.spec.duration * self.spec.rate) + 1
        if self.csv:
            check_recording(rows, width, f"duration = {self.spec.duration!r} s at {self.spec.rate:g} Hz")
        self.out.mkdir(parents=True, exist_ok=True)
        per_value = 8 + (24 if self.csv else 0) + (BYTES_PER_VALUE if self.mcap else 0)
        need, free = per_value * rows * width, shutil.disk_usage(self.out).free
        if need > free:
            raise SpecError(f"duration = {self.spec.duration!r} s: the recording would take about "
                             f"{need / 2**30:.3g} GiB, and {self.out} has {free / 2**30:.3g} GiB free; shorten the run")

    # -- running ----------------------------------------------------------------------------
    def start(self, timeout: float = 180.0) -> msg.Started:
        """Start the worker and the recorder; returns the worker's start message. A device that
        cannot be opened raises :class:`server.realtime.devices.DeviceUnavailable`, a worker that fails
        :class:`server.realtime.worker.WorkerError` (the session is then closed)."""
        try:
            self.info = self.handle.start(timeout)
        except BaseException:
            self.handle.close()
            raise
        sink = None
        if self.mcap:
            from ..store.recording import McapSink

            meta = {"scenario": self.spec.scenario.id, "device": self.spec.device, "rate_hz": self.spec.rate,
                    **self.meta}
            try:
                sink = McapSink(self.out / "recording.mcap", self.layout, time.time_ns(), meta)
            except BaseException:
                self.handle.stop()
                self.handle.close()
                raise
        self.recorder = Recorder(self.handle.ring, self.info.columns, self.out, mcap=sink)
        self.recorder.callbacks.append(self._rows)
        self.t_start = time.perf_counter()
        self.recorder.start()
        return self.info

    def _rows(self, rows: np.ndarray) -> None:
        self.live.update(rows)
        for cb in self.on_rows:
            cb(rows)

    @property
    def running(self) -> bool:
        return self.handle.alive

    def send(self, cmd: msg.Command | dict[str, Any]) -> int:
        """Validate and queue a command (see :meth:`server.realtime.handle.WorkerHandle.send`)."""
        return self.handle.send(cmd)

    def heartbeat(self) -> None:
        self.handle.heartbeat()

    def pump(self) -> list[Any]:
        """The worker's new events (kept in ``events``; faults also in ``faults``)."""
        new = self.handle.events()
        with self._lock:
            for ev in new:
                self.events.append(ev)
                if isinstance(ev, msg.Fault):
                    self.faults.append({"fault": ev.fault, "message": ev.message})
                if isinstance(ev, msg.Stall):
                    self.stalls.append({"t": ev.t, "missed": ev.missed, "message": ev.message})
                    del self.stalls[:-STALLS_KEPT]
                if isinstance(ev, msg.Clock):
                    self.clock_t0_ns = ev.t0_ns
                if self.recorder is not None:
                    self.recorder.event(ev.model_dump(mode="json"))
            if new:
                self._changed.notify_all()
        return new

    def wait_event(self, match: Callable[[Any], bool], timeout: float) -> Any:
        """The first event (from now on, or already kept) that ``match`` accepts, or None after
        ``timeout`` s. Events are pumped here too, so it works with or without a pump thread."""
        deadline = time.monotonic() + timeout
        seen = 0
        while True:
            with self._lock:
                for ev in self.events[seen:]:
                    if match(ev):
                        return ev
                seen = len(self.events)
            left = deadline - time.monotonic()
            if left <= 0:
                return None
            if not self.pump():
                with self._changed:
                    self._changed.wait(min(left, 0.002))

    def request_stop(self) -> None:
        """Ask the worker to stop at its next tick (zero torque), without waiting."""
        self.handle.request_stop()

    def stop(self) -> None:
        """Ask the worker to stop (zero torque, recording closed) and wait for it."""
        self.handle.stop()

    def wait(self, timeout: float | None = None) -> bool:
        return self.handle.wait(timeout)

    # -- the end --------------------------------------------------------------------------
    def finish(self, csv_name: str | None = "timeseries.csv") -> dict[str, Any]:
        """After the worker has ended: drain the recorder, write the CSV (unless the session
        was made with ``csv=False``) and ``summary.json``, close the worker; returns the
        summary. Idempotent."""
        if self.summary is not None:
            return self.summary
        if not self.csv:
            csv_name = None
        self.handle.wait(10)
        self.pump()
        rows = self.recorder.finish(csv_name) if self.recorder is not None else np.zeros((0, self.layout.width))
        fin = self.handle.finished
        died = fin is None
        names = self.layout.names()
        summary: dict[str, Any] = {
            "scenario": self.spec.scenario.id, "realtime": True, "device": self.spec.device, "rate_hz": self.spec.rate,
            "wall_time_s": time.perf_counter() - self.t_start, "samples": len(rows),
            "telemetry_lost": self.recorder.lost if self.recorder is not None else 0,
        }
        summary.update(realtime_metrics(rows, self.layout, self.info.kind if self.info else "arm"))
        summary["loop"] = loop_stats(rows, names, self.spec.rate, fin.missed if fin else None)
        summary["loop"]["stalls"] = list(self.stalls)
        if fin is not None and fin.stop_requested_ns:  # a stop through the ring: how soon the torque was zero
            summary["loop"]["stop_requested_ns"] = fin.stop_requested_ns
            summary["loop"]["stop_latency_ms"] = (fin.zeroed_ns - fin.stop_requested_ns) * 1e-6
        summary["os_realtime"] = self.info.realtime if self.info else None
        summary["compiled_loop"] = self.info.compiled_loop if self.info else None
        summary["faults"] = list(self.faults)
        summary["stop_reason"] = fin.reason if fin else "worker died"
        if died:
            summary["error"] = (f"the worker died (exit code {self.handle.exitcode}); the samples up to then are kept "
                                f"in {self.out}/")
        summary["files"] = [str(self.out / csv_name)] if csv_name else []
        summary["files"].append(str(self.out / "telemetry.f64"))
        if self.mcap:
            summary["files"].append(str(self.out / "recording.mcap"))
        summary["recording_error"] = self.recorder.error if self.recorder is not None else None
        self.handle.close()
        self.out.mkdir(parents=True, exist_ok=True)
        (self.out / "summary.json").write_text(json.dumps(summary, indent=2))
        self.summary = summary
        return summary

    @property
    def failed(self) -> bool:
        """Whether the run ended badly: the worker died, stopped safely, or raised."""
        s = self.summary or {}
        reason = str(s.get("stop_reason", ""))
        return "error" in s or reason == "safe_stop" or reason.startswith("error")


def realtime_metrics(rows: np.ndarray, layout: Layout, kind: str) -> dict[str, Any]:
    """The run summary's error keys from recorded rows: those of ``teletune run --json``."""
    if len(rows) == 0:
        return {}
    out: dict[str, Any] = {"tau_max": float(np.abs(layout.block(rows, "tau")).max()),
                           "sim_time_s": float(rows[-1, layout.index("t")])}
    if kind == "teleop":
        xn = rows[:, layout.index("xE_norm")]
        g = rows[:, layout.index("g")]
        out.update({"xE_final": float(xn[-1]), "xE_rms": float(np.sqrt(np.mean(xn**2))), "xE_max": float(xn.max()),
                    "g_final": float(g[-1]) if np.any(g != 0) else None,
                    "f_contact_max": float(np.linalg.norm(layout.block(rows, "f_env"), axis=1).max()),
                    "energy_operator": float(rows[-1, layout.index("E_op")]),
                    "energy_environment": float(rows[-1, layout.index("E_env")])})
    else:
        if "diag.e" in layout:
            en = np.linalg.norm(layout.block(rows, "diag.e"), axis=1)
            out.update({"e_final": float(en[-1]), "e_rms": float(np.sqrt(np.mean(en**2))), "e_max": float(en.max())})
        out["ys_final"] = float(np.linalg.norm(layout.block(rows, "diag.ys")[-1])) if "diag.ys" in layout else None
    return out


class SessionManager:
    """The sessions of one process, by id; one running realtime session per device. With
    ``warm``, a :class:`server.realtime.handle.WarmWorker` is kept ready, so a start does not wait for a
    new process to import and load the compiled code (the next one is spawned at once)."""

    def __init__(self, warm: bool = False) -> None:
        self.sessions: dict[str, Session] = {}
        self._ids = itertools.count(1)
        self._lock = threading.Lock()
        self.warm = warm
        self._warm: WarmWorker | None = WarmWorker() if warm else None
        #: how many times :meth:`stop_all` has run: a start that one overlaps stops at once
        self._stops = 0

    def start(self, spec: ExperimentSpec, out: str | Path, config: WorkerConfig | None = None,
              on_rows: list[Callable[[np.ndarray], None]] | None = None, sid: str | None = None,
              **options: Any) -> Session:
        """A started session; :class:`DeviceBusy` if one already runs on ``spec.device``.
        ``options`` go to :class:`Session` (``mcap``, ``csv``, ``meta``)."""
        with self._lock:
            stops = self._stops
            busy = [k for k, s in self.sessions.items() if device_units(s.spec.device) & device_units(spec.device) and s.running]
            if busy:
                raise DeviceBusy(f"device {spec.device!r} is in use by session {busy[0]!r}; stop it first")
            sid = sid or f"s{next(self._ids)}"
            warm, self._warm = self._warm, None
            try:
                session = Session(spec, out, config, on_rows, name=sid, warm=warm, **options)
            except BaseException:
                if warm is not None:
                    warm.close()
                if self.warm:
                    self._warm = WarmWorker()
                raise
            self.sessions[sid] = session
        try:
            session.start()
        except BaseException:
            with self._lock:
                self.sessions.pop(sid, None)
            raise
        finally:
            if self.warm:  # the next one warms up while this session runs (off the loop's CPU)
                self._warm = WarmWorker()
        # A stop_all while the worker started passed this session by (not started yet); it
        # stops now. (One after this check finds it started: stop_all stops it.)
        with self._lock:
            late = self._stops != stops
        if late:
            session.stopped_at_start = True
            session.stop()
        return session

    def get(self, sid: str) -> Session:
        try:
            return self.sessions[sid]
        except KeyError:
            raise KeyError(f"no session {sid!r}; sessions: {', '.join(self.sessions) or 'none'}") from None

    def forget(self, sid: str) -> None:
        """Drop a finished session (a realtime batch's run, once its summary is taken)."""
        with self._lock:
            self.sessions.pop(sid, None)

    def stop_all(self) -> None:
        """Stop every running session (an emergency stop, or the server's shutdown), and any
        that is starting as soon as it has started."""
        with self._lock:
            self._stops += 1
        running = [s for s in list(self.sessions.values()) if s.info is not None and s.running]
        for s in running:  # every loop told first (each reads it at its next wake), then waited for
            s.request_stop()
        for s in running:  # a session still starting stops once started (start())
            s.stop()

    def close(self) -> None:
        self.stop_all()
        for s in list(self.sessions.values()):
            s.finish()
        if self._warm is not None:
            self._warm.close()
            self._warm = None
