"""The REST API's *simulate* mode: one offline run in a background process of its own.

:func:`start` spawns the process. It builds the scenario, runs :func:`scenarios.run.run`
(reporting the fraction done in a shared value), writes the recording
(``recording.mcap``, the same format as a realtime recording) and ``summary.json`` into the
experiment's folder, and exits. The server polls :class:`OfflineRun` for progress and the end.
A failure is written to ``summary.json`` as ``{"error": ...}``, never lost with the process.
"""

from __future__ import annotations

import json
import multiprocessing as mp
import os
import signal
import traceback
from pathlib import Path
from typing import Any

import numpy as np

from .store.layout import Layout


def result_layout(res: Any) -> tuple[Layout, np.ndarray]:
    """The blocks of a :class:`sim.result.SimResult` as a telemetry layout, and its rows."""
    n = len(res.t)
    parts: list[tuple[str, np.ndarray]] = [("t", res.t.reshape(n, 1))]
    for key in ("q", "qd", "tau", "tau_cmd", "x", "ref", "z"):
        a = np.asarray(getattr(res, key), float).reshape(n, -1)
        if a.shape[1]:
            parts.append((key, a))
    for key, arr in res.diag.items():
        a = np.asarray(arr, float).reshape(n, -1)
        if a.shape[1]:
            parts.append((f"diag.{key}", a))
    layout = Layout([(k, a.shape[1]) for k, a in parts])
    return layout, np.hstack([a for _, a in parts]) if parts else np.zeros((n, 0))


def _child(scenario: dict[str, Any], out: str, progress: Any, start_ns: int, meta: dict[str, Any]) -> None:
    """The run's process (started through :func:`server.realtime.lifeline.run`: it ends with the server,
    however that dies)."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # the server stops it (SIGTERM)
    folder = Path(out)
    summary_path = folder / "summary.json"
    try:
        import scenarios
        from scenarios.run import run

        from .realtime.offline import simulate_teleop
        from .store import recording

        sc = scenarios.parse(scenario)

        def report(frac: float) -> None:
            progress.value = float(frac)

        outcome = run(sc, progress=report, teleop=simulate_teleop)
        layout, rows = result_layout(outcome.result)
        size = recording.write_rows(folder / "recording.mcap", layout,
                                    (rows[i:i + 4096] for i in range(0, len(rows), 4096)), start_ns, meta)
        summary = {**outcome.summary, "recording_bytes": size}
        if outcome.failed:
            summary["error"] = outcome.failed
        progress.value = 1.0
    except BaseException as exc:  # written down, never lost with the process
        summary = {"error": f"{type(exc).__name__}: {exc}", "trace": traceback.format_exc()}
    tmp = summary_path.with_suffix(".tmp")
    tmp.write_text(json.dumps(summary, indent=2, default=str))
    os.replace(tmp, summary_path)


class OfflineRun:
    """One simulate-mode run in its own process: ``progress`` (0..1), ``alive``, ``pause()``,
    ``resume()`` (SIGSTOP/SIGCONT), ``stop()`` and, once ended, ``summary()``."""

    def __init__(self, scenario: dict[str, Any], out: str | Path, start_ns: int, meta: dict[str, Any]):
        ctx = mp.get_context("spawn")
        self.out = Path(out)
        self.out.mkdir(parents=True, exist_ok=True)
        self._progress = ctx.Value("d", 0.0, lock=False)
        from .realtime import lifeline

        self.proc = ctx.Process(target=lifeline.run, args=(lifeline.reader(), 0.0, "server.offline:_child", scenario,
                                                           str(self.out), self._progress, start_ns, meta),
                                name="teletune-simulate", daemon=True)
        self.stopped = False

    def start(self) -> OfflineRun:
        self.proc.start()
        return self

    @property
    def progress(self) -> float:
        return float(self._progress.value)

    @property
    def alive(self) -> bool:
        return self.proc.is_alive()

    def pause(self) -> None:
        if self.proc.pid and self.alive:
            os.kill(self.proc.pid, signal.SIGSTOP)

    def resume(self) -> None:
        if self.proc.pid and self.alive:
            os.kill(self.proc.pid, signal.SIGCONT)

    def stop(self, timeout: float = 5.0) -> None:
        """End the run now (it keeps no partial recording: an offline run writes it at its end)."""
        self.stopped = True
        if self.alive:
            self.resume()
            self.proc.terminate()
            self.proc.join(timeout)
            if self.alive:
                self.proc.kill()
                self.proc.join(timeout)

    def summary(self) -> dict[str, Any]:
        """What the run wrote; a process that died without writing gives its exit code."""
        path = self.out / "summary.json"
        if path.exists():
            return dict(json.loads(path.read_text()))
        return {"error": f"the simulation process ended with exit code {self.proc.exitcode} and wrote no summary"}


__all__ = ["OfflineRun", "result_layout"]
