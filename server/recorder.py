"""Recording the worker's telemetry to disk, and the loop statistics.

:class:`Recorder` is a thread in the parent that reads every record from the shared ring
(``server.telemetry``) and appends it to ``telemetry.f64`` (raw float64 rows, so a crash
loses nothing already read); ``finish()`` writes ``timeseries.csv`` with the column names and
returns the rows. It keeps reading after the worker has died, so the state at death is kept.

:func:`loop_stats` computes the statistics issue 5 names from the recorded columns: ticks,
rate, period p50/p99/max, wake lateness p50/p99, compute p99, missed ticks and the longest run
of misses (the worker counts a tick as missed when it wakes more than 0.1 T after its
deadline; such a tick is skipped, so its period shows as > 1.1 T).
"""

from __future__ import annotations

import csv
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np

from .telemetry import Reader, Ring


class Recorder:
    def __init__(self, ring: Ring, columns: list[str], folder: str | Path, period: float = 0.05):
        self.reader = Reader(ring, 0)
        self.columns = columns
        self.folder = Path(folder)
        self.folder.mkdir(parents=True, exist_ok=True)
        self.path = self.folder / "telemetry.f64"
        self.fh = self.path.open("wb")
        self.period = period
        self.rows = 0
        self.lost = 0
        self._stop = threading.Event()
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
            b.rows.tofile(self.fh)
            self.rows += len(b.rows)
            for cb in self.callbacks:
                cb(b.rows)

    def _run(self) -> None:
        while not self._stop.is_set():
            self._drain()
            self.fh.flush()
            time.sleep(self.period)
        self._drain()

    def finish(self, csv_name: str | None = "timeseries.csv") -> np.ndarray:
        self._stop.set()
        self._thread.join()
        self.fh.close()
        data = np.fromfile(self.path, dtype=np.float64).reshape(-1, len(self.columns))
        if csv_name:
            with (self.folder / csv_name).open("w", newline="") as fh:
                w = csv.writer(fh)
                w.writerow(self.columns)
                for row in data:
                    w.writerow([repr(float(v)) for v in row])
        return data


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

    def pct(a: np.ndarray, p: float) -> float | None:
        return float(np.percentile(a, p)) if len(a) else None

    return {
        "ticks": len(data),
        "rate_hz": float((len(data) - 1) / span) if span > 0 else float(rate),
        "period_p50_us": pct(period, 50), "period_p99_us": pct(period, 99),
        "period_max_us": float(period.max()) if len(period) else None,
        "wake_late_p50_us": pct(late, 50), "wake_late_p99_us": pct(late, 99),
        "compute_p99_us": pct(comp, 99),
        "busy_p99_us": pct(data[1:, c["busy_us"]], 99) if "busy_us" in c else None,
        "missed_ticks": int(data[-1, c["missed"]] if missed is None else missed),
        "longest_miss_run": int(data[:, c["miss_run"]].max()),
    }


class LiveStats:
    """Loop statistics over the most recent records (a sliding window), for live display:
    the command line's progress bar now, the dashboard and ``GET /api/experiments/{id}`` later."""

    def __init__(self, columns: list[str], rate: float, window_s: float = 1.0):
        self.columns, self.rate = columns, rate
        self.window = max(2, int(rate * window_s))
        self.buf = np.zeros((0, len(columns)))

    def update(self, rows: np.ndarray) -> None:
        self.buf = np.vstack([self.buf, rows])[-self.window :]

    def stats(self) -> dict[str, Any]:
        return loop_stats(self.buf, self.columns, self.rate)

    def line(self) -> str:
        s = self.stats()
        if not s["ticks"]:
            return ""
        return (f"{s['rate_hz']:.0f} Hz, missed {s['missed_ticks']}, late p99 {s['wake_late_p99_us']:.0f} us, "
                f"compute p99 {s['compute_p99_us']:.0f} us")
