"""The realtime worker: one experiment in its own OS process (multiprocessing, spawn).

Parent side, :class:`WorkerHandle`:

* ``start()`` spawns the process, which builds the experiment, opens the devices, warms up
  the compiled code and only then starts its clock; ``start`` returns the worker's start
  message (telemetry columns, what realtime means the OS granted) or raises the worker's
  error (e.g. :class:`server.devices.DeviceUnavailable` naming what to install);
* ``send(command)`` validates the command (gains against the law's schema, walls, targets) and
  puts it on a bounded queue without blocking: a full queue raises :class:`CommandQueueFull`;
* ``reader()`` is a :class:`server.telemetry.Reader` on the shared ring; ``events()`` drains
  the worker's messages (faults, holds, the end);
* ``wait()`` / ``stop()``; ``alive`` and ``exitcode`` report a worker that died.

Worker side, :func:`worker_main`: the loop of :class:`server.rt.DeadlineClock`. Each tick runs
``experiment.tick`` (wake to torque written: the ``compute_us`` column), writes the telemetry
record, then takes at most ``MAX_COMMANDS_PER_TICK`` commands within ``COMMAND_BUDGET_NS`` of
the wake; they are applied before the next tick, all at once. An experiment with a compiled
tick runs its ticks in the compiled loop (:mod:`server._fast_loop`) instead, which comes
back to this loop only when Python has to act (commands, a fault, a hold, the end). ``busy_us`` is the previous
tick's whole time, commands and telemetry included. It checks every tick that its parent is
alive: if not, it zeroes the torques and exits (well within 100 ms). More than 20 missed ticks
in a row latch ``missed_ticks`` and stop the run safely (zero torque).
"""

from __future__ import annotations

import gc
import multiprocessing as mp
import os
import queue
import signal
import threading
import time
import traceback
from typing import Any

import numpy as np

from . import _fast_loop, telemetry
from .experiment import ExperimentSpec, probe

MAX_COMMANDS_PER_TICK = 4
COMMAND_BUDGET_NS = 150_000  # [ns] from the wake: no more commands are taken in this tick after it
COMMAND_QUEUE_SIZE = 256
COMMAND_TYPES = {"gains", "pause", "resume", "stop", "reset_fault", "heartbeat", "wall_add", "wall_update",
                 "wall_remove", "operator_target"}


class WorkerError(RuntimeError):
    """The worker failed to start, or died; the message says how."""


class CommandQueueFull(RuntimeError):
    pass


class CommandError(ValueError):
    """A command refused before it reached the worker: names the field, the value, what is allowed."""


def _ctx() -> Any:
    return mp.get_context("spawn")


def worker_main(spec_json: str, ring_name: str, cmd_q: Any, ev_q: Any, parent_pid: int) -> None:
    from .experiment import build
    from .rt import DeadlineClock, realtime_setup

    # A terminal's Ctrl-C reaches the whole process group; the parent decides how the run
    # stops (a stop command, or its death), so the loop itself ignores SIGINT.
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    spec = ExperimentSpec.model_validate_json(spec_json)
    exp = None
    writer = None
    try:
        exp = build(spec)
        ring = telemetry.Ring.attach(ring_name)
        if ring.width != exp.width:
            raise WorkerError(f"telemetry ring has width {ring.width}, the experiment needs {exp.width}")
        writer = telemetry.Writer(ring)
        rt = realtime_setup() if spec.realtime else {"sched": "other", "cpu": None, "timer_slack_ns": None}
        # warm-up: a tick at t = 0 with dt = 0 changes nothing (no time passes for the plant,
        # the law's state or the rate limit) but loads every compiled function it touches
        for _ in range(3):
            exp.tick(0, 0.0, 0.0, (0.0, 0.0, 0, 0))
        exp.events.clear()
        exp.last_heartbeat = 0.0
        clock = DeadlineClock(spec.rate, spin=float(os.environ.get("TELETUNE_SPIN_S", "2e-4")))
        n_ticks = None if spec.duration is None else round(spec.duration * spec.rate)
        fast = None
        if exp.fast_capable and spec.compiled_loop:  # the whole loop compiled, for the compiled tick (server._fast_loop)
            fast = _fast_loop.CompiledLoop(clock, ring, n_ticks, parent_pid, spec.miss_run_limit)
            fast.warm_up(exp, _LoopState())
        ev_q.put(("started", {"columns": exp.names(), "kind": exp.kind, "realtime": rt, "pid": os.getpid(),
                              "rate": spec.rate, "compiled_loop": fast is not None}))
    except BaseException as exc:  # report and leave: nothing has moved yet
        ev_q.put(("error", {"type": type(exc).__name__, "message": str(exc), "trace": traceback.format_exc()}))
        if exp is not None:
            exp.close()
        return
    # The cyclic garbage collector would run inside ticks, at whatever moment allocations
    # trigger it. Freeze what exists now (modules, the experiment) and collect the young
    # generations on a schedule instead, between ticks: gen 0 at most every second, gen 1
    # every 10th time. (Cycles that survive into gen 2 during a run are only freed at its end.)
    gc.collect()
    gc.freeze()
    gc.disable()
    clock.restart()  # t = 0 is now: the parent has just been told the loop starts
    T = clock.T
    st = _LoopState()
    reason = "duration"
    n_gc = 0
    next_gc = time.monotonic_ns() + 10**9
    try:
        while True:
            if os.getppid() != parent_pid:  # the parent died: stop the arm and leave at once
                _parent_gone(exp, writer)
            w = None
            if fast is not None and exp.fast_ready((clock.k + 1) * T):
                why = fast.run(exp, st)
                if why == _fast_loop.R_PARENT:
                    _parent_gone(exp, writer)
                if why == _fast_loop.R_END:
                    break
                t0 = st.wake_ns
                w = st.wake
                writer.sync()
                if why == _fast_loop.R_STATUS:  # the tick ran: latch its fault, then record it
                    exp.fast_status(st.status)
                    exp.rec[7] = exp.fault_code
                    writer.write(exp.rec)
                elif why == _fast_loop.R_HANDOVER:
                    _python_tick(exp, writer, spec, st, w, t0, T)
            else:
                w = clock.wait()
                if n_ticks is not None and w.k >= n_ticks:  # ticks 0 .. n_ticks - 1
                    st.missed_total += n_ticks - 1 - st.prev_k  # deadlines skipped before the end
                    break
                t0 = time.monotonic_ns()
                st.missed_total += w.missed
                _python_tick(exp, writer, spec, st, w, t0, T)
            st.taken += take_commands(exp, cmd_q, ev_q, t0, w.now)
            for ev in exp.events:
                ev_q.put(ev)
            exp.events.clear()
            st.prev_now = w.now
            if time.monotonic_ns() > next_gc:
                n_gc += 1
                gc.collect(1 if n_gc % 10 == 0 else 0)
                next_gc = time.monotonic_ns() + 10**9
            st.busy_prev = (time.monotonic_ns() - t0) * 1e-3
            if exp.stop_requested:
                reason = "stopped"
                break
            if "missed_ticks" in exp.faults and spec.stop_on_missed:
                exp.zero()
                reason = "safe_stop"
                break
    except BaseException as exc:
        reason = f"error: {type(exc).__name__}: {exc}"
        ev_q.put(("error", {"type": type(exc).__name__, "message": str(exc), "trace": traceback.format_exc()}))
    finally:
        gc.enable()
        exp.zero()
        exp.close()
        if writer is not None:
            writer.sync()
            writer.finish()
        ev_q.put(("finished", {"reason": reason, "ticks": writer._count if writer else 0, "missed": st.missed_total,
                               "faults": dict(exp.faults), "t_end": st.prev_k * T, "wall_end": st.prev_now}))


def take_commands(exp: Any, cmd_q: Any, ev_q: Any, t0_ns: int, now: float, clock_ns: Any = time.monotonic_ns) -> int:
    """Between a tick and the next: take at most ``MAX_COMMANDS_PER_TICK`` commands off the
    queue, and none once ``COMMAND_BUDGET_NS`` have passed since the wake ``t0_ns`` (so that a
    flood cannot take the loop's time), and apply each to the experiment at time ``now`` [s]:
    all are in effect at the next tick. A command the experiment refuses is reported as a
    ``command_error`` event and changes nothing. Returns the number taken."""
    taken = 0
    for _ in range(MAX_COMMANDS_PER_TICK):
        if clock_ns() - t0_ns > COMMAND_BUDGET_NS:
            break
        try:
            cmd = cmd_q.get_nowait()
        except queue.Empty:
            break
        taken += 1
        try:
            exp.command(cmd, now)
        except Exception as exc:
            ev_q.put(("command_error", {"command": cmd, "message": str(exc)}))
    return taken


class _LoopState:
    """The worker loop's own state, shared with the compiled loop (server._fast_loop)."""

    def __init__(self) -> None:
        self.prev_k = -1  # the last executed tick
        self.missed_total = 0
        self.busy_prev = 0.0  # [us] the previous tick's whole time
        self.taken = 0  # commands taken off the queue
        self.prev_now = 0.0
        self.wake: Any = None
        self.wake_ns = 0
        self.status = 0


def _python_tick(exp: Any, writer: telemetry.Writer, spec: ExperimentSpec, st: _LoopState, w: Any, t0: int, T: float) -> None:
    """One tick in Python (every experiment; for the compiled tick's experiments, the ticks it
    hands over): the missed-ticks fault, the tick, its timing columns, the record."""
    if w.missed > spec.miss_run_limit:
        exp.fault("missed_ticks", f"{w.missed} ticks missed in a row at t = {w.deadline:.4f} s (limit {spec.miss_run_limit})")
    dt = (w.k - st.prev_k) * T if st.prev_k >= 0 else 0.0
    rec = exp.tick(w.k, w.k * T, dt, (w.late, w.now, st.missed_total, w.missed))
    rec[4] = (time.monotonic_ns() - t0) * 1e-3  # compute: wake to torque written
    rec[10] = st.busy_prev
    writer.write(rec)
    st.prev_k = w.k


def _parent_gone(exp: Any, writer: telemetry.Writer | None) -> None:
    """The parent died: stop the arm and leave at once."""
    exp.zero()
    exp.close()
    if writer is not None:
        writer.sync()
        writer.finish()
    os._exit(0)


class WorkerHandle:
    """Start, command and watch one worker (see module docstring)."""

    def __init__(self, spec: ExperimentSpec | dict[str, Any]):
        self.spec = spec if isinstance(spec, ExperimentSpec) else ExperimentSpec.model_validate(spec)
        # build once in the parent: validates the scenario and gives the law's schema and the
        # telemetry width (no devices are opened here)
        self._probe = probe(self.spec)
        self.width = self._probe["width"]
        self.law = self._probe["law"]
        ctx = _ctx()
        self.ring = telemetry.Ring.create(self.width, self.spec.telemetry_capacity)
        self.cmd_q = ctx.Queue(maxsize=COMMAND_QUEUE_SIZE)
        self.ev_q = ctx.Queue()
        self.proc = ctx.Process(target=worker_main, name="teletune-worker", daemon=True,
                                args=(self.spec.model_dump_json(), self.ring.name, self.cmd_q, self.ev_q, os.getpid()))
        self.info: dict[str, Any] = {}
        self.finished: dict[str, Any] | None = None
        self._events: list[tuple[str, Any]] = []
        self._send_lock = threading.Lock()

    @property
    def columns(self) -> list[str]:
        return self.info.get("columns", self._probe["columns"])

    def start(self, timeout: float = 180.0) -> dict[str, Any]:
        self.proc.start()
        t_end = time.monotonic() + timeout
        while time.monotonic() < t_end:
            try:
                kind, payload = self.ev_q.get(timeout=0.2)
            except queue.Empty:
                if not self.proc.is_alive():
                    raise WorkerError(f"the worker died while starting (exit code {self.proc.exitcode})") from None
                continue
            if kind == "started":
                self.info = payload
                self._leave_cpu(payload.get("realtime", {}).get("cpu"))
                return payload
            if kind == "error":
                self.proc.join(5)
                if payload["type"] == "DeviceUnavailable":
                    from .devices import DeviceUnavailable

                    raise DeviceUnavailable(payload["message"])
                raise WorkerError(f"the worker could not start: {payload['type']}: {payload['message']}")
            self._events.append((kind, payload))
        self.kill()
        raise WorkerError(f"the worker did not start within {timeout} s")

    @staticmethod
    def _leave_cpu(cpu: int | None) -> None:
        """Move this (parent) process, and the processes it starts later, off the worker's CPU,
        when another CPU remains: the API, the dashboard and any reader then never compete
        with the loop for its core."""
        if cpu is None or not hasattr(os, "sched_setaffinity"):
            return
        try:
            others = set(os.sched_getaffinity(0)) - {cpu}
            if others:
                os.sched_setaffinity(0, others)
        except OSError:
            pass

    def validate(self, cmd: dict[str, Any]) -> dict[str, Any]:
        typ = cmd.get("type")
        if typ not in COMMAND_TYPES:
            raise CommandError(f"command type = {typ!r}; allowed: {', '.join(sorted(COMMAND_TYPES))}")
        if typ == "gains":
            vals = cmd.get("values")
            if not isinstance(vals, dict) or not vals:
                raise CommandError("gains command needs values = {name: value, ...}")
            self.law.schema.validate(vals, base=self.law.gains)  # GainError names gain, value, range
            self.law = self.law.with_gains(vals)
        if typ == "operator_target":
            tgt = np.asarray(cmd.get("target"), float)
            if tgt.ndim != 1 or not np.all(np.isfinite(tgt)):
                raise CommandError(f"operator target must be finite numbers [m], got {cmd.get('target')!r}")
        if typ in ("wall_add", "wall_update", "wall_remove") and not isinstance(cmd.get("name"), str):
            raise CommandError(f"{typ} needs a wall name, got {cmd.get('name')!r}")
        if typ == "wall_add":
            from sim.environment import Box, HalfSpace, WallError

            spec = dict(cmd.get("wall", {}))
            kind = spec.pop("type", "box")
            if kind not in ("box", "half_space"):
                raise CommandError(f"wall type = {kind!r}; allowed: box, half_space")
            try:
                (Box if kind == "box" else HalfSpace)(**spec)
            except (WallError, TypeError) as exc:
                raise CommandError(f"wall {cmd['name']!r}: {exc}") from None
        return cmd

    def send(self, cmd: dict[str, Any]) -> None:
        self.validate(cmd)
        with self._send_lock:
            try:
                self.cmd_q.put_nowait(cmd)
            except queue.Full:
                raise CommandQueueFull(f"the worker's command queue is full ({COMMAND_QUEUE_SIZE} commands); retry later") from None
            self.ring.note_sent()  # the compiled loop returns to Python for it

    def reader(self, start: int | None = 0) -> telemetry.Reader:
        return telemetry.Reader(self.ring, start)

    def events(self) -> list[tuple[str, Any]]:
        out, self._events = self._events, []
        while True:
            try:
                ev = self.ev_q.get_nowait()
            except (queue.Empty, OSError, ValueError):
                break
            out.append(ev)
            if ev[0] == "finished":
                self.finished = ev[1]
        return out

    @property
    def alive(self) -> bool:
        return self.proc.is_alive()

    @property
    def exitcode(self) -> int | None:
        return self.proc.exitcode

    def wait(self, timeout: float | None = None) -> bool:
        self.proc.join(timeout)
        return not self.proc.is_alive()

    def stop(self, timeout: float = 5.0) -> None:
        if self.proc.is_alive():
            with self._send_lock:
                try:
                    self.cmd_q.put({"type": "stop"}, timeout=1.0)
                    self.ring.note_sent()
                except queue.Full:
                    pass
            self.proc.join(timeout)
        if self.proc.is_alive():
            self.kill()

    def kill(self) -> None:
        if self.proc.is_alive():
            self.proc.kill()
            self.proc.join(5)

    def close(self) -> None:
        self.stop()
        for q in (self.cmd_q, self.ev_q):
            q.close()
            q.cancel_join_thread()
        self.ring.close()
