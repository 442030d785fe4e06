"""The server's side of a realtime worker: :class:`WorkerHandle` starts one (or takes a
:class:`WarmWorker` started ahead), validates and queues its commands, reads its events and
telemetry ring and stops it; the process it runs is :mod:`server.realtime.worker`."""

from __future__ import annotations

import os
import queue
import threading
import time
from typing import TYPE_CHECKING, Any

from controllers.lazy import lazy_import

from . import cpus as _cpus  # noqa: F401  (notes the server's CPUs before any worker narrows them)
from . import messages as msg
from . import telemetry
from .messages import CommandError
from .spec import ExperimentSpec, WorkerConfig

if TYPE_CHECKING:
    from . import compiled_loop
else:  # the compiled loop: loaded by the worker process, not by the server that starts it
    compiled_loop = lazy_import("server.realtime.compiled_loop")
from .worker import (
    COMMAND_QUEUE_SIZE,
    COMPILE_TIMEOUT,
    CommandQueueFull,
    WorkerError,
    _ctx,
)


class WarmWorker:
    """A worker process started ahead of its experiment (see :func:`warm_main`); give it to a
    :class:`WorkerHandle` to run a spec without the start-up of a new process."""

    def __init__(self) -> None:
        ctx = _ctx()
        self.cmd_q = ctx.Queue(maxsize=COMMAND_QUEUE_SIZE)
        self.ev_q = ctx.Queue()
        from . import lifeline

        self.proc = ctx.Process(target=lifeline.run, name="teletune-worker", daemon=True,
                                args=(lifeline.reader(), 0.5, "server.realtime.worker:warm_main", self.cmd_q, self.ev_q,
                                      os.getpid()))
        self.proc.start()
        self.warm_s: float | None = None
        self.used = False

    def ready(self, timeout: float = 0.0) -> bool:
        """Whether it has finished warming up (waits up to ``timeout`` [s])."""
        t_end = time.monotonic() + timeout
        while self.warm_s is None:
            try:
                ev = self.ev_q.get(timeout=max(0.0, t_end - time.monotonic()) or 0.001)
            except queue.Empty:
                if time.monotonic() >= t_end:
                    return False
                continue
            if isinstance(ev, msg.Warm):
                self.warm_s = ev.seconds
        return True

    @property
    def alive(self) -> bool:
        return self.proc.is_alive()

    def close(self) -> None:
        """Stop an unused warm worker."""
        if self.proc.is_alive():
            self.proc.kill()
            self.proc.join(5)
        for q in (self.cmd_q, self.ev_q):
            q.close()
            q.cancel_join_thread()


class WorkerHandle:
    """Start, command and watch one worker (see module docstring)."""

    def __init__(self, spec: ExperimentSpec | dict[str, Any], config: WorkerConfig | None = None,
                 warm: WarmWorker | None = None):
        self.spec = spec if isinstance(spec, ExperimentSpec) else ExperimentSpec.model_validate(spec)
        self.config = config or WorkerConfig()
        # build once in the parent: validates the scenario and gives the law's schema and the
        # telemetry layout (no devices are opened here)
        from .experiment import probe  # builds the scenario: loads its robots and kernels

        self._probe = probe(self.spec, self.config)
        self.width = self._probe["width"]
        self.law = self._probe["law"]
        self.ring = telemetry.Ring.create(self.width, self.spec.telemetry_capacity)
        self.warm = warm if warm is not None and warm.alive and not warm.used else None
        if self.warm is not None:  # a process spawned ahead: its queues, and the spec when started
            self.warm.used = True
            self.cmd_q, self.ev_q, self.proc = self.warm.cmd_q, self.warm.ev_q, self.warm.proc
        else:
            from . import lifeline

            ctx = _ctx()
            self.cmd_q = ctx.Queue(maxsize=COMMAND_QUEUE_SIZE)
            self.ev_q = ctx.Queue()
            self.proc = ctx.Process(target=lifeline.run, name="teletune-worker", daemon=True,
                                    args=(lifeline.reader(), 0.5, "server.realtime.worker:worker_main",
                                          self.spec.model_dump_json(), self.config.model_dump_json(), self.ring.name,
                                          self.cmd_q, self.ev_q, os.getpid()))
        self.info: msg.Started | None = None
        self.warming_since: float | None = None  # time.monotonic() when it began to load its compiled code
        self.finished: msg.Finished | None = None
        self._events: list[Any] = []
        self._events_lock = threading.Lock()
        self._drainer: threading.Thread | None = None
        self._send_lock = threading.Lock()
        self._seq = 0

    @property
    def columns(self) -> list[str]:
        return self.info.columns if self.info is not None else self._probe["columns"]

    @property
    def layout(self) -> telemetry.Layout:
        return self._probe["layout"]

    def start(self, timeout: float = 180.0, compile_timeout: float = COMPILE_TIMEOUT) -> msg.Started:
        """Start the worker and wait for it to run: up to ``timeout`` [s] for it to build its
        experiment and open its devices, then, once it says it is loading its compiled code
        (:class:`~server.realtime.messages.Warming`), up to ``compile_timeout`` [s] more (a cold
        compile takes minutes; ``warming_since`` tells a caller it is under way)."""
        if self.warm is not None:
            self.cmd_q.put(("start", self.spec.model_dump_json(), self.config.model_dump_json(), self.ring.name))
        else:
            self.proc.start()
        t_end = time.monotonic() + timeout
        while time.monotonic() < t_end:
            try:
                ev = self.ev_q.get(timeout=0.2)
            except queue.Empty:
                if not self.proc.is_alive():
                    raise WorkerError(f"the worker died while starting (exit code {self.proc.exitcode})") from None
                continue
            if isinstance(ev, msg.Started):
                self.info = ev
                self._leave_cpu(ev.realtime.get("cpu"))
                self._drainer = threading.Thread(target=self._drain, name="teletune-events", daemon=True)
                self._drainer.start()
                return ev
            if isinstance(ev, msg.Warm):
                continue
            if isinstance(ev, msg.Warming):
                self.warming_since = time.monotonic()
                t_end = max(t_end, self.warming_since + compile_timeout)
                continue
            if isinstance(ev, msg.WorkerError) and ev.message.startswith("warm-up:"):
                continue  # the warm-up failed; the run itself goes on, cold
            if isinstance(ev, msg.WorkerError):
                self.proc.join(5)
                if ev.error == "DeviceUnavailable":
                    from .devices import DeviceUnavailable

                    raise DeviceUnavailable(ev.message)
                raise WorkerError(f"the worker could not start: {ev.error}: {ev.message}")
            self._events.append(ev)
        self.kill()
        if self.warming_since is not None:
            raise WorkerError(f"the worker did not load or compile its compiled code within {compile_timeout:g} s")
        raise WorkerError(f"the worker did not start within {timeout} s")

    @staticmethod
    def _leave_cpu(cpu: int | None) -> None:
        """Move this (parent) process, and the processes it starts later, off the worker's CPU,
        when another CPU remains: the API, the dashboard and any reader then never compete
        with the loop for its core. (The next worker still picks among all of the server's
        CPUs: :mod:`server.realtime.cpus`.)"""
        if cpu is None or not hasattr(os, "sched_setaffinity"):
            return
        try:
            others = set(os.sched_getaffinity(0)) - {cpu}
            if others:
                os.sched_setaffinity(0, others)
        except OSError:
            pass

    def validate(self, cmd: msg.Command | dict[str, Any]) -> msg.Command:
        """The command as a :mod:`server.realtime.messages` model, checked as far as the parent can:
        its fields, gains against the law's schema (:class:`controllers.GainError` names the
        gain, the value and the range), a new wall's geometry. Raises :class:`CommandError`."""
        from pydantic import ValidationError

        from sim.environment import WallError, wall_from

        try:
            command = msg.COMMAND.validate_python(cmd) if isinstance(cmd, dict) else cmd
        except ValidationError as exc:
            if isinstance(cmd, dict) and cmd.get("type") == "gains" and isinstance(cmd.get("values"), dict):
                self.law.schema.validate(cmd["values"], base=self.law.gains)  # a GainError names the range too
            raise CommandError(_command_errors(exc, cmd)) from None
        if isinstance(command, msg.SetGains):
            values = {k: (list(v) if isinstance(v, tuple) else v) for k, v in command.values.items()}
            self.law.schema.validate(values, base=self.law.gains)  # GainError names gain, value, range
            self.law = self.law.with_gains(values)
        elif isinstance(command, msg.WallAdd):
            try:
                wall_from(command.wall)
            except WallError as exc:
                raise CommandError(f"wall {command.name!r}: {exc}") from None
        return command

    def send(self, cmd: msg.Command | dict[str, Any]) -> int:
        """Validate ``cmd`` and queue it without blocking; returns its sequence number (the
        ``seq`` of the :class:`~server.realtime.messages.Applied` or ``Rejected`` event that follows).
        A full queue raises :class:`CommandQueueFull` at once."""
        command = self.validate(cmd)
        if isinstance(command, msg.Stop):  # past the queue: read at the loop's next wake
            self.ring.request_stop()
        with self._send_lock:
            try:
                self.cmd_q.put_nowait((self._seq + 1, command))
            except queue.Full:
                raise CommandQueueFull(f"the worker's command queue is full ({COMMAND_QUEUE_SIZE} commands); retry later") from None
            self._seq += 1
            self.ring.note_sent()  # the compiled loop returns to Python for it
            return self._seq

    def heartbeat(self) -> None:
        """The operator is there: a time stamp in the ring's header, read by the loop every tick."""
        self.ring.beat()

    def reader(self, start: int | None = 0) -> telemetry.Reader:
        return telemetry.Reader(self.ring, start)

    def _drain(self) -> None:
        """Read the worker's events as they come (a thread of the handle's own): a worker whose
        caller reads no events still never blocks on a full pipe, at exit included."""
        while True:
            try:
                ev = self.ev_q.get(timeout=0.05)
            except queue.Empty:
                if not self.proc.is_alive():
                    try:  # what arrived just before the end
                        ev = self.ev_q.get(timeout=0.05)
                    except (queue.Empty, OSError, ValueError, EOFError):
                        return
                else:
                    continue
            except (OSError, ValueError, EOFError):  # the queue was closed
                return
            with self._events_lock:
                self._events.append(ev)
                if isinstance(ev, msg.Finished):
                    self.finished = ev

    def events(self) -> list[Any]:
        """The worker's events since the last call (:mod:`server.realtime.messages` models)."""
        if self._drainer is None:  # not started (or failed to): read what is there
            while True:
                try:
                    ev = self.ev_q.get_nowait()
                except (queue.Empty, OSError, ValueError):
                    break
                self._events.append(ev)
                if isinstance(ev, msg.Finished):
                    self.finished = ev
        with self._events_lock:
            out, self._events = self._events, []
        return out

    @property
    def alive(self) -> bool:
        return self.proc.is_alive()

    @property
    def exitcode(self) -> int | None:
        return self.proc.exitcode

    def wait(self, timeout: float | None = None) -> bool:
        """Wait for the worker to end and its last events to be read; whether it has ended."""
        self.proc.join(timeout)
        if self._drainer is not None and not self.proc.is_alive():
            self._drainer.join(2.0)
        return not self.proc.is_alive()

    def request_stop(self) -> None:
        """Ask the loop to stop at its next wake (zero torque; the run ends ``stopped``) and
        return at once: through the ring's header, so neither a full command queue nor slow
        ticks delay it. :meth:`stop` waits for the end as well."""
        if self.ring.header is not None:
            self.ring.request_stop()

    def stop(self, timeout: float = 5.0) -> None:
        """Stop the worker (:meth:`request_stop`) and wait up to ``timeout`` [s] for it to
        end; a worker still alive then (hung: it reads the request at every wake) is killed."""
        if self.proc.is_alive():
            self.request_stop()
            self.proc.join(timeout)
        if self.proc.is_alive():
            self.kill()

    def kill(self) -> None:
        if self.proc.is_alive():
            self.proc.kill()
            self.proc.join(5)

    def close(self) -> None:
        self.stop()
        if self._drainer is not None:
            self._drainer.join(2.0)
        for q in (self.cmd_q, self.ev_q):
            q.close()
            q.cancel_join_thread()
        self.ring.close()


def _command_errors(exc: Any, cmd: Any) -> str:
    """A refused command's errors: the field, the value given and what is allowed."""
    parts = []
    for e in exc.errors():
        loc = ".".join(str(p) for p in e["loc"][1:])  # after the command's tag
        if e["type"] in ("union_tag_invalid", "union_tag_not_found") and not e["loc"]:
            got = f" = {e['ctx']['tag']!r}" if e["type"] == "union_tag_invalid" else " missing"
            parts.append(f"command type{got}; allowed: {', '.join(msg.COMMAND_TYPES)}")
        elif e["type"] == "missing":
            parts.append(f"{loc}: missing (required)")
        elif e["type"] == "union_tag_invalid":  # a wall's type
            parts.append(f"{loc} type = {e['ctx']['tag']!r}; allowed: {e['ctx']['expected_tags'].replace(chr(39), '')}")
        else:
            parts.append(f"{loc or 'command'} = {e.get('input')!r}: {e['msg']}")
    return "; ".join(parts)


__all__ = ["CommandError", "CommandQueueFull", "WarmWorker", "WorkerError", "WorkerHandle"]
