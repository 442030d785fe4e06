"""What the routers share: the service behind them (the :class:`server.lab.Lab` of the app),
typed query parameters, the error answers and their OpenAPI description."""

from __future__ import annotations

import datetime as dt
import math
import re
from typing import Annotated, Any

from fastapi import Depends, Header, Query, Request
from fastapi.responses import JSONResponse
from pydantic import BeforeValidator

from ..lab import EXPERIMENT_ID, Lab, NotFound
from .models import ErrorBody

EID = re.compile(EXPERIMENT_ID)
#: the largest integer the stores hold (SQLite INTEGER, PostgreSQL BIGINT): an offset beyond it
#: is refused (422) instead of overflowing in the database (500)
MAX_INT64 = 2**63 - 1
_ISO = re.compile(r"^\d{4}-\d{2}-\d{2}([T ]\d{2}:\d{2}(:\d{2}(\.\d+)?)?(Z|[+-]\d{2}:?\d{2})?)?$")


def _iso_datetime(v: Any) -> Any:
    """A query's date-time must be written as one (ISO 8601): pydantic alone would take a bare
    number as seconds since 1970 (``until=0.5``)."""
    if isinstance(v, str) and not _ISO.match(v.strip()):
        raise ValueError("an ISO 8601 date-time, e.g. 2026-12-17T15:00:00Z")
    return v


#: typed query parameters, validated as strictly as bodies (422 naming the parameter)
IsoDateTime = Annotated[dt.datetime, BeforeValidator(_iso_datetime)]
Limit = Annotated[int, Query(ge=1, le=1000, description="items per page")]
Offset = Annotated[int, Query(ge=0, le=MAX_INT64, description="items to skip")]
FiniteSeconds = Annotated[float, Query(allow_inf_nan=False, ge=-1e12, le=1e12, description="a time [s]")]
Client = Annotated[str, Header(alias="X-Teletune-Client", max_length=128,
                               description="who sends the command: the operator lease is held by one client at "
                                           "a time")]


async def _lab(request: Request) -> Lab:
    """(async: no thread-pool hop for a route on the event loop)"""
    return request.app.state.lab  # type: ignore[no-any-return]


#: the service behind every route (the dashboard calls the same methods)
LabDep = Annotated[Lab, Depends(_lab)]

#: the error answers every route may give, documented with their body (``ErrorBody``)
ERRORS: dict[int | str, dict[str, Any]] = {
    code: {"model": ErrorBody, "description": text} for code, text in (
        (400, "Bad request"), (401, "A bearer token is needed (a server started with --token)"),
        (404, "Not found"), (409, "Conflict with the resource's state"), (413, "Body too large"),
        (421, "Host is not a name this server is bound to"), (422, "Invalid: names the field, the value and what is "
                                                                  "allowed"),
        (429, "Too many commands in flight"), (500, "A fault of the server, logged with its traceback"),
        (503, "The device is unavailable"))}


def error(status: int, message: str, **detail: Any) -> JSONResponse:
    return JSONResponse({"detail": {"message": message, **detail}}, status_code=status)


def links(param: str, operations: list[str]) -> dict[int | str, dict[str, Any]]:
    """OpenAPI links from a create route's 201 (its body's ``id``) to the routes that take that
    id as ``param``: clients, and the fuzzer's stateful phase, follow them to what was made."""
    return {201: {"description": "Created", "links": {
        op: {"operationId": op, "parameters": {param: "$response.body#/id"}} for op in operations}}}


def binary(*media_types: str, description: str = "Successful Response",
           json: dict[str, Any] | None = None) -> dict[int | str, dict[str, Any]]:
    """The 200 of a route that answers with a file (PNG, CSV, Parquet, MCAP...): a binary
    string, or for ``application/json`` the JSON Schema ``json``."""
    content = {t: {"schema": json if t == "application/json" and json is not None else
                   {"type": "string", "format": "binary"}} for t in media_types}
    return {200: {"description": description, "content": content}}


def clean(v: Any) -> Any:
    """JSON-safe: a non-finite float (which JSON cannot carry) or any other value JSON has no
    type for (bytes, an object) becomes its repr."""
    if isinstance(v, float) and not math.isfinite(v):
        return repr(v)
    if isinstance(v, dict):
        return {str(k): clean(x) for k, x in v.items()}
    if isinstance(v, list | tuple):
        return [clean(x) for x in v]
    return v if v is None or isinstance(v, str | int | float | bool) else repr(v)


def eid_of(eid: str) -> str:
    """``eid`` when it has the form of an experiment id, else 404 at once (no query)."""
    if not EID.fullmatch(eid):
        raise NotFound(f"experiment id {eid!r} is not an id of this server (12 hex digits); GET /api/experiments "
                       "lists them")
    return eid


def version() -> str:
    global _VERSION
    if _VERSION is None:  # importlib.metadata reads the installed files: once
        try:
            from importlib.metadata import version as _v

            _VERSION = _v("teletune")
        except Exception:
            _VERSION = "unknown"
    return _VERSION


_VERSION: str | None = None
