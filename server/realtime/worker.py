"""The realtime worker: one experiment in its own OS process (multiprocessing, spawn).

Parent side, :class:`server.realtime.handle.WorkerHandle` (in :mod:`server.realtime.handle`):

* ``start()`` spawns the process, which builds the experiment, opens the devices, warms up
  the compiled code and only then starts its clock; ``start`` returns the worker's start
  message (telemetry columns, what realtime means the OS granted) or raises the worker's
  error (e.g. :class:`server.realtime.devices.DeviceUnavailable` naming what to install);
* ``send(command)`` validates the command (gains against the law's schema, walls, targets) and
  puts it on a bounded queue without blocking: a full queue raises :class:`CommandQueueFull`
  (defined here, with :class:`WorkerError`, and raised there);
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
import time
import traceback
from typing import TYPE_CHECKING, Any

from controllers.lazy import lazy_import

from . import cpus as _cpus  # noqa: F401  (notes the server's CPUs before any worker narrows them)
from . import messages as msg
from . import telemetry
from .inputs import is_input_error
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
            fast.warm_up(exp, LoopState())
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
    st = LoopState()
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


class LoopState:
    """The worker loop's own state, shared with the compiled loop (server.realtime._fast_loop;
    also the state of an offline run on it, server.realtime.offline)."""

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
            compiled_loop.CompiledLoop(DeadlineClock(1000.0), ring, 1, -1, 20).warm_up(exp, LoopState())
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


def _python_tick(exp: Any, writer: telemetry.Writer, spec: ExperimentSpec, st: LoopState, w: Any, t0: int, T: float) -> None:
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

