"""The live commands of a running realtime experiment: gains, walls, the operator's target, a
fault's reset, and the operator lease that lets one client at a time send them. Each is
validated here, queued to the worker and answered once the worker has applied it (the tick
from which it applies), or refused with the reason."""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Iterator, Mapping
from contextlib import contextmanager
from typing import TYPE_CHECKING, Any

import pydantic

import scenarios
from controllers import GainError

from ..realtime import messages as msg
from ..realtime.inputs import input_errors
from ..realtime.worker import CommandQueueFull
from ..store import ACTIVE
from .errors import BadRequest, Busy, Conflict, InternalError
from .live import LEASE_S, MAX_INFLIGHT, Live, jsonable
from .requests import ANONYMOUS

if TYPE_CHECKING:
    from ..realtime.session import Session
    from ..store import ExperimentRow

log = logging.getLogger("teletune.lab")


class LiveCommands:
    """The commands part of :class:`server.lab.Lab` (a base class of it): it uses the Lab's
    ``live`` table, its lock and its row lookups."""

    live: dict[str, Live]
    _lock: threading.RLock

    def _row(self, eid: str) -> ExperimentRow:
        raise NotImplementedError

    def _live(self, eid: str, row: ExperimentRow | None = None) -> Live:
        raise NotImplementedError

    def describe(self, eid: str) -> dict[str, Any]:
        raise NotImplementedError

    def _update(self, eid: str, **fields: Any) -> None:
        raise NotImplementedError

    # -- live commands -----------------------------------------------------------------------
    def _claim(self, eid: str, lv: Live, client: str) -> None:
        """Take or renew the operator lease for ``client``; another holder's gives 409."""
        now = time.monotonic()
        with self._lock:
            if lv.lease is not None and lv.lease[0] != client and lv.lease[1] > now:
                left = lv.lease[1] - now
                raise Conflict(f"experiment {eid} is operated by client {lv.lease[0]!r}; its lease ends {left:.1f} s "
                               f"after its last command, or when it is released", holder=lv.lease[0],
                               expires_in_s=round(left, 3))
            lv.lease = (client, now + LEASE_S)

    def release(self, eid: str, client: str) -> dict[str, Any]:
        """Give the operator lease back (only its holder can)."""
        lv = self._live(eid)
        with self._lock:
            if lv.lease is not None and lv.lease[0] != client and lv.lease[1] > time.monotonic():
                raise Conflict(f"experiment {eid}'s lease is held by client {lv.lease[0]!r}, not {client!r}",
                               holder=lv.lease[0])
            lv.lease = None
        return {"lease": None}

    def _running_session(self, eid: str, what: str, client: str | None = None) -> tuple[Live, Session]:
        row = self._row(eid)
        lv = self._live(eid, row)
        if row.status not in ACTIVE or lv.session is None:
            if row.mode == "simulate":
                raise Conflict(f"experiment {eid} is a simulate run; {what} applies to a running realtime experiment "
                               "(a simulate run's settings are fixed at creation: use overrides)")
            raise Conflict(f"experiment {eid} is {row.status}; {what} applies to a running or paused experiment")
        if client is not None:
            self._claim(eid, lv, client)
        return lv, lv.session

    @contextmanager
    def _slot(self, lv: Live) -> Iterator[None]:
        """One of the :data:`MAX_INFLIGHT` places of an experiment's commands: a request beyond
        them gets 429 at once instead of queueing, so a flood never slows the loop."""
        with self._lock:
            if lv.inflight >= MAX_INFLIGHT:
                raise Busy(f"{lv.inflight} commands of this experiment are waiting for the worker (at most "
                           f"{MAX_INFLIGHT}); retry later", retry_after_s=0.05)
            lv.inflight += 1
        try:
            with lv.lock:
                yield
        finally:
            with self._lock:
                lv.inflight -= 1

    def _send(self, lv: Live, cmd: msg.Command, timeout: float = 2.0) -> Any:
        """Queue ``cmd`` and wait for the worker's answer: the Applied event, or an error."""
        if lv.session is None:
            raise Conflict("the experiment has ended")
        try:
            seq = lv.session.send(cmd)
        except CommandQueueFull as exc:
            raise Busy(str(exc)) from None
        except input_errors() as exc:
            raise BadRequest(str(exc)) from None
        ev = lv.session.wait_event(
            lambda e: (isinstance(e, msg.Applied) and seq in e.seqs) or (isinstance(e, msg.Rejected) and e.seq == seq)
            or isinstance(e, msg.Finished), timeout)
        if isinstance(ev, msg.Rejected) and ev.bug:  # the experiment's code failed: not the request's fault
            log.error("the worker failed on a %s command:\n%s", ev.command, ev.message)
            raise InternalError(f"the worker failed on the {ev.command} command (a fault of the server, logged): "
                                f"{ev.message.splitlines()[0]}")
        if isinstance(ev, msg.Rejected):
            raise BadRequest(ev.message)
        if isinstance(ev, msg.Finished):
            raise Conflict(f"the experiment ended ({ev.reason}) before the worker applied the command")
        if ev is None:
            raise Conflict(f"the worker did not apply the command within {timeout:g} s (it is stopping)")
        return ev

    def set_gains(self, eid: str, values: Mapping[str, Any], client: str = ANONYMOUS) -> dict[str, Any]:
        """Validate against the law's schema, apply in the worker (bumpless), and return the
        gains in force once the worker has applied them."""
        lv, _ = self._running_session(eid, "a gain change")
        try:
            lv.schema.model.model_validate(dict(values))
            lv.schema.validate(values, base=lv.gains)
        except pydantic.ValidationError as exc:
            raise BadRequest(_gain_errors(exc, lv.schema), errors=exc.errors(include_url=False, include_context=False)) from None
        except GainError as exc:
            raise BadRequest(str(exc)) from None
        self._claim(eid, lv, client)
        clean = {k: (tuple(v) if isinstance(v, list | tuple) else v) for k, v in values.items()}
        with self._slot(lv):
            ev = self._send(lv, msg.SetGains(values=clean))
            new = lv.schema.validate(values, base=lv.gains)
            lv.gains = jsonable(new)
            self._update(eid, gains=lv.gains)
        s = lv.session
        t0 = s.clock_t0_ns if s is not None else None
        return {"gains": lv.gains, "applied_tick": ev.tick, "clock_t0_s": None if t0 is None else t0 * 1e-9}

    def walls(self, eid: str) -> dict[str, Any]:
        row = self._row(eid)
        lv = self._live(eid, row)
        return {"walls": lv.walls}

    def put_walls(self, eid: str, walls: Mapping[str, Any], client: str = ANONYMOUS) -> dict[str, Any]:
        lv, _ = self._running_session(eid, "a wall change")
        if lv.kind != "teleop":
            raise Conflict(f"experiment {eid} is a single-arm run; walls apply to a teleoperation experiment")
        from sim.environment import WALL_ADAPTER

        try:
            models = {str(k): WALL_ADAPTER.validate_python(v) for k, v in walls.items()}
            for k in models:
                msg.WallRemove(name=k)  # validates the name
        except pydantic.ValidationError as exc:
            raise BadRequest(scenarios.describe_errors(exc)) from None
        self._claim(eid, lv, client)
        applied: list[int] = []  # the worker tick of each command's Applied event

        def send(cmd: msg.Command) -> None:
            applied.append(self._send(lv, cmd).tick)

        with self._slot(lv):
            old = dict(lv.walls)
            for name in old:
                if name not in models:
                    send(msg.WallRemove(name=name))
                    lv.walls.pop(name, None)
            for name, model in models.items():
                d = model.model_dump(mode="json")
                if name not in old:
                    send(msg.WallAdd(name=name, wall=model))
                elif old[name] != d:
                    if old[name]["type"] == d["type"]:
                        fields = {k: v for k, v in d.items() if k != "type" and old[name].get(k) != v}
                        send(msg.WallUpdate(name=name, fields=msg.WallFields(**fields)))
                    else:
                        send(msg.WallRemove(name=name))
                        send(msg.WallAdd(name=name, wall=model))
                lv.walls[name] = d
        # applied_tick: from this worker tick on every wall of the body acts (None: nothing changed)
        return {"walls": lv.walls, "applied_tick": max(applied) if applied else None}

    def operator(self, eid: str, target: tuple[float, ...], client: str = ANONYMOUS) -> dict[str, Any]:
        lv, _ = self._running_session(eid, "an operator target", client)
        with self._slot(lv):
            ev = self._send(lv, msg.OperatorTarget(target=target))
        return {"target": list(target), "applied_tick": ev.tick}

    def reset_fault(self, eid: str, client: str = ANONYMOUS) -> dict[str, Any]:
        lv, _ = self._running_session(eid, "a fault reset", client)
        with self._slot(lv):
            ev = self._send(lv, msg.ResetFault())
        # the experiment, and the worker tick from which the fault is cleared
        return {**self.describe(eid), "applied_tick": ev.tick}


def _gain_errors(exc: pydantic.ValidationError, schema: Any) -> str:
    out = []
    for e in exc.errors():
        name = str(e["loc"][0]) if e["loc"] else "gains"
        spec = schema.by_name.get(name)
        allowed = schema.allowed(spec) if spec is not None else "valid gains: " + ", ".join(schema.names())
        if e["type"] == "extra_forbidden":
            out.append(f"gain {name!r} is not a gain of {schema.law}; valid gains: {', '.join(schema.names())}")
        else:
            out.append(f"gain {name!r} = {e.get('input')!r} is not allowed; {allowed}")
    return "; ".join(dict.fromkeys(out))


__all__ = ["LiveCommands"]
