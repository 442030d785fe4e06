"""The realtime worker: one experiment in its own OS process (multiprocessing, spawn).

Parent side, :class:`WorkerHandle`:

* ``start()`` spawns the process, which builds the experiment, opens the devices, warms up
  the compiled code and only then starts its clock; ``start`` returns the worker's start
  message (telemetry columns, what realtime means the OS granted) or raises the worker's
  error (e.g. :class:`server.realtime.devices.DeviceUnavailable` naming what to install);
* ``send(command)`` validates the command (gains against the law's schema, walls, targets) and
  puts it on a bounded queue without blocking: a full queue raises :class:`CommandQueueFull`;
* ``reader()`` is a :class:`server.realtime.telemetry.Reader` on the shared ring; ``events()`` drains
  the worker's messages (faults, holds, the end);
* ``wait()`` / ``stop()``; ``alive`` and ``exitcode`` report a worker that died.

Worker side, :func:`worker_main`: the loop of :class:`server.realtime.rt.DeadlineClock`. Each tick runs
``experiment.tick`` (wake to torque written: the ``compute_us`` column), writes the telemetry
record, then takes commands (:func:`take_commands`: the first always, at most
``MAX_COMMANDS_PER_TICK``, more only within ``COMMAND_BUDGET_NS`` of the intake's start); they are
applied before the next tick, all at once. A stop bypasses the queue: the parent sets the ring's
stop slot (:meth:`server.realtime.telemetry.Ring.request_stop`) and the loop reads it at every wake,
before the tick, so it ends within a tick however full the queue or long the ticks. An experiment with a compiled
tick runs its ticks in the compiled loop (:mod:`server.realtime._fast_loop`) instead, which comes
back to this loop only when Python has to act (commands, a fault, a hold, the end). ``busy_us`` is the previous
tick's whole time, commands and telemetry included. It checks every tick that its parent is
alive: if not, it zeroes the torques and exits (well within 100 ms). More than 20 missed ticks
in a row latch ``missed_ticks`` and stop the run safely (zero torque) on the Omni; on the
simulator they are reported as a :class:`server.realtime.messages.Stall` and the run goes on
(:attr:`server.realtime.spec.ExperimentSpec.stops_on_missed`).
"""

from __future__ import annotations

import functools
import gc
import multiprocessing as mp
import os
import queue
import signal
import threading
import time
import traceback
from typing import TYPE_CHECKING, Any

from controllers.lazy import lazy_import

from . import cpus as _cpus  # noqa: F401  (notes the server's CPUs before any worker narrows them)
from . import messages as msg
from . import telemetry
from .inputs import is_input_error
from .messages import CommandError
from .spec import ExperimentSpec, WorkerConfig

if TYPE_CHECKING:
    from . import compiled_loop
else:  # the compiled loop: loaded by the worker process, not by the server that starts it
    compiled_loop = lazy_import("server.realtime.compiled_loop")

MAX_COMMANDS_PER_TICK = 4
COMMAND_BUDGET_NS = 150_000  # [ns] from the start of a tick's command intake: after the first command, no more past it
COMMAND_QUEUE_SIZE = 256
COMPILE_TIMEOUT = 1800.0  # [s] a worker's warm-up may take: a cold compile on a loaded 2-core host


class WorkerError(RuntimeError):
    """The worker failed to start, or died; the message says how."""


class CommandQueueFull(RuntimeError):
    pass


def _ctx() -> Any:
    return mp.get_context("spawn")


def worker_main(spec_json: str, config_json: str, ring_name: str, cmd_q: Any, ev_q: Any, parent_pid: int) -> None:
    """The worker process (started through :func:`server.realtime.lifeline.run`: the parent's death ends
    it within 0.5 s in any phase; the loop itself notices it within a tick and zeroes the
    torques first)."""
    from .experiment import build
    from .rt import DeadlineClock, realtime_setup

    # A terminal's Ctrl-C, and the SIGTERM of timeout or a service manager, reach the whole
    # process group; the parent decides how the run stops (a stop command, or its death: then
    # the loop zeroes the torque and leaves), so the loop itself ignores both.
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, signal.SIG_IGN)
    spec = ExperimentSpec.model_validate_json(spec_json)
    config = WorkerConfig.model_validate_json(config_json)
    exp = None
    writer = None
    try:
        exp = build(spec, config)
        ring = telemetry.Ring.attach(ring_name)
        if ring.width != exp.width:
            raise WorkerError(f"telemetry ring has width {ring.width}, the experiment needs {exp.width}")
        writer = telemetry.Writer(ring)
        ev_q.put(msg.Warming())  # what follows may compile for minutes: the parent waits for it
        # warm-up: a tick at t = 0 with dt = 0 changes nothing (no time passes for the plant,
        # the law's state or the rate limit) but loads every compiled function it touches
        for _ in range(3):
            exp.tick(0, 0.0, 0.0, (0.0, 0.0, 0, 0))
        exp.after_warm_up()
        clock = DeadlineClock(spec.rate, spin=float(os.environ.get("TELETUNE_SPIN_S", "2e-4")))
        n_ticks = None if spec.duration is None else round(spec.duration * spec.rate)
        fast = None
        if exp.fast_capable and spec.compiled_loop:  # the whole loop compiled, for the compiled tick (server.realtime._fast_loop)
            fast = compiled_loop.CompiledLoop(clock, ring, n_ticks, parent_pid, spec.miss_run_limit)
            fast.warm_up(exp, _LoopState())
        # SCHED_FIFO and the CPU only now: a warm-up that compiles (minutes, the first time)
        # must not hold a CPU at realtime priority over the server and everything else on it
        rt = realtime_setup() if spec.realtime else {"sched": "other", "cpu": None, "timer_slack_ns": None}
        ev_q.put(msg.Started(layout=exp.layout.columns, kind=exp.kind, realtime=rt, pid=os.getpid(), rate=spec.rate,
                             compiled_loop=fast is not None))
    except BaseException as exc:  # report and leave: nothing has moved yet
        ev_q.put(msg.WorkerError(error=type(exc).__name__, message=str(exc), trace=traceback.format_exc()))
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
    # t = 0 a little ahead (the parent has just been told the loop starts): the first tick is
    # then on time instead of missed (it was, by the set-up below, and the arm got 1 ms of zero torque)
    clock.restart(lead=max(clock.T, 0.005))
    ev_q.put(msg.Clock(t0_ns=clock.t0_ns))
    exp.last_heartbeat = 0.0  # a run starts with a heartbeat; later ones come through the ring's header
    fault_col = exp.layout.index("fault")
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
                if why == compiled_loop.R_PARENT:
                    _parent_gone(exp, writer)
                if why == compiled_loop.R_END:
                    break
                if why == compiled_loop.R_STOP:
                    reason = "stopped"
                    break
                t0 = st.wake_ns
                w = st.wake
                writer.sync()
                if why == compiled_loop.R_STATUS:  # the tick ran: latch its fault, then record it
                    exp.fast_status(st.status)
                    exp.rec[fault_col] = exp.fault_code
                    writer.write(exp.rec)
                elif why == compiled_loop.R_HANDOVER:
                    _python_tick(exp, writer, spec, st, w, t0, T)
            else:
                w = clock.wait()
                if n_ticks is not None and w.k >= n_ticks:  # ticks 0 .. n_ticks - 1
                    st.missed_total += n_ticks - 1 - st.prev_k  # deadlines skipped before the end
                    break
                t0 = time.monotonic_ns()
                st.missed_total += w.missed
                if ring.header[telemetry.STOP]:  # a stop request, past the command queue: no more ticks
                    reason = "stopped"
                    break
                beat = ring.last_beat(clock.t0_ns)
                if beat is not None and beat > exp.last_heartbeat:
                    exp.last_heartbeat = beat
                _python_tick(exp, writer, spec, st, w, t0, T)
            st.taken += take_commands(exp, cmd_q, ev_q, w.now, st.prev_k + 1)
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
            if "missed_ticks" in exp.faults and spec.stops_on_missed:
                exp.zero()
                reason = "safe_stop"
                break
    except BaseException as exc:
        reason = f"error: {type(exc).__name__}: {exc}"
        ev_q.put(msg.WorkerError(error=type(exc).__name__, message=str(exc), trace=traceback.format_exc()))
    finally:
        gc.enable()
        exp.zero()
        zeroed_ns = time.monotonic_ns()
        exp.close()
        if writer is not None:
            writer.sync()
            writer.finish()
        ev_q.put(msg.Finished(reason=reason, ticks=writer._count if writer else 0, missed=st.missed_total,
                              faults=dict(exp.faults), t_end=st.prev_k * T, wall_end=st.prev_now,
                              stop_requested_ns=ring.stop_requested_ns if reason == "stopped" else 0,
                              zeroed_ns=zeroed_ns if reason == "stopped" else 0))


def take_commands(exp: Any, cmd_q: Any, ev_q: Any, now: float, next_tick: int,
                  clock_ns: Any = time.monotonic_ns) -> int:
    """Between a tick and the next: take commands off the queue, and apply each to the
    experiment at time ``now`` [s]: the first one always, then more while fewer than
    ``MAX_COMMANDS_PER_TICK`` were taken and less than ``COMMAND_BUDGET_NS`` have passed since
    this intake began. So a flood cannot take the loop's time, and a tick of any length (a slow
    law, a loaded host) still lets one command through per tick. (A stop does not wait here at
    all: it comes through the ring's header, read at every wake.)
    All are in effect from tick ``next_tick`` on (the next deadline; a missed one moves it
    later), which one :class:`~server.realtime.messages.Applied` event says; a command the experiment
    refuses gives a :class:`~server.realtime.messages.Rejected` event and changes nothing. The queue
    holds ``(seq, command)``. Returns the number taken."""
    start = clock_ns()
    taken = 0
    seqs: list[int] = []
    kinds: list[str] = []
    for i in range(MAX_COMMANDS_PER_TICK):
        if i > 0 and clock_ns() - start > COMMAND_BUDGET_NS:
            break
        try:
            seq, cmd = cmd_q.get_nowait()
        except queue.Empty:
            break
        taken += 1
        try:
            exp.command(cmd, now)
        except Exception as exc:  # the loop goes on: the command is refused, a bug reported as one
            bug = not is_input_error(exc)
            text = f"{type(exc).__name__}: {exc}\n{traceback.format_exc()}" if bug else str(exc)
            ev_q.put(msg.Rejected(seq=seq, command=cmd.type, message=text, bug=bug))
        else:
            seqs.append(seq)
            kinds.append(cmd.type)
    if seqs:
        ev_q.put(msg.Applied(tick=next_tick, seqs=tuple(seqs), commands=tuple(kinds)))
    return taken


class _LoopState:
    """The worker loop's own state, shared with the compiled loop (server.realtime._fast_loop)."""

    def __init__(self) -> None:
        self.prev_k = -1  # the last executed tick
        self.missed_total = 0
        self.busy_prev = 0.0  # [us] the previous tick's whole time
        self.taken = 0  # commands taken off the queue
        self.prev_now = 0.0
        self.wake: Any = None
        self.wake_ns = 0
        self.status = 0


# -- a worker spawned ahead ---------------------------------------------------------------------
#: the experiments a warm worker builds and ticks to load the compiled code (one of each kernel
#: family: teleoperation with and without a redundant slave, a compiled Chapter 3-4 arm), the
#: dashboard's default study first: on a cold cache the warm-up compiles them, and a start sent
#: meanwhile waits only for the one under way (see :func:`warm_main`)
WARM_SCENARIOS = ("ch8-teleop-redundant", "ch7-teleop-offset", "ch3-emk-nullspace")


def warm_main(cmd_q: Any, ev_q: Any, parent_pid: int) -> None:
    """A worker spawned ahead (:class:`WarmWorker`): import everything, load the compiled code
    of the loop and the ticks, report :class:`~server.realtime.messages.Warm`, then wait for the start
    message ``("start", spec_json, config_json, ring_name)`` and run :func:`worker_main`. It
    leaves when its parent does."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, signal.SIG_IGN)
    t0 = time.perf_counter()
    try:  # a start that arrives meanwhile ends the warm-up after the scenario under way (which,
        # on a cold cache, is compiling: minutes each), instead of after all of them
        _load_compiled_code(stop=lambda: not cmd_q.empty())
    except BaseException as exc:  # a worker that cannot warm up still runs cold
        ev_q.put(msg.WorkerError(error=type(exc).__name__, message=f"warm-up: {exc}", trace=traceback.format_exc()))
    ev_q.put(msg.Warm(seconds=time.perf_counter() - t0))
    while True:
        try:
            item = cmd_q.get(timeout=0.2)
        except queue.Empty:
            if os.getppid() != parent_pid:
                return
            continue
        if isinstance(item, tuple) and item and item[0] == "start":
            _, spec_json, config_json, ring_name = item
            worker_main(spec_json, config_json, ring_name, cmd_q, ev_q, parent_pid)
            return


def _load_compiled_code(scenario_ids: tuple[str, ...] = WARM_SCENARIOS, stop: Any = None) -> None:
    """Build and tick (at t = 0, dt = 0: nothing moves) one experiment of each kernel family
    (or of each of ``scenario_ids``), and load their compiled loops, so that the cached compiled
    code is loaded in this process (compiled first, if the cache does not have it:
    ``teletune precompile`` passes every built-in scenario). ``stop()`` true before a scenario:
    leave the rest."""
    from robots.claims import claim

    for i, sid in enumerate(scenario_ids):
        if i and stop is not None and stop():
            return
        with claim(unit_name("loop", sid)):  # compiled once, whoever else is compiling it now
            load_loop(sid)


def load_loop(sid: str) -> None:
    """Build built-in scenario ``sid`` as a realtime experiment on the simulator, tick it twice
    (at t = 0, dt = 0: nothing moves) and load its compiled loop: its compiled code is then
    loaded in this process (and compiled into the cache first, if it was not there)."""
    from .experiment import build
    from .rt import DeadlineClock

    exp = build(ExperimentSpec(scenario=sid))
    for _ in range(2):
        exp.tick(0, 0.0, 0.0, (0.0, 0.0, 0, 0))
    if exp.fast_capable:
        ring = telemetry.Ring.create(exp.width, 1024)
        try:
            compiled_loop.CompiledLoop(DeadlineClock(1000.0), ring, 1, -1, 20).warm_up(exp, _LoopState())
        finally:
            ring.close()
    exp.close()


@functools.cache
def unit_ids(sid: str) -> tuple[Any, ...]:
    """The ids of the compiled unit built-in scenario ``sid`` runs: ("teleop", master model id,
    slave model id), or (law id, model id) of a single arm (-1: a law without compiled code)."""
    import scenarios

    built = scenarios.build(scenarios.load(sid))
    if isinstance(built, scenarios.TeleopSetup):
        pair = built.robot
        return ("teleop", pair.master.model_id, pair.slave.model_id)
    return (getattr(built.law, "law_id", -1), built.robot.model_id)


def unit_name(kind: str, sid: str) -> str:
    """The name of a compile claim (robots.claims): ``kind`` ("loop", "offline") and the ids of
    ``sid``'s unit, e.g. ``loop-teleop-1-2``: scenarios that run the same unit share it."""
    return "-".join(str(v) for v in (kind, *unit_ids(sid)))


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


def _python_tick(exp: Any, writer: telemetry.Writer, spec: ExperimentSpec, st: _LoopState, w: Any, t0: int, T: float) -> None:
    """One tick in Python (every experiment; for the compiled tick's experiments, the ticks it
    hands over): the missed-ticks fault, the tick, its timing columns, the record."""
    if w.missed > spec.miss_run_limit:
        text = f"{w.missed} ticks missed in a row at t = {w.deadline:.4f} s (limit {spec.miss_run_limit})"
        if spec.stops_on_missed:
            exp.fault("missed_ticks", text)
        else:
            exp.events.append(msg.Stall(t=w.deadline, missed=w.missed, message=text + "; the simulator goes on"))
    dt = (w.k - st.prev_k) * T if st.prev_k >= 0 else 0.0
    rec = exp.tick(w.k, w.k * T, dt, (w.late, w.now, st.missed_total, w.missed))
    L = exp.layout
    rec[L.index("compute_us")] = (time.monotonic_ns() - t0) * 1e-3  # compute: wake to torque written
    rec[L.index("busy_us")] = st.busy_prev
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
