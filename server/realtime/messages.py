"""The worker's messages: the commands it takes and the events it emits, frozen and validated.

Commands (parent to worker, through the bounded command queue; also the REST bodies):

* :class:`SetGains` ``values`` by name, validated against the law's gain schema before they
  are queued (:meth:`server.realtime.handle.WorkerHandle.send`), applied bumplessly (rate limit);
* :class:`Pause`, :class:`Resume`, :class:`Stop`, :class:`ResetFault`;
* :class:`WallAdd` (a :data:`sim.environment.WallModel`), :class:`WallUpdate` (some of a wall's
  fields), :class:`WallRemove`;
* :class:`OperatorTarget`: the virtual coupling's set point [m] in the master's task frame, or a
  single arm's task target (the reference moves there and holds).

The operator's heartbeat is not a command: it is a time stamp the parent writes into the
telemetry ring's header (:meth:`server.realtime.telemetry.Ring.beat`), which the loop reads every tick.

Events (worker to parent): :class:`Started`, :class:`Clock` (the loop's time origin), :class:`Applied` (a command in effect from a
given tick), :class:`Rejected` (a command the worker refused), :class:`Fault`, :class:`Hold`,
:class:`WorkerError` (it could not start, or the loop raised) and :class:`Finished`.
"""

from __future__ import annotations

from typing import Annotated, Any, Literal

import pydantic
from pydantic import Field, FiniteFloat

from sim.environment import WallModel

_CONFIG = pydantic.ConfigDict(extra="forbid", frozen=True)
WallName = Annotated[str, Field(min_length=1, max_length=64, pattern=r"^[A-Za-z0-9_.-]+$")]


class _Message(pydantic.BaseModel):
    model_config = _CONFIG


# -- commands -----------------------------------------------------------------------------------
class SetGains(_Message):
    type: Literal["gains"] = "gains"
    values: dict[str, FiniteFloat | tuple[FiniteFloat, ...]] = Field(min_length=1, description="gains by name")


class Pause(_Message):
    type: Literal["pause"] = "pause"


class Resume(_Message):
    type: Literal["resume"] = "resume"


class Stop(_Message):
    type: Literal["stop"] = "stop"


class ResetFault(_Message):
    type: Literal["reset_fault"] = "reset_fault"


class WallAdd(_Message):
    type: Literal["wall_add"] = "wall_add"
    name: WallName
    wall: WallModel


class WallFields(_Message):
    """Some of a wall's fields (the others keep their values)."""

    stiffness: Annotated[float, Field(ge=0.0, allow_inf_nan=False)] | None = None
    damping: Annotated[float, Field(ge=0.0, allow_inf_nan=False)] | None = None
    enabled: bool | None = None
    center: tuple[FiniteFloat, ...] | None = None
    half: tuple[FiniteFloat, ...] | None = None
    point: tuple[FiniteFloat, ...] | None = None
    normal: tuple[FiniteFloat, ...] | None = None

    def given(self) -> dict[str, Any]:
        return {k: (list(v) if isinstance(v, tuple) else v) for k, v in self.model_dump(exclude_none=True).items()}


class WallUpdate(_Message):
    type: Literal["wall_update"] = "wall_update"
    name: WallName
    fields: WallFields


class WallRemove(_Message):
    type: Literal["wall_remove"] = "wall_remove"
    name: WallName


class OperatorTarget(_Message):
    type: Literal["operator_target"] = "operator_target"
    target: tuple[FiniteFloat, ...] = Field(min_length=1, description="[m], the master's task frame")


Command = Annotated[
    SetGains | Pause | Resume | Stop | ResetFault | WallAdd | WallUpdate | WallRemove | OperatorTarget,
    Field(discriminator="type"),
]
COMMAND: pydantic.TypeAdapter[Any] = pydantic.TypeAdapter(Command)
COMMAND_TYPES = ("gains", "pause", "resume", "stop", "reset_fault", "wall_add", "wall_update", "wall_remove",
                 "operator_target")


# -- events -------------------------------------------------------------------------------------
class Warm(_Message):
    """A warm worker is ready: everything imported and the compiled code loaded (``seconds``)."""

    type: Literal["warm"] = "warm"
    seconds: float


class Warming(_Message):
    """The worker has built its experiment and opened its devices, and now loads its compiled
    code: from the kernel cache in about a second, or, the first time a law and robot run on this
    machine (or after an edit of the kernels), compiling it, which takes minutes. The parent
    waits for that without its start timeout (:attr:`server.realtime.handle.WorkerHandle.warming_since`)."""

    type: Literal["warming"] = "warming"


class Started(_Message):
    type: Literal["started"] = "started"
    layout: tuple[tuple[str, int], ...] = Field(description="the telemetry columns: (name, width)")
    kind: str
    realtime: dict[str, Any] = Field(description="what the OS granted: sched, cpu, timer_slack_ns")
    pid: int
    rate: float
    compiled_loop: bool

    @property
    def columns(self) -> list[str]:
        from .telemetry import Layout

        return Layout(self.layout).names()


class Clock(_Message):
    """The loop's time origin: its recorded ``wall`` column is seconds since ``t0_ns``
    (CLOCK_MONOTONIC, the clock of ``time.monotonic_ns``). Sent once, as the loop starts."""

    type: Literal["clock"] = "clock"
    t0_ns: int


class Applied(_Message):
    """Commands in effect from tick ``tick`` on: their ``seqs`` (the handle's numbers) and
    types, in the order they were applied (one event per tick, however many were taken)."""

    type: Literal["applied"] = "applied"
    tick: int
    seqs: tuple[int, ...]
    commands: tuple[str, ...]


class CommandError(ValueError):
    """A command refused as bad input: names the field, the value, what is allowed (before it
    reaches the worker, or by the experiment: walls where there is no environment...)."""


class Rejected(_Message):
    """A command the worker refused: nothing changed. ``bug``: the command raised an exception
    that is not bad input (:mod:`server.inputs`), a fault of the server; ``message`` then
    holds its traceback."""

    type: Literal["rejected"] = "rejected"
    seq: int
    command: str
    message: str
    bug: bool = False


class Fault(_Message):
    type: Literal["fault"] = "fault"
    fault: str
    message: str


class Stall(_Message):
    """More ticks missed in a row than the limit, on a run that goes on (the simulator's
    default, :attr:`server.realtime.spec.ExperimentSpec.stops_on_missed`): reported, not latched."""

    type: Literal["stall"] = "stall"
    t: float = Field(description="the deadline of the first tick after the stall [s]")
    missed: int = Field(description="ticks missed in a row")
    message: str


class Hold(_Message):
    type: Literal["hold"] = "hold"
    t: float
    q: tuple[float, ...]


class WorkerError(_Message):
    type: Literal["error"] = "error"
    error: str = Field(description="the exception's type")
    message: str
    trace: str = ""


class Finished(_Message):
    type: Literal["finished"] = "finished"
    reason: str
    ticks: int
    missed: int
    faults: dict[str, str]
    t_end: float
    wall_end: float
    #: CLOCK_MONOTONIC [ns]: when the parent asked for the stop (the ring's stop slot; 0: it did
    #: not), and when the loop, having read it, zeroed the devices' torque (0: not stopped so)
    stop_requested_ns: int = 0
    zeroed_ns: int = 0


Event = Annotated[Warm | Warming | Started | Clock | Applied | Rejected | Fault | Stall | Hold | WorkerError | Finished, Field(discriminator="type")]


__all__ = [
    "COMMAND", "COMMAND_TYPES", "Applied", "Clock", "Command", "CommandError", "Event", "Fault", "Finished", "Hold", "OperatorTarget", "Pause",
    "Rejected", "ResetFault", "Resume", "SetGains", "Stall", "Started", "Stop", "WallAdd", "WallFields", "WallRemove",
    "WallUpdate", "Warm", "Warming", "WorkerError",
]
