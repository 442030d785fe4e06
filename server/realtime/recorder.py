"""Recording the worker's telemetry to disk, and the loop statistics.

:class:`Recorder` is a thread in the parent that reads every record from the shared ring
(``server.realtime.telemetry``) and appends it to ``telemetry.f64`` (raw float64 rows, so a crash
loses nothing already read); ``finish()`` writes ``timeseries.csv`` with the column names and
returns the rows. It keeps reading after the worker has died, so the state at death is kept.

:func:`loop_stats` computes the statistics issue 5 names from the recorded columns: ticks,
rate, period p50/p99/max, wake lateness p50/p99, compute p99, missed ticks and the longest run
of misses (the worker counts a tick as missed when it wakes more than 0.1 T after its
deadline; such a tick is skipped, so its period shows as > 1.1 T).
"""

from __future__ import annotations

import collections
import csv
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np

from .telemetry import Reader, Ring


class Recorder:
    """Reads the ring every ``period`` s into ``telemetry.f64`` and, given an ``mcap`` sink
    (:class:`server.store.recording.McapSink`), into the experiment's MCAP recording, whose chunk is
    closed and handed to the OS at every pass. A write to the MCAP file that fails (a full
    disk) stops the recording with ``error`` set; reading the ring, the live statistics and the
    control loop go on."""

    def __init__(self, ring: Ring, columns: list[str], folder: str | Path, period: float = 0.05,
                 mcap: Any = None):
        self.reader = Reader(ring, 0)
        self.mcap = mcap
        self.error: str | None = None
        self.raw_ok = True
        self.columns = columns
        self.folder = Path(folder)
        self.folder.mkdir(parents=True, exist_ok=True)
        self.path = self.folder / "telemetry.f64"
        self.fh = self.path.open("wb")
        self.period = period
        self.rows = 0
        self.lost = 0
        self._stop = threading.Event()
        #: worker events for the MCAP file, written by the recorder's thread (deque: append and
        #: popleft are atomic, so the caller never takes a lock)
        self._events: collections.deque[dict[str, Any]] = collections.deque()
        self._thread = threading.Thread(target=self._run, name="teletune-recorder", daemon=True)
        self.callbacks: list[Any] = []

    def start(self) -> Recorder:
        self._thread.start()
        return self

    def _drain(self) -> None:
        while True:
            b = self.reader.read(max_rows=8192)
            self.lost += b.lost
            if len(b.rows) == 0:
                return
            if self.raw_ok:
                self.raw_ok = self._guard(b.rows.tofile, self.fh)
            self.rows += len(b.rows)
            if self.mcap is not None and self.error is None:
                self._guard(self.mcap.write, b.rows)
            for cb in self.callbacks:
                cb(b.rows)

    def _guard(self, op: Any, *args: Any) -> bool:
        """Run a write; one that fails (a full disk) stops the recording with ``error`` set."""
        try:
            op(*args)
            return True
        except OSError as exc:
            if self.error is None:
                self.error = f"the recording stopped at {self.rows} rows: {exc.strerror or exc}; control went on"
            if self.mcap is not None:
                self.mcap.abandon()
            return False

    def event(self, ev: dict[str, Any]) -> None:
        """Record a worker event in the MCAP file (the events channel): queued here and written
        by the recorder's thread at its next pass, stamped with the newest row written before
        it. The caller never waits for the file: it is the event pump, and a command waits on
        it for its Applied event (before, a write held up by the disk or a starved process
        held the pump, and with it a Pause from the dashboard, for tens of seconds)."""
        if self.mcap is not None and self.error is None:
            self._events.append(ev)

    def _write_events(self) -> None:
        while self._events:
            ev = self._events.popleft()
            if self.mcap is not None and self.error is None:
                self._guard(self.mcap.event, ev)

    def _flush(self) -> None:
        if self.raw_ok:
            self.raw_ok = self._guard(self.fh.flush)
        if self.mcap is not None and self.error is None:
            self._guard(self.mcap.flush)

    def _run(self) -> None:
        while True:
            stopping = self._stop.is_set()  # one more pass after the stop: what came last
            # the only writer of both files (event() only queues; finish() joins this thread first)
            self._write_events()
            self._drain()
            self._flush()
            if stopping:
                return
            time.sleep(self.period)

    def finish(self, csv_name: str | None = "timeseries.csv") -> np.ndarray:
        self._stop.set()
        self._thread.join()
        self._guard(self.fh.close)
        self._write_events()  # those that came after the thread's last pass
        if self.mcap is not None and self.error is None:
            self._guard(self.mcap.close)
        data = self.rows_on_disk()
        if csv_name:
            with (self.folder / csv_name).open("w", newline="") as fh:
                w = csv.writer(fh)
                w.writerow(self.columns)
                for row in data:
                    w.writerow([repr(float(v)) for v in row])
        return data


    def rows_on_disk(self) -> np.ndarray:
        """The raw rows, memory-mapped (the pages stay the OS's, so a long run's rows do not
        have to fit in memory)."""
        width = len(self.columns)
        n = self.path.stat().st_size // (8 * width) if self.path.exists() else 0
        if n == 0:
            return np.zeros((0, width))
        return np.memmap(self.path, dtype=np.float64, mode="r", shape=(n, width))


def loop_stats(data: np.ndarray, columns: list[str], rate: float, missed: int | None = None) -> dict[str, Any]:
    """The ``loop`` object of ``teletune run --realtime --json`` and of the REST API.

    ``missed``: the worker's final count (it includes deadlines skipped after the last
    recorded tick); default: the last record's."""
    c = {name: i for i, name in enumerate(columns)}
    if len(data) == 0:
        return {"ticks": 0, "rate_hz": 0.0, "period_p50_us": None, "period_p99_us": None, "period_max_us": None,
                "wake_late_p50_us": None, "wake_late_p99_us": None, "compute_p99_us": None,
                "missed_ticks": 0, "longest_miss_run": 0}
    wall = data[:, c["wall"]]
    period = np.diff(wall) * 1e6
    late = data[:, c["late_us"]]
    comp = data[:, c["compute_us"]]
    span = wall[-1] - wall[0]

    def pct(a: np.ndarray, *p: float) -> list[float | None]:
        # one call (one partition of the column) for all of its percentiles
        return [float(v) for v in np.percentile(a, p)] if len(a) else [None] * len(p)

    (period_p50, period_p99), (late_p50, late_p99) = pct(period, 50, 99), pct(late, 50, 99)
    return {
        "ticks": len(data),
        "rate_hz": float((len(data) - 1) / span) if span > 0 else float(rate),
        "period_p50_us": period_p50, "period_p99_us": period_p99,
        "period_max_us": float(period.max()) if len(period) else None,
        "wake_late_p50_us": late_p50, "wake_late_p99_us": late_p99,
        "compute_p99_us": pct(comp, 99)[0],
        "busy_p99_us": pct(data[1:, c["busy_us"]], 99)[0] if "busy_us" in c else None,
        "missed_ticks": int(data[-1, c["missed"]] if missed is None else missed),
        "longest_miss_run": int(data[:, c["miss_run"]].max()),
    }


class LiveStats:
    """Loop statistics over the most recent records (a sliding window, every column in ``buf``),
    for live display: the command line's progress bar, the dashboard and
    ``GET /api/experiments/{id}``.

    The statistics are computed once per :meth:`update` (the recorder's pass, every 50 ms), at
    the first read after it, not once per reader: a status GET at 200/s then costs a dict copy
    instead of six percentiles over the window (which was half of the server's interpreter
    time under the REST benchmark's load). Thread-safe: the recorder's thread updates, the
    API's event loop and the dashboard read."""

    def __init__(self, columns: list[str], rate: float, window_s: float = 1.0):
        self.columns, self.rate = columns, rate
        self.window = max(2, int(rate * window_s))
        self.buf = np.zeros((0, len(columns)))
        self._lock = threading.Lock()
        self._version = 0
        self._cached: tuple[int, dict[str, Any]] | None = None

    def update(self, rows: np.ndarray) -> None:
        """Append the recorder's new rows to the window."""
        buf = np.vstack([self.buf, rows])[-self.window :]
        with self._lock:
            self.buf = buf
            self._version += 1

    def stats(self) -> dict[str, Any]:
        """:func:`loop_stats` of the window as of the last update (a copy, the caller's to keep)."""
        with self._lock:
            version, buf, cached = self._version, self.buf, self._cached
        if cached is None or cached[0] != version:
            cached = (version, loop_stats(buf, self.columns, self.rate))
            with self._lock:
                if self._version == version:
                    self._cached = cached
        return dict(cached[1])

    def line(self) -> str:
        s = self.stats()
        if not s["ticks"]:
            return ""
        return (f"{s['rate_hz']:.0f} Hz, missed {s['missed_ticks']}, late p99 {s['wake_late_p99_us']:.0f} us, "
                f"compute p99 {s['compute_p99_us']:.0f} us")
