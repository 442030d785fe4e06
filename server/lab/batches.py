"""The server's batches: each stored (``batches``, ``batch_runs``), run on a thread of its own by
the engines of :mod:`server.batches`, cancelled on request, and resumed after a restart
without re-running the runs already stored. The REST routes (:mod:`server.api.batches`) call
this manager only."""

from __future__ import annotations

import threading
from typing import Any

from scenarios.batch import BatchSpec

from ..batches import probe_realtime, run_batch


class NotRunning(Exception):
    """A command for a running batch given to one that is not (the API answers 409)."""


class BatchManager:
    """The server's batches: each runs on a thread of its own over a local process pool, its
    rows stored as each run finishes (:meth:`server.store.Store.put_run`). On start it resumes
    this owner's batches a stopped server left running, without re-running stored runs."""

    def __init__(self, store: Any, workers: int | None = None, sessions: Any = None, files: Any = None):
        import os

        self.store = store
        self.files = files  # the directory a batch from a client may name files in (scenarios.files)
        self.sessions = sessions  # the server's SessionManager: realtime batches take their turn on the device
        self.workers = workers or max(1, (os.cpu_count() or 2) - 1)  # a core for the server and the loop
        self._threads: dict[str, tuple[threading.Thread, threading.Event, threading.Event]] = {}
        self._lock = threading.Lock()
        self.resumed = self.store.interrupted_batches()
        for bid in self.resumed:
            self._start(bid)

    def submit(self, spec: BatchSpec) -> dict[str, Any]:
        """Store a validated batch and start it; its description."""
        import secrets

        from ..store import BatchRow, utcnow

        total = len(spec.runs(self.files))  # validates every run first: nothing is stored for a bad batch
        if spec.mode == "realtime":
            probe_realtime(spec, self.files)
        bid = "b" + utcnow().strftime("%Y%m%d-%H%M%S-") + secrets.token_hex(3)
        self.store.add_batch(BatchRow(id=bid, name=spec.name, status="running", spec=spec.model_dump(mode="json"),
                                      total=total, created_at=utcnow(), started_at=utcnow()))
        self._start(bid)
        return self.describe(bid, results=False)

    def _start(self, bid: str) -> None:
        stop, cancel = threading.Event(), threading.Event()
        t = threading.Thread(target=self._run, args=(bid, stop, cancel), name=f"batch-{bid}", daemon=True)
        with self._lock:
            self._threads[bid] = (t, stop, cancel)
        t.start()

    def _run(self, bid: str, stop: threading.Event, cancel: threading.Event) -> None:
        from ..store import utcnow

        row = self.store.batch(bid)
        spec = BatchSpec.model_validate(row.spec)
        skip = {r.index for r in self.store.runs(bid)}

        def store_row(r: dict[str, Any]) -> None:
            params = {k: v for k, v in r.items() if k in spec_params}
            metrics = {k: v for k, v in r.items() if k not in spec_params and k not in ("index", "status", "reason")}
            self.store.put_run(bid, r["index"], r["status"], r["reason"], params, metrics)

        spec_params = set().union(*(set(r) for r in spec.expand()))
        try:
            run_batch(spec, self.workers, on_row=store_row, skip=skip, stop=stop, keep=False, sessions=self.sessions,
                      files=self.files)
        except Exception as exc:
            self.store.update_batch(bid, status="failed", reason=f"{type(exc).__name__}: {exc}", ended_at=utcnow())
            return
        if cancel.is_set():
            self.store.update_batch(bid, status="cancelled", reason="cancelled by request", ended_at=utcnow())
        elif not stop.is_set():
            self.store.update_batch(bid, status="finished", ended_at=utcnow())
        # stopped with the server: left "running", the next server resumes it

    def cancel(self, bid: str) -> dict[str, Any]:
        row = self.store.batch(bid)
        with self._lock:
            entry = self._threads.get(bid)
        if row.status != "running" or entry is None:
            raise NotRunning(f"batch {bid!r} is {row.status}: only a running batch can be cancelled")
        t, stop, cancel = entry
        cancel.set()
        stop.set()
        t.join(30)
        return self.describe(bid, results=False)

    def describe(self, bid: str, results: bool = True) -> dict[str, Any]:
        """Status, done/total, failed, ETA [s] and (``results``) the rows so far."""
        from ..store import utcnow

        row = self.store.batch(bid)
        done, failed = self.store.run_counts(bid)
        d = row.to_dict()
        d.pop("owner", None)
        d.update(done=done, failed=failed)
        eta = None
        if row.status == "running" and row.started_at is not None and done:
            elapsed = (utcnow() - row.started_at).total_seconds()
            eta = round(elapsed / done * (row.total - done), 1)
        d["eta_s"] = eta
        d["progress"] = done / row.total if row.total else 1.0
        if results:
            d["results"] = [r.row() for r in self.store.runs(bid)]
        d["links"] = {f: f"/api/batches/{bid}/results?format={f}" for f in ("csv", "parquet", "json")}
        spec = BatchSpec.model_validate(row.spec)
        names = [*spec.metrics, *spec.expressions] if spec.metrics else []
        if not names and done:  # every summary key: those of the first stored run
            names = list(self.store.runs(bid)[0].metrics)
        d["figures"] = {m: f"/api/batches/{bid}/figures/{m}.png" for m in names}
        return d

    def close(self) -> None:
        """The server stops: runs under way end, the batches stay "running" to be resumed."""
        with self._lock:
            entries = list(self._threads.values())
        for _, stop, _ in entries:
            stop.set()
        for t, _, _ in entries:
            t.join(10)


__all__ = ["BatchManager", "NotRunning"]
