"""The Lab: the service the REST API and the dashboard call. It validates, stores and forwards
typed commands; it never computes control.

:class:`Lab` holds the :class:`server.store.Store`, the data directory (one folder per
experiment: ``recording.mcap``, ``summary.json``), the realtime
:class:`server.realtime.session.SessionManager`, the simulate-mode processes
(:class:`server.offline.OfflineRun`) and the batches (:class:`server.lab.batches.BatchManager`).
A monitor thread pumps the running experiments every 50 ms: events, progress, the end, and
writes what it learns to the store. The live commands are :class:`.commands.LiveCommands`.
"""

from __future__ import annotations

import datetime as dt
import shutil
import threading
import time
import uuid
from collections.abc import Iterator, Mapping
from pathlib import Path
from typing import Any

import numpy as np
import pydantic

import scenarios

from ..offline import OfflineRun
from ..realtime import messages as msg
from ..realtime.budget import check_rate
from ..realtime.inputs import input_errors
from ..realtime.session import DeviceBusy, Session, SessionManager
from ..realtime.spec import ExperimentSpec, SpecError, WorkerConfig
from ..store import ACTIVE, INTERRUPTED, ExperimentRow, Store, exports, recording, utcnow
from ..store import NotFound as StoreNotFound
from .commands import LiveCommands
from .errors import BadRequest, Conflict, NotFound, Unavailable
from .live import Live, jsonable, wall_dict
from .requests import ANONYMOUS, ExperimentRequest


class Lab(LiveCommands):
    """See the module docstring."""

    def __init__(self, data_dir: str | Path, db_url: str | None = None, warm: bool = False,
                 config: WorkerConfig | None = None, owner: str | None = None, monitor_period: float = 0.05):
        import socket

        self.data_dir = Path(data_dir).resolve()
        self.data_dir.mkdir(parents=True, exist_ok=True)
        (self.data_dir / "experiments").mkdir(exist_ok=True)
        self.db_url = db_url or f"sqlite:///{self.data_dir / 'teletune.db'}"
        self.store = Store(self.db_url, owner=owner or f"{socket.gethostname()}:{self.data_dir}")
        self.recovered = self.store.recover()
        from .batches import BatchManager

        #: offline batches on a local process pool (resumes the interrupted ones now)
        self.sessions = SessionManager(warm=warm)
        self.batches = BatchManager(self.store, sessions=self.sessions, files=self.data_dir)
        self.config = config
        self.live: dict[str, Live] = {}
        self._lock = threading.RLock()
        self._stop = threading.Event()
        self.monitor_period = monitor_period
        self._monitor = threading.Thread(target=self._watch, name="teletune-lab", daemon=True)
        self._monitor.start()

    # -- scenarios ---------------------------------------------------------------------------
    def scenario(self, ref: str | Mapping[str, Any]) -> scenarios.Scenario:
        """A built-in or stored scenario by id, or a full model, as given: the files it names
        are relative to the data directory and not yet checked (:meth:`confined` does, on what
        is built)."""
        if isinstance(ref, str):
            if ref in scenarios.available():
                return scenarios.load(ref)
            body = self.store.get_scenario(ref)
            if body is None:
                raise NotFound(f"no scenario {ref!r}", built_in=scenarios.available(), stored=self.store.scenario_ids())
            return scenarios.parse(body)
        try:
            return scenarios.parse(ref, where="scenario")
        except scenarios.ScenarioError as exc:
            raise BadRequest(str(exc)) from None

    def confined(self, sc: scenarios.Scenario, overrides: Mapping[str, Any] | None = None) -> scenarios.Scenario:
        """The gate for what a client asks the server to build (scenarios.files): ``sc`` with
        ``overrides`` applied, every file it then names checked to lie inside the data
        directory (relative, no '..', no '~', no symlink out) before anything opens one, and
        made absolute; then built once. A refused file, or any bad value, is a BadRequest
        naming the field and the value (never a file's contents)."""
        try:
            if overrides:
                return scenarios.with_overrides(sc, overrides, files=self.data_dir)
            out = scenarios.confine(sc, self.data_dir)
            scenarios.build(out)
            return out
        except scenarios.FileRefused as exc:
            raise BadRequest(str(exc), field=exc.field, value=exc.value) from None
        except scenarios.ScenarioFileRefused as exc:
            raise BadRequest(str(exc), field=exc.field, value=exc.value) from None
        except input_errors() as exc:  # bad input only: any other exception is a bug (500)
            raise BadRequest(str(exc).strip("'\"")) from None

    def add_scenario(self, body: Mapping[str, Any]) -> scenarios.Scenario:
        """Store a user's scenario, as given (its files relative to the data directory), once
        it passes the gate and builds (:meth:`confined`)."""
        try:
            sc = scenarios.parse(body, where="scenario")
        except scenarios.ScenarioError as exc:
            raise BadRequest(str(exc)) from None
        if sc.id in scenarios.available():
            raise Conflict(f"id = {sc.id!r} is a built-in scenario's; choose another id")
        self.confined(sc)
        self.store.put_scenario(sc.id, sc.kind, sc.model_dump(mode="json"))
        return sc

    # -- experiments -------------------------------------------------------------------------
    def folder(self, eid: str) -> Path:
        return self.data_dir / "experiments" / eid

    def create(self, req: ExperimentRequest) -> dict[str, Any]:
        """Validate and store a new experiment (status ``created``); nothing runs yet."""
        sc = self.scenario(req.scenario)
        overrides = dict(req.overrides)
        if req.mode == "simulate":
            if req.duration_s is not None:
                overrides["duration"] = req.duration_s
            if req.rate_hz is not None:
                overrides["rate"] = req.rate_hz
                if sc.kind == "arm":
                    overrides.setdefault("mode", "sampled")
            if req.device != "sim":
                raise BadRequest(f"device = {req.device!r}: a simulate run uses the simulator; use mode = realtime "
                                 "for the Omni")
        sc = self.confined(sc, overrides)  # the gate, before anything opens a file
        built = scenarios.build(sc)
        law = built.law
        rate = float(req.rate_hz or 1000.0) if req.mode == "realtime" else float(getattr(sc, "rate", None) or 0.0)
        duration = req.duration_s if req.mode == "realtime" else float(sc.duration)
        if req.mode == "realtime":
            try:
                spec = ExperimentSpec(scenario=sc, device=req.device, rate=rate, duration=duration)
            except pydantic.ValidationError as exc:
                raise BadRequest(scenarios.describe_errors(exc)) from None
            try:  # a URDF arm's Python tick must fit in the loop's period
                check_rate(sc.kind, built, req.device, rate, spec)
            except SpecError as exc:
                raise BadRequest(str(exc), field="rate_hz", value=rate) from None
        self._check_disk(rate or 1.0 / float(sc.dt), float(duration or 0.0), built)
        walls = {}
        teleop = getattr(built, "teleop", None)
        env = getattr(teleop, "environment", None)
        if env is not None:
            walls = {name: wall_dict(w) for name, w in env.walls.items()}
        eid = uuid.uuid4().hex[:12]
        row = ExperimentRow(
            id=eid, scenario_id=sc.id, kind=sc.kind, mode=req.mode, device=req.device, rate_hz=rate,
            duration_s=duration, status="created", progress=0.0, created_at=utcnow(),
            request={"scenario": sc.model_dump(mode="json"), "overrides": req.overrides, "mode": req.mode,
                     "device": req.device, "rate_hz": req.rate_hz, "duration_s": req.duration_s},
            gains=jsonable(dict(law.gains)), metrics={}, loop={}, faults=[], recording=None, recording_bytes=0)
        self.store.add(row)
        with self._lock:
            self.live[eid] = Live(sc.kind, law.schema, jsonable(dict(law.gains)), walls)
        return self.describe(eid)

    def _check_disk(self, rate: float, duration: float, built: Any) -> None:
        if duration <= 0:
            return
        robot = getattr(built, "robot", None)
        n = robot.n if robot is not None else 6
        width = 40 + 8 * n  # an upper bound on the recorded values per sample
        need = int(duration * rate + 1) * width * recording.BYTES_PER_VALUE
        free = shutil.disk_usage(self.data_dir).free
        if need > free:
            raise BadRequest(f"duration_s = {duration!r}: the recording would take about {need / 2**30:.3g} GiB and "
                             f"{self.data_dir} has {free / 2**30:.3g} GiB free; shorten the run", estimate_bytes=need,
                             free_bytes=free)

    def _update(self, eid: str, **fields: Any) -> None:
        row = self.store.update(eid, **fields)
        with self._lock:
            lv = self.live.get(eid)
            if lv is not None:
                lv.row = row.to_dict()

    def _row(self, eid: str) -> ExperimentRow:
        try:
            return self.store.get(eid)
        except StoreNotFound as exc:
            raise NotFound(str(exc)) from None

    def _live(self, eid: str, row: ExperimentRow | None = None) -> Live:
        with self._lock:
            lv = self.live.get(eid)
        if lv is None:
            row = row or self._row(eid)
            sc = scenarios.parse(row.request["scenario"])
            built = scenarios.build(sc)
            lv = Live(sc.kind, built.law.schema, dict(row.gains), {})
            with self._lock:
                self.live.setdefault(eid, lv)
        return lv

    def describe_live(self, eid: str) -> dict[str, Any] | None:
        """:meth:`describe` of a running or paused experiment, from memory (no query); None for
        the others."""
        with self._lock:
            lv = self.live.get(eid)
            ok = lv is not None and lv.row is not None and lv.row["status"] in ACTIVE
        return self.describe(eid) if ok else None

    def describe(self, eid: str) -> dict[str, Any]:
        """``GET /api/experiments/{id}``."""
        with self._lock:
            lv = self.live.get(eid)
            cached = dict(lv.row) if lv is not None and lv.row is not None else None
        d = cached if cached is not None and cached["status"] in ACTIVE else self._row(eid).to_dict()
        active = d["status"] in ACTIVE
        d.pop("owner", None)
        req = d.pop("request")
        d["overrides"] = req.get("overrides", {})
        s = lv.session if lv is not None else None  # once: the monitor drops it when the run ends
        if s is not None and active:
            d["progress"] = self._progress_of(s)
            d["loop"] = dict(s.live.stats(), stalls=list(s.stalls))
            d["faults"] = list(s.faults)
            d["recording_bytes"] = recording.file_size(self.folder(eid) / "recording.mcap")
            d["gains"] = jsonable(lv.gains) if lv is not None else d["gains"]
        off = lv.offline if lv is not None else None
        if off is not None and active:
            d["progress"] = off.progress
        lease = lv.lease if lv is not None else None
        now = time.monotonic()
        d["lease"] = ({"holder": lease[0], "expires_in_s": round(lease[1] - now, 3)}
                      if lease is not None and lease[1] > now and active else None)
        d["links"] = {"data": f"/api/experiments/{eid}/data?format=mcap"}
        return d

    def start(self, eid: str) -> dict[str, Any]:
        row = self._row(eid)
        if row.status != "created":
            raise Conflict(f"experiment {eid} is {row.status}; only a created experiment starts")
        lv = self._live(eid, row)
        req = row.request
        out = self.folder(eid)
        out.mkdir(parents=True, exist_ok=True)
        if row.mode == "realtime":
            from ..realtime.devices import (
                DeviceUnavailable,  # here: the devices load the robots' models
            )

            try:
                spec = ExperimentSpec(scenario=req["scenario"], device=row.device, rate=row.rate_hz,
                                      duration=row.duration_s)
                session = self.sessions.start(spec, out, self.config, sid=eid, mcap=True, csv=False,
                                              meta={"id": eid})
            except DeviceBusy as exc:
                raise Conflict(str(exc)) from None
            except DeviceUnavailable as exc:
                raise Unavailable(str(exc)) from None
            except input_errors() as exc:
                raise BadRequest(str(exc)) from None
            lv.session = session
            if session.stopped_at_start:  # an e-stop came while it started
                lv.stop_asked, lv.stop_reason = True, "stopped by the e-stop"
        else:
            run = OfflineRun(req["scenario"], out, time.time_ns(), {"id": eid, "scenario": row.scenario_id})
            lv.offline = run.start()
        self._update(eid, status="running", started_at=utcnow(), recording=str(out / "recording.mcap"))
        if lv.stop_asked:
            self._poll(eid, lv, final=True)
        return self.describe(eid)

    def pause(self, eid: str, client: str = ANONYMOUS) -> dict[str, Any]:
        return self._pause(eid, True, client)

    def resume(self, eid: str, client: str = ANONYMOUS) -> dict[str, Any]:
        return self._pause(eid, False, client)

    def _pause(self, eid: str, pause: bool, client: str) -> dict[str, Any]:
        row = self._row(eid)
        want, have = ("running", "paused") if pause else ("paused", "running")
        if row.status != want:
            raise Conflict(f"experiment {eid} is {row.status}; {'pause' if pause else 'resume'} needs it {want}")
        lv = self._live(eid, row)
        if lv.session is not None:
            self._claim(eid, lv, client)
            with self._slot(lv):
                self._send(lv, msg.Pause() if pause else msg.Resume())
        elif lv.offline is not None:
            (lv.offline.pause if pause else lv.offline.resume)()
        lv.paused = pause
        self._update(eid, status=have)
        return self.describe(eid)

    def stop(self, eid: str) -> dict[str, Any]:
        row = self._row(eid)
        if row.status not in ACTIVE:
            raise Conflict(f"experiment {eid} is {row.status}; only a running or paused experiment stops")
        lv = self._live(eid, row)
        lv.stop_asked = True
        if lv.session is not None:
            lv.session.stop()
        elif lv.offline is not None:
            lv.offline.stop()
        self._poll(eid, lv, final=True)
        return self.describe(eid)

    def estop(self) -> list[str]:
        """Stop every realtime experiment at once (the e-stop); returns their ids."""
        with self._lock:
            items = [(eid, lv) for eid, lv in self.live.items() if lv.session is not None and lv.session.running]
        for _eid, lv in items:
            lv.stop_asked, lv.stop_reason = True, "stopped by the e-stop"
        # every session of the manager: these experiments', a realtime batch's run, and any
        # still starting (it stops once started; Lab.start records it)
        self.sessions.stop_all()
        for eid, lv in items:
            self._poll(eid, lv, final=True)
        return [eid for eid, _ in items]

    def delete(self, eid: str) -> None:
        row = self._row(eid)
        if row.status in ACTIVE:
            raise Conflict(f"experiment {eid} is {row.status}; stop it before deleting it")
        self.store.delete(eid)
        with self._lock:
            self.live.pop(eid, None)
        shutil.rmtree(self.folder(eid), ignore_errors=True)

    def page(self, status: list[str] | None = None, scenario: str | None = None, since: dt.datetime | None = None,
             until: dt.datetime | None = None, limit: int = 50, offset: int = 0) -> dict[str, Any]:
        rows, total = self.store.page(status, scenario, since, until, limit, offset)
        items = []
        for r in rows:
            d = r.to_dict()
            for k in ("owner", "request", "loop", "gains"):
                d.pop(k, None)
            items.append(d)
        return {"items": items, "total": total, "limit": limit, "offset": offset}

    # -- what the dashboard reads: the same service the routes call, no internals --------------
    def session_of(self, eid: str) -> Session | None:
        """The realtime session of an experiment running here, else None."""
        with self._lock:
            lv = self.live.get(eid)
        return lv.session if lv is not None else None

    def realtime_ids(self) -> list[str]:
        """The experiments with a realtime session here, in the order they were made."""
        with self._lock:
            return [eid for eid, lv in self.live.items() if lv.session is not None]

    def controls(self, eid: str) -> tuple[Any, dict[str, Any], dict[str, dict[str, Any]]] | None:
        """(the law's gain schema, the gains in force, the walls) of an experiment this process
        knows, else None (copies: the caller may keep them)."""
        with self._lock:
            lv = self.live.get(eid)
            return None if lv is None else (lv.schema, dict(lv.gains), dict(lv.walls))

    def scenario_ids(self) -> list[str]:
        """Every scenario id this server runs: the built-in ones, then the stored ones."""
        builtin = scenarios.available()
        return builtin + [s for s in self.store.scenario_ids() if s not in builtin]

    def scenario_of(self, eid: str) -> tuple[dict[str, Any], float]:
        """(the experiment's scenario as stored, JSON; its rate [Hz], 0 for a simulate run that
        keeps the scenario's); :class:`NotFound` for an unknown id."""
        row = self._row(eid)
        return row.request["scenario"], float(row.rate_hz)

    def latest(self, eid: str) -> tuple[str, dict[str, Any] | None]:
        """The status and the newest telemetry sample (by name) of an experiment, for streams."""
        with self._lock:
            lv = self.live.get(eid)
        s = lv.session if lv is not None else None
        if s is None or not len(s.live.buf):
            return self._row(eid).status, None
        row = np.array(s.live.buf[-1])
        out: dict[str, Any] = {}
        for name, w in s.layout.columns:
            v = row[s.layout.slice(name)]
            vals = [float(x) if np.isfinite(x) else None for x in v]
            out[name] = vals[0] if w == 1 else vals
        return ("paused" if lv is not None and lv.paused else "running"), out

    # -- data --------------------------------------------------------------------------------
    def data(self, eid: str, fmt: str, signals: list[str] | None, t0: float | None,
             t1: float | None) -> Iterator[bytes]:
        self._row(eid)
        path = self.folder(eid) / "recording.mcap"
        if not path.exists() or recording.file_size(path) == 0:
            raise NotFound(f"experiment {eid} has no recording yet")
        try:
            rec = recording.info(path)
            recording.select(rec.layout, signals)
            return exports.export(path, fmt, signals, t0, t1)
        except recording.RecordingError as exc:
            raise BadRequest(str(exc)) from None

    # -- the monitor -------------------------------------------------------------------------
    def _watch(self) -> None:
        while not self._stop.wait(self.monitor_period):
            with self._lock:
                items = [(eid, lv) for eid, lv in self.live.items() if lv.session is not None or lv.offline is not None]
            for eid, lv in items:
                try:
                    self._poll(eid, lv)
                except Exception:  # the monitor must go on; the next poll retries
                    import traceback

                    traceback.print_exc()

    def _poll(self, eid: str, lv: Live, final: bool = False) -> None:
        with lv.lock:
            if lv.session is not None:
                s = lv.session
                s.pump()
                if s.running and not final:
                    now = time.monotonic()
                    if s.spec.duration and now - lv.progress_written > 1.0:  # the store's copy, once a second
                        lv.progress_written = now
                        self._update(eid, progress=self._progress_of(s))
                    return
                s.wait(10)
                summary = s.finish()
                status, reason = "finished", None
                if s.failed:
                    status = "failed"
                    reason = summary.get("error") or f"stopped: {summary.get('stop_reason')}"
                    if s.faults:
                        reason += "; faults: " + ", ".join(f["fault"] for f in s.faults)
                elif lv.stop_asked or summary.get("stop_reason") == "stopped":
                    status, reason = "stopped", lv.stop_reason
                metrics = {k: v for k, v in summary.items() if k not in ("loop", "faults", "files", "os_realtime")}
                self._update(eid, status=status, reason=reason, ended_at=utcnow(), metrics=jsonable(metrics),
                                  loop=jsonable(summary.get("loop", {})), faults=list(s.faults),
                                  progress=1.0 if status == "finished" else self._progress_of(s),
                                  recording_bytes=recording.file_size(self.folder(eid) / "recording.mcap"),
                                  recording_error=summary.get("recording_error"))
                (self.folder(eid) / "telemetry.f64").unlink(missing_ok=True)  # the MCAP file is the record
                lv.session = None
                self.sessions.sessions.pop(eid, None)
            elif lv.offline is not None:
                run = lv.offline
                if run.alive and not final:
                    now = time.monotonic()
                    if not lv.paused and now - lv.progress_written > 1.0:
                        lv.progress_written = now
                        self._update(eid, progress=run.progress)
                    return
                run.proc.join(5)
                if lv.stop_asked:
                    status, reason, summary = "stopped", "stopped by request (a simulate run keeps no partial " \
                        "recording)", {}
                else:
                    summary = run.summary()
                    status = "failed" if "error" in summary else "finished"
                    reason = summary.get("error")
                metrics = {k: v for k, v in summary.items() if k not in ("trace", "files")}
                self._update(eid, status=status, reason=reason, ended_at=utcnow(), metrics=jsonable(metrics),
                                  progress=run.progress,
                                  recording_bytes=recording.file_size(self.folder(eid) / "recording.mcap"))
                lv.offline = None

    @staticmethod
    def _progress_of(s: Session) -> float:
        if not s.spec.duration or not len(s.live.buf):
            return 0.0
        return float(min(1.0, s.live.buf[-1, 0] / s.spec.duration))

    def close(self) -> None:
        """Stop every running experiment (recordings closed, the store updated) and the monitor;
        running batches stop where they are (resumed by the next server)."""
        self.batches.close()
        with self._lock:
            items = list(self.live.items())
        for eid, lv in items:
            if lv.session is not None or lv.offline is not None:
                lv.stop_asked = True
                try:
                    if lv.session is not None:
                        lv.session.stop()
                    elif lv.offline is not None:
                        lv.offline.stop()
                    self._poll(eid, lv, final=True)
                except Exception:
                    self._update(eid, status="failed", reason=INTERRUPTED, ended_at=utcnow())
        self._stop.set()
        self._monitor.join(2)
        self.sessions.close()
        self.store.close()


__all__ = ["Lab"]
