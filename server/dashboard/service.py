"""The viser dashboard: the arms in 3D, live gain sliders, walls, mouse teleoperation, plots,
status and replay, one page per browser.

The dashboard computes no control. It sends the same typed commands as the REST API, through
the same :class:`server.lab.Lab` (create, start, pause, stop, e-stop, gains, walls, operator
target, fault reset), and it reads each running experiment's telemetry as the session's
recorder delivers it (:attr:`server.realtime.session.Session.on_rows`): a rolling window of
:data:`WINDOW_S` seconds per experiment, and the newest tick straight from the worker's shared
ring. The scene shows the newest sample only, at up to ``fps`` (60) frames a second; each
frame is one batched update (``client.atomic()``).

Each browser (a viser client) has its own panel and scene, so each watches or replays on its
own. Its commands go out as the lease client ``viser-<client id>``: while another client holds
an experiment's operator lease, this client's controls are read-only and its panel names the
holder. A client that closes its page releases its lease; the loop runs on, and the slave
holds where the operator left it. The e-stop button works for everyone, always.

Gain sliders come from the law's gain schema (:class:`controllers.base.GainSchema`): one slider
per component (``Kr[1]``, ``Kr[2]``, ... for a diagonal gain, ``ks`` for a scalar), its label
starting with the schema name; a gain the schema marks ``log_scale`` moves in log10. A slider
spans the schema's lower bound to the smaller of its upper bound and 10x the value at the
start (so it is fine enough to tune); the REST API takes any value in the schema's range.
Changes go to the worker rate-limited: the newest value at most every
:data:`COMMAND_PERIOD_S`.

Modules of this package: ``service`` holds :class:`Dashboard` (the viser server, the clients, the frame loop,
the per-experiment feeds); :mod:`server.dashboard.client` one browser's panel and scene
(:class:`ClientView`); :mod:`server.dashboard.parts` the parts without viser (the telemetry
window, the command throttle, what an experiment looks like, replay, the plots and the live
stability checks); :mod:`server.dashboard.views` the display geometry. Replay reads a finished
experiment's MCAP recording.
"""

from __future__ import annotations

import collections
import threading
import time
from typing import Any

import numpy as np

from ..lab import Lab
from ..realtime.telemetry import Layout
from .client import ClientView
from .parts import (
    COMMAND_PERIOD_S,
    DUTY,
    WINDOW_S,
    Feed,
    Replay,
    Scene,
    Throttle,
    client_name,
    conditions,
    plot_specs,
)


class Dashboard:
    """See the module docstring. ``api_url`` is the REST server's base URL (for download
    links)."""

    def __init__(self, lab: Lab, host: str = "127.0.0.1", port: int = 8080, api_url: str = "",
                 fps: float = 60.0, plot_hz: float = 30.0):
        import viser

        self.lab = lab
        self.api_url = api_url.rstrip("/")
        self.fps, self.plot_hz = fps, plot_hz
        self.server = viser.ViserServer(host=host, port=port, label="teletune", verbose=False)
        shown = f"[{host}]" if ":" in host else host
        self.url = f"http://{shown}:{self.server.get_port()}"
        self.clients: dict[int, ClientView] = {}
        self.feeds: dict[str, Feed] = {}
        self.scenes: dict[str, Scene] = {}
        self._geo: dict[tuple[int, float, bool], dict[str, np.ndarray]] = {}
        self._lock = threading.RLock()
        self._stop = threading.Event()
        #: (send time, telemetry-to-scene latency) of the frames sent [s], CLOCK_MONOTONIC: from the
        #: wake of the newest tick drawn to the frame's hand-over to viser
        self.latency: collections.deque[tuple[float, float]] = collections.deque(maxlen=20000)
        self.frames = 0
        self.server.on_client_connect(self._connect)
        self.server.on_client_disconnect(self._disconnect)
        self._thread = threading.Thread(target=self._run, name="teletune-dashboard", daemon=True)
        self._thread.start()

    # -- clients ---------------------------------------------------------------------------
    def _connect(self, client: Any) -> None:
        cv = ClientView(self, client)
        with self._lock:
            self.clients[client.client_id] = cv

    def _disconnect(self, client: Any) -> None:
        with self._lock:
            cv = self.clients.pop(client.client_id, None)
        if cv is not None:
            cv.close()

    # -- telemetry -------------------------------------------------------------------------
    def feed(self, eid: str) -> Feed | None:
        """The rolling window of a running realtime experiment (attached on first use)."""
        with self._lock:
            f = self.feeds.get(eid)
            if f is not None:
                return f
            s = self.lab.session_of(eid)
            if s is None:
                return None
            f = Feed(s.layout, s.spec.rate, lambda: s.clock_t0_ns, s.handle.ring)
            if len(s.live.buf):
                f.push(np.asarray(s.live.buf))
            s.on_rows.append(f.push)
            self.feeds[eid] = f
            return f

    def scene_of(self, eid: str, layout: Layout, rate: float) -> Scene:
        with self._lock:
            sc = self.scenes.get(eid)
        if sc is None:
            scenario, _rate = self.lab.scenario_of(eid)
            sc = Scene.of(scenario, layout, rate)
            with self._lock:
                self.scenes[eid] = sc
        return sc

    def active(self) -> str | None:
        """The newest running realtime experiment, if any."""
        ids = self.lab.realtime_ids()
        return ids[-1] if ids else None

    def geometry(self, sc: Scene, row: np.ndarray, overlay: bool) -> dict[str, np.ndarray]:
        """The scene points of every arm of ``sc`` at telemetry ``row``, computed once per tick
        for all the clients that draw it."""
        key = (id(sc), float(row[sc.layout.index("t")]), overlay)
        with self._lock:
            hit = self._geo.get(key)
        if hit is not None:
            return hit
        q = sc.block(row, "q")
        out = {}
        for name, view in sc.views.items():
            if name == "arm":
                out[name] = view.points(q)
            elif name == "master":
                ov = sc.overlay
                out[name] = ov.points(q[: sc.n1]) if overlay and ov is not None else view.points(q[: sc.n1])
            else:
                out[name] = view.points(q[sc.n1:])
        with self._lock:
            if len(self._geo) > 64:
                self._geo.clear()
            self._geo[key] = out
        return out

    def _run(self) -> None:
        """The frame loop: at most ``fps`` a second, and never busier than :data:`DUTY` of the
        time (the frames of several browsers must leave the interpreter to viser's sender, the
        API and the recorder): with many clients, each gets fewer frames, never late ones."""
        period = 1.0 / self.fps
        next_t = time.monotonic()
        last_plot = last_slow = 0.0
        while not self._stop.is_set():
            t0 = time.monotonic()
            plots = t0 - last_plot >= 1.0 / self.plot_hz
            slow = t0 - last_slow >= 0.25
            last_plot = t0 if plots else last_plot
            last_slow = t0 if slow else last_slow
            with self._lock:
                clients = list(self.clients.values())
                for eid in [e for e in self.feeds if self.lab.session_of(e) is None]:
                    self.feeds.pop(eid, None)
            for cv in clients:
                try:
                    cv.frame(plots, slow)
                except Exception:  # one client's failure must not stop the others' frames
                    import traceback

                    traceback.print_exc()
            now = time.monotonic()
            next_t = max(next_t + period, now + (now - t0) * (1.0 / DUTY - 1.0))
            self._stop.wait(max(0.0, next_t - now))

    def stats(self, since_s: float | None = None) -> dict[str, Any]:
        """Clients, frames and the telemetry-to-scene latency [ms] of the frames sent since
        ``since_s`` (CLOCK_MONOTONIC [s]; default all kept)."""
        lat = np.array([lt for t, lt in list(self.latency) if since_s is None or t >= since_s]) * 1e3
        with self._lock:
            views = [cv.describe() for cv in self.clients.values()]
        return {"url": self.url, "clients": len(self.clients), "frames": self.frames, "views": views,
                "latency_p50_ms": float(np.percentile(lat, 50)) if len(lat) else None,
                "latency_p95_ms": float(np.percentile(lat, 95)) if len(lat) else None}

    def close(self) -> None:
        self._stop.set()
        self._thread.join(2)
        for cv in list(self.clients.values()):
            cv.close()
        self.server.stop()


__all__ = ["COMMAND_PERIOD_S", "WINDOW_S", "ClientView", "Dashboard", "Feed", "Replay", "Scene", "Throttle",
           "client_name", "conditions", "plot_specs"]
