"""The dashboard's parts that need no viser: the telemetry window of a running experiment
(:class:`Feed`), the command throttle (:class:`Throttle`), what an experiment looks like
(:class:`Scene`), a replayed recording (:class:`Replay`), the plots (:func:`plot_specs`) and
the live stability checks (:func:`conditions`). See :mod:`server.dashboard`."""

from __future__ import annotations

import dataclasses
import threading
import time
from collections.abc import Callable
from typing import Any

import numpy as np

import scenarios

from ..realtime.telemetry import Layout, Reader
from .views import ArmView, Overlay

#: seconds of telemetry kept per running experiment (traces and plots)
WINDOW_S = 5.0
#: the fastest a client's gain, wall or operator commands go to the worker [s]
COMMAND_PERIOD_S = 0.02
PLOT_POINTS = 250
#: the most of the time the frame loop may be busy
DUTY = 0.35
#: a wall added in the page: a box of this half size [m], stiffness [N/m] and damping [N s/m],
#: its top 10 cm below the slave's end-effector (move it with its gizmo)
NEW_WALL = {"half": 0.05, "stiffness": 100.0, "damping": 1.0}
SPEEDS = ("0.1", "0.25", "0.5", "1", "2", "5", "10")
MASTER_COLOR, SLAVE_COLOR, ARM_COLOR = (90, 140, 230), (230, 120, 60), (60, 110, 210)


def client_name(client_id: int) -> str:
    return f"viser-{client_id}"


class Feed:
    """The newest :data:`WINDOW_S` seconds of one experiment's telemetry (rows as recorded)."""

    def __init__(self, layout: Layout, rate: float, clock_t0_ns: Callable[[], int | None], ring: Any = None):
        self.layout = layout
        self.reader = Reader(ring) if ring is not None else None
        self.cap = max(64, int(WINDOW_S * rate))
        self.buf = np.zeros((self.cap, layout.width))
        self.n = 0
        self.lock = threading.Lock()
        self.clock_t0_ns = clock_t0_ns

    def push(self, rows: np.ndarray) -> None:
        rows = rows[-self.cap:]
        k = len(rows)
        with self.lock:
            i = self.n % self.cap
            first = min(k, self.cap - i)
            self.buf[i:i + first] = rows[:first]
            if k > first:
                self.buf[: k - first] = rows[first:]
            self.n += k

    def window(self) -> np.ndarray:
        with self.lock:
            if self.n <= self.cap:
                return self.buf[: self.n].copy()
            i = self.n % self.cap
            return np.vstack([self.buf[i:], self.buf[:i]])

    def newest(self) -> np.ndarray | None:
        """The newest tick, read from the worker's shared ring itself (the recorder delivers
        rows in blocks of 50 ms; the scene must not wait for them); None once it has closed."""
        if self.reader is not None:
            try:
                return self.reader.latest()
            except (TypeError, AttributeError):  # the ring was closed: the run has ended
                self.reader = None
        return self.latest()

    def latest(self) -> np.ndarray | None:
        with self.lock:
            return None if self.n == 0 else self.buf[(self.n - 1) % self.cap].copy()


class Throttle:
    """Runs the newest of the submitted calls, at most one every ``period`` s, on its own thread,
    so a dragged slider or gizmo never queues commands behind the loop."""

    def __init__(self, period: float, on_error: Callable[[Exception], None]):
        self.period = period
        self.on_error = on_error
        self._pending: dict[str, Callable[[], Any]] = {}
        self._cv = threading.Condition()
        self._stop = False
        self._thread = threading.Thread(target=self._run, name="teletune-dash-cmd", daemon=True)
        self._thread.start()

    def submit(self, key: str, fn: Callable[[], Any]) -> None:
        with self._cv:
            self._pending[key] = fn
            self._cv.notify()

    def _run(self) -> None:
        while True:
            with self._cv:
                while not self._pending and not self._stop:
                    self._cv.wait()
                if self._stop:
                    return
                key = next(iter(self._pending))
                fn = self._pending.pop(key)
            t0 = time.monotonic()
            try:
                fn()
            except Exception as exc:
                self.on_error(exc)
            time.sleep(max(0.0, self.period - (time.monotonic() - t0)))

    def close(self) -> None:
        with self._cv:
            self._stop = True
            self._cv.notify()


@dataclasses.dataclass
class Scene:
    """What one experiment looks like: its arms (views) and how its telemetry maps onto them."""

    kind: str
    layout: Layout
    views: dict[str, ArmView]
    n1: int
    m: int
    overlay: Overlay | None
    law: Any
    robot: Any
    rate: float
    coupling: bool
    #: xi >= ||J_hat||_inf of (5.22)-(5.23), computed once (robust laws)
    xi: float | None = None

    @classmethod
    def of(cls, scenario: dict[str, Any], layout: Layout, rate: float) -> Scene:
        sc = scenarios.parse(scenario)
        built: Any = scenarios.build(sc)
        if sc.kind == "teleop":
            pair = built.teleop.pair
            spread = 0.25
            views = {"master": ArmView(pair.master, (-spread, 0.0, 0.0)), "slave": ArmView(pair.slave, (spread, 0.0, 0.0))}
            overlay = Overlay(views["master"], views["slave"], getattr(built.teleop.law, "mapping", None))
            return cls("teleop", layout, views, pair.n1, pair.master.m, overlay, built.teleop.law, pair, rate,
                       built.teleop.coupling is not None)
        view = ArmView(built.robot, law_space=built.law.ref_space)
        return cls("arm", layout, {"arm": view}, built.robot.n, built.robot.m, None, built.law,
                   built.robot, rate, False)

    def block(self, row: np.ndarray, name: str) -> np.ndarray:
        return row[self.layout.slice(name)]


class Replay:
    """A finished experiment's recording, for the time scrubber."""

    def __init__(self, eid: str, rows: np.ndarray, layout: Layout):
        self.eid, self.rows, self.layout = eid, rows, layout
        self.t = rows[:, layout.index("t")]
        self.cursor = float(self.t[0]) if len(self.t) else 0.0
        self.playing = False
        self.speed = 1.0
        self.last = time.monotonic()

    def advance(self) -> None:
        now = time.monotonic()
        if self.playing:
            self.cursor = min(float(self.t[-1]), self.cursor + (now - self.last) * self.speed)
            if self.cursor >= self.t[-1]:
                self.playing = False
        self.last = now

    def index(self) -> int:
        return int(np.clip(np.searchsorted(self.t, self.cursor, side="right") - 1, 0, len(self.t) - 1))


def plot_specs(sc: Scene) -> list[tuple[str, list[str], Callable[[np.ndarray], list[np.ndarray]]]]:
    """The plots of an experiment: (title, series labels, rows -> one array per series)."""
    L = sc.layout
    specs: list[tuple[str, list[str], Callable[[np.ndarray], list[np.ndarray]]]] = []

    def signal(title: str, name: str, unit: str) -> None:
        if name in L:
            w = L.size(name)
            def fn(rows: np.ndarray, name: str = name) -> list[np.ndarray]:
                return list(L.block(rows, name).reshape(len(rows), -1).T)

            specs.append((f"{title} [{unit}]" if unit else title, [f"{name}[{i + 1}]" if w > 1 else name for i in range(w)],
                          fn))

    if sc.kind == "arm":
        signal("task error e", "diag.e", "m")
        signal("torque", "tau", "N m")
        signal("sub-task y_s", "diag.ys", "")
    else:
        signal("coordination error x_E", "xE", "m")
        signal("contact force (slave)", "f_env", "N")
        signal("operator force (master)", "f_op", "N")
        if "E_op" in L and "E_env" in L:
            def energies(rows: np.ndarray) -> list[np.ndarray]:
                return [rows[:, L.index("E_op")], rows[:, L.index("E_env")]]

            specs.append(("port energies [J]", ["E_op", "E_env"], energies))
        signal("torque", "tau", "N m")

    def rate(rows: np.ndarray) -> list[np.ndarray]:
        """Executed ticks per second between the plotted rows (the deadlines passed less the
        ones missed, over the wall time)."""
        wall, tick, missed = (rows[:, L.index(k)] for k in ("wall", "tick", "missed"))
        r = np.full(len(rows), np.nan)
        dw = np.diff(wall)
        done = np.diff(tick) - np.diff(missed)
        r[1:] = np.where(dw > 0, done / np.where(dw > 0, dw, 1.0), np.nan)
        r[0] = r[1]
        return [r]

    def misses(rows: np.ndarray) -> list[np.ndarray]:
        return [rows[:, L.index("missed")]]

    specs.append(("loop rate [Hz]", ["executed ticks/s"], rate))
    specs.append(("missed ticks (so far)", ["missed"], misses))
    return specs


PALETTE = ("#1f77b4", "#ff7f0e", "#2ca02c", "#d62728", "#9467bd", "#8c564b")


def device_damping(sc: Scene) -> float:
    """The slave's joint viscous friction as a task-space damping [N s/m] (the smallest)."""
    robot = sc.robot.slave if sc.kind == "teleop" else sc.robot
    fd = np.asarray(getattr(robot, "fd", np.zeros(robot.n)), float)
    if not np.any(fd > 0):
        return 0.0
    return float(fd[fd > 0].min())


def conditions(sc: Scene, gains: dict[str, Any], row: np.ndarray,
               walls: dict[str, dict[str, Any]] | None = None) -> list[tuple[str, bool, str]]:
    """The live stability checks of the watched experiment at its newest sample ``row``:
    (equation, holds, text). For single-arm laws: the sampled-loop bound
    lambda_max(M(q)^-1 K) T < 2 on the joint damping gain K (K_r, K_d or K; docs/model-notes.md),
    (3.16) from the recorded ||J_s (I - J^+ J)||^2, and (5.22)-(5.23) with the law's xi. For
    teleoperation: each wall's Colgate-Schenkel bound b > K T/2 + |B| (b the slave's damping)."""
    out: list[tuple[str, bool, str]] = []
    L = sc.layout
    T = 1.0 / sc.rate
    if sc.kind != "arm":
        b = device_damping(sc)
        for name, w in (walls or {}).items():
            need = w["stiffness"] * T / 2 + abs(w["damping"])
            out.append(("Colgate", b > need, f"wall {name}: b = {b:.3g} N s/m, must be > K T/2 + |B| = {need:.3g}"))
        return out
    q = row[L.slice("q")]
    name = sc.law.zoh_gain()  # the law's own bound (controllers.base.Law.zoh_number), with the live gains
    if name is not None and name in gains:
        v, limit = sc.law.zoh_number(q, sc.rate, gains), sc.law.zoh_limit
        out.append(("sampled loop", v < limit, f"lambda_max(M^-1 {name}) T = {v:.3g}, must be < {limit:g} at "
                                               f"{sc.rate:g} Hz"))
    if "diag.js_null_sq" in L:
        v = float(row[L.index("diag.js_null_sq")])
        eps = float(np.asarray(gains.get("eps", 1e-6), float))
        out.append(("(3.16)", v > eps ** 2, f"||J_s (I - J+ J)||^2 = {v:.3g}, must be > eps^2 = {eps ** 2:.3g}"))
    if hasattr(sc.law, "gain_conditions"):
        if sc.xi is None:
            sc.xi = float(sc.law.gain_conditions()["xi_J_hat"])
        for eq, name in (("(5.22)", "alpha"), ("(5.23)", "Gamma")):
            if name in gains:
                lo = float(np.min(gains[name]))
                out.append((eq, lo > sc.xi / 2, f"lambda_min({name}) = {lo:.3g}, must be > xi/2 = {sc.xi / 2:.3g}"))
    return out


__all__ = ["COMMAND_PERIOD_S", "DUTY", "NEW_WALL", "PALETTE", "PLOT_POINTS", "SPEEDS", "WINDOW_S", "Feed", "Replay",
           "Scene", "Throttle", "client_name", "conditions", "device_damping", "plot_specs"]
