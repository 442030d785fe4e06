"""The REST API (FastAPI): validates, stores and forwards typed commands through
:class:`server.lab.Lab`. It never computes control. OpenAPI at ``/docs``.

Routes (names kept stable for scripts): ``/api/health``, ``/api/robots``, ``/api/controllers``,
``/api/scenarios[/{id}]``, ``/api/experiments[/{id}[/start|pause|resume|stop|reset_fault|gains|
walls|operator|data]]``, ``/api/estop``.

Security: :func:`create_app` takes the names the server is bound to and checks every request's
``Host`` header against them (DNS rebinding); bodies over 1 MB get 413; with a ``token``, every
route except ``/api/health`` needs ``Authorization: Bearer TOKEN``; CORS only for the origins
given. Errors are JSON ``{"detail": {"message": ..., ...}}``; a 422 names the field, the value
given and what is allowed, and a rejected request changes nothing.
"""

from __future__ import annotations

import datetime as dt
import hmac
import re
from collections.abc import Sequence
from typing import Annotated, Any

from fastapi import Body, FastAPI, Header, Query, Request, WebSocket, WebSocketDisconnect
from fastapi.exceptions import RequestValidationError
from fastapi.responses import HTMLResponse, JSONResponse, Response, StreamingResponse
from pydantic import BeforeValidator

import scenarios
from scenarios import ScenarioError
from scenarios.batch import BatchSpec

from . import store as _store
from .lab import (
    ANONYMOUS,
    EXPERIMENT_ID,
    BadRequest,
    Conflict,
    ExperimentRequest,
    Lab,
    LabError,
    NotFound,
    OperatorRequest,
)
from .store import STATUSES, recording

MAX_BODY = 1 << 20
_ID = re.compile(EXPERIMENT_ID)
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
#: the most samples per second a telemetry stream sends
MAX_STREAM_HZ = 100.0
CLIENT = Header(ANONYMOUS, alias="X-Teletune-Client", max_length=128,
                description="who sends the command: the operator lease is held by one client at a time")


def _version() -> str:
    global _VERSION
    if _VERSION is None:  # importlib.metadata reads the installed files: once
        try:
            from importlib.metadata import version

            _VERSION = version("teletune")
        except Exception:
            _VERSION = "unknown"
    return _VERSION


_VERSION: str | None = None


def _error(status: int, message: str, **detail: Any) -> JSONResponse:
    return JSONResponse({"detail": {"message": message, **detail}}, status_code=status)


def _links(param: str, operations: list[str]) -> dict[int | str, dict[str, Any]]:
    """OpenAPI links from a create route's 201 (its body's ``id``) to the routes that take that
    id as ``param``: clients, and the fuzzer's stateful phase, follow them to what was made."""
    return {201: {"description": "Created", "links": {
        op: {"operationId": op, "parameters": {param: "$response.body#/id"}} for op in operations}}}


def _validation_message(exc: RequestValidationError) -> tuple[str, list[dict[str, Any]]]:
    lines, errors = [], []
    for e in exc.errors():
        loc = [str(p) for p in e.get("loc", ()) if p not in ("body",)]
        path = ".".join(loc) or "body"
        allowed = e.get("msg", "")
        for prefix in ("Input should be ", "Value error, "):
            if allowed.startswith(prefix):
                allowed = allowed[len(prefix):]
        value = e.get("input")
        if e.get("type") == "extra_forbidden":
            lines.append(f"{path}: unknown field")
        elif e.get("type") == "missing":
            lines.append(f"{path}: missing (required)")
        else:
            lines.append(f"{path} = {value!r}: allowed: {allowed}")
        errors.append({"loc": loc, "type": e.get("type"), "msg": e.get("msg"), "input": _clean(value)})
    return "; ".join(lines), errors


def _clean(v: Any) -> Any:
    """JSON-safe: a non-finite float (which JSON cannot carry) or any other value JSON has no
    type for (bytes, an object) becomes its repr."""
    import math

    if isinstance(v, float) and not math.isfinite(v):
        return repr(v)
    if isinstance(v, dict):
        return {str(k): _clean(x) for k, x in v.items()}
    if isinstance(v, list | tuple):
        return [_clean(x) for x in v]
    return v if v is None or isinstance(v, str | int | float | bool) else repr(v)


class _Guard:
    """Pure ASGI middleware (cheaper than Starlette's BaseHTTPMiddleware on every request):
    the receipt time, the Host check, the body limit and the bearer token. Websockets are
    checked in their route, where the close reason can be given."""

    def __init__(self, app: Any, allowed_hosts: set[str], token: str | None):
        self.app, self.allowed_hosts, self.token = app, allowed_hosts, token

    async def __call__(self, scope: Any, receive: Any, send: Any) -> None:
        if scope["type"] != "http":
            return await self.app(scope, receive, send)
        import time

        scope.setdefault("state", {})["received"] = time.monotonic()
        headers = {k.decode("latin-1").lower(): v.decode("latin-1") for k, v in scope["headers"]}
        hosts = [v for k, v in scope["headers"] if k.lower() == b"host"]
        if len(hosts) != 1:  # two Host headers: which one a proxy and this server read may differ
            return await _error(400, f"the request has {len(hosts)} Host headers; exactly one is allowed")(
                scope, receive, send)
        host = headers.get("host", "").lower()
        name = host.rsplit(":", 1)[0] if not host.startswith("[") else host.split("]")[0] + "]"
        if name not in self.allowed_hosts:
            return await _error(421, f"Host {host!r} is not a name this server is bound to; allowed: "
                                f"{sorted(self.allowed_hosts)}")(scope, receive, send)
        size = headers.get("content-length")
        if size is not None and (not size.isdigit() or int(size) > MAX_BODY):
            return await _error(413, f"the body is {size} bytes; the limit is {MAX_BODY} bytes")(scope, receive, send)
        path = scope.get("path", "")
        if self.token is not None and path != "/api/health" and path.startswith("/api"):
            got = headers.get("authorization", "")
            if not hmac.compare_digest(got.encode(), f"Bearer {self.token}".encode()):
                return await _error(401, "this server needs 'Authorization: Bearer TOKEN' (printed when it started)")(
                    scope, receive, send)
        if size is None and scope.get("method") in ("POST", "PUT", "PATCH"):  # chunked: read it here, bounded
            body, more = b"", True
            while more:
                message = await receive()
                body += message.get("body", b"")
                more = message.get("more_body", False)
                if len(body) > MAX_BODY:
                    return await _error(413, f"the body is over {MAX_BODY} bytes, the limit")(scope, receive, send)
            sent = False

            async def replay() -> Any:
                nonlocal sent
                if not sent:
                    sent = True
                    return {"type": "http.request", "body": body, "more_body": False}
                return await receive()

            return await self.app(scope, replay, send)
        return await self.app(scope, receive, send)


def create_app(lab: Lab, hosts: Sequence[str] = ("127.0.0.1", "localhost"), token: str | None = None,
               cors_origins: Sequence[str] = (), viser_url: str | None = None, dashboard: Any = None,
               kernels: Any = None) -> FastAPI:
    """The app over ``lab``. ``hosts``: the names clients may reach it by (the Host header);
    ``token``: required as a bearer token on every route but health when set; ``dashboard``:
    the :class:`server.dashboard.Dashboard` beside it, if any (its URL and frame statistics);
    ``kernels``: a callable giving the background compilation's state for /api/health."""
    if dashboard is not None and viser_url is None:
        viser_url = dashboard.url
    # FastAPI's OpenTelemetry hooks off, whatever the environment says: nothing here may send
    # traffic beyond loopback (FASTAPI_OTEL_AUTO_CONFIGURE would add OTLP exporters)
    off = {"tracing": False, "metrics": False, "logs": False, "operation_spans": False, "auto_configure": False}
    app = FastAPI(title="teletune", version=_version(), telemetry=off,  # type: ignore[arg-type]
                  description="Teleoperation and live controller tuning of robot arms (thesis laws of Ch3-Ch8).")
    app.state.lab = lab
    allowed_hosts = {h.lower() for h in hosts}

    app.add_middleware(_Guard, allowed_hosts=allowed_hosts, token=token)

    if cors_origins:
        from fastapi.middleware.cors import CORSMiddleware

        app.add_middleware(CORSMiddleware, allow_origins=list(cors_origins), allow_methods=["*"],
                           allow_headers=["*"])

    @app.exception_handler(LabError)
    async def lab_error(request: Request, exc: LabError) -> JSONResponse:
        return JSONResponse({"detail": _clean(exc.detail)}, status_code=exc.status)

    @app.exception_handler(RequestValidationError)
    async def invalid(request: Request, exc: RequestValidationError) -> JSONResponse:
        message, errors = _validation_message(exc)
        return _error(422, message, errors=errors)

    def _eid(eid: str) -> str:
        if not _ID.fullmatch(eid):
            raise NotFound(f"experiment id {eid!r} is not an id of this server (12 hex digits); GET /api/experiments "
                           "lists them")
        return eid

    # -- reference -------------------------------------------------------------------------
    @app.get("/api/health")
    async def health() -> dict[str, Any]:
        """``kernels``: the background compilation of ``teletune serve --precompile`` (done and
        total units, the last one, finished, error), or null without it."""
        return {"status": "ok", "version": _version(), "viser_url": viser_url, "devices": ["sim", "omni"],
                "store": lab.store.engine.dialect.name, "schema_version": lab.store.version,
                "kernels": kernels() if kernels is not None else None}

    @app.get("/api/dashboard")
    def dashboard_stats(since_s: Annotated[float | None, Query(allow_inf_nan=False, ge=0, le=1e12, description=(
            "only frames sent since this CLOCK_MONOTONIC time [s]"))] = None) -> dict[str, Any]:
        """The 3D dashboard's URL, connected clients (what each shows) and the telemetry-to-scene
        latency of its frames."""
        if dashboard is None:
            raise NotFound("this server runs without the 3D dashboard (started with --no-dashboard)")
        return _clean(dict(dashboard.stats(since_s)))

    @app.get("/", include_in_schema=False)
    def landing() -> HTMLResponse:
        from importlib import resources

        return HTMLResponse((resources.files("web") / "index.html").read_text(encoding="utf-8"))

    @app.get("/api/robots")
    def robots() -> list[dict[str, Any]]:
        from robots import available_robots, get_robot

        rows: list[dict[str, Any]] = []
        for name in available_robots():
            if name == "urdf:PATH":
                rows.append({"name": name, "description": "a URDF file in the server's data directory, through pinocchio"})
            else:
                rows.append(get_robot(name).describe())
        return rows

    @app.get("/api/controllers")
    def controllers(robot: str | None = None) -> list[dict[str, Any]]:
        """Every law: its gains (JSON Schema; sizes resolved for ``robot`` when given), its
        stability conditions and its options."""
        from controllers import LAWS, GainSchema
        from robots import RobotError, available_robots, get_robot

        bot = None
        if robot is not None:
            if robot not in available_robots() or robot.startswith("urdf:"):
                raise LabError(f"robot = {robot!r}: allowed: {', '.join(r for r in available_robots() if r != 'urdf:PATH')}")
            try:
                bot = get_robot(robot)
            except RobotError as exc:
                raise LabError(str(exc)) from None
        out = []
        for name, cls in LAWS.items():
            specs = cls.gain_specs
            props = {}
            for s in specs:
                num = {"type": "number", "minimum": s.lo, "maximum": s.hi}
                size = s.size
                if bot is not None:
                    try:
                        size = GainSchema(name, (s,), bot).sizes[s.name]
                    except (ValueError, KeyError):
                        size = s.size
                props[s.name] = {
                    "description": s.description, "x-unit": s.unit, "x-equation": s.equation, "x-size": size,
                    "x-log-scale": s.log_scale, "default": list(s.default) if isinstance(s.default, list | tuple) else s.default,
                    "anyOf": [num, {"type": "array", "items": num, **({"minItems": size, "maxItems": size}
                                                                       if isinstance(size, int) else {})}],
                }
            out.append({
                "name": name, "summary": cls.summary,
                "gains": {"type": "object", "additionalProperties": False, "properties": props},
                "conditions": [{"equation": eq, "text": text} for eq, text in cls.conditions],
                "options": cls.Options.model_json_schema(),
                "subtasks": list(cls.subtask_count),
            })
        return out

    # -- scenarios ---------------------------------------------------------------------------
    @app.get("/api/scenarios")
    def list_scenarios() -> list[dict[str, Any]]:
        rows = []
        for sid in scenarios.available():
            sc = scenarios.load(sid)
            rows.append(_scenario_row(sc, "built-in"))
        for sid in lab.store.scenario_ids():
            body = lab.store.get_scenario(sid)
            try:
                rows.append(_scenario_row(scenarios.parse(body or {}), "stored"))
            except scenarios.ScenarioError:
                continue
        return rows

    @app.get("/api/scenarios/{sid}", operation_id="get_scenario")
    def get_scenario(sid: str) -> dict[str, Any]:
        return lab.scenario(sid).model_dump(mode="json")

    @app.post("/api/scenarios", status_code=201, responses=_links("sid", ["get_scenario"]))
    def post_scenario(body: dict[str, Any] = Body(...)) -> dict[str, Any]:  # noqa: B008
        sc = lab.add_scenario(body)
        return sc.model_dump(mode="json")

    # -- experiments -------------------------------------------------------------------------
    @app.post("/api/experiments", status_code=201, responses=_links("eid", [
        "get_experiment", "delete_experiment", "start", "pause", "resume", "release", "stop", "reset_fault", "gains",
        "get_walls", "put_walls", "operator", "data", "figure"]))
    def create(req: ExperimentRequest) -> dict[str, Any]:
        return lab.create(req)

    @app.get("/api/experiments")
    def list_experiments(status: list[str] | None = Query(None, description=f"any of {', '.join(STATUSES)}"),  # noqa: B008
                         scenario: Annotated[str | None, Query(max_length=128)] = None,
                         since: IsoDateTime | None = None, until: IsoDateTime | None = None,
                         limit: Limit = 50, offset: Offset = 0) -> dict[str, Any]:
        for s in status or []:
            if s not in STATUSES:
                raise LabError(f"status = {s!r}: allowed: {', '.join(STATUSES)}")
        since = since.replace(tzinfo=dt.UTC) if since is not None and since.tzinfo is None else since
        until = until.replace(tzinfo=dt.UTC) if until is not None and until.tzinfo is None else until
        return lab.page(status, scenario, since, until, limit, offset)

    @app.get("/api/experiments/{eid}", operation_id="get_experiment")
    async def get_experiment(eid: str) -> dict[str, Any]:
        # a running experiment is described from memory, on the event loop; the others need
        # the store, in the thread pool
        from starlette.concurrency import run_in_threadpool

        d = lab.describe_live(_eid(eid))
        return d if d is not None else await run_in_threadpool(lab.describe, eid)

    @app.delete("/api/experiments/{eid}", status_code=204, operation_id="delete_experiment")
    def delete_experiment(eid: str) -> None:
        lab.delete(_eid(eid))

    @app.post("/api/experiments/{eid}/start", operation_id="start")
    def start(eid: str) -> dict[str, Any]:
        return lab.start(_eid(eid))

    @app.post("/api/experiments/{eid}/pause", operation_id="pause")
    def pause(eid: str, client: str = CLIENT) -> dict[str, Any]:
        return lab.pause(_eid(eid), client)

    @app.post("/api/experiments/{eid}/resume", operation_id="resume")
    def resume(eid: str, client: str = CLIENT) -> dict[str, Any]:
        return lab.resume(_eid(eid), client)

    @app.post("/api/experiments/{eid}/lease/release", operation_id="release")
    def release(eid: str, client: str = CLIENT) -> dict[str, Any]:
        return lab.release(_eid(eid), client)

    @app.post("/api/experiments/{eid}/stop", operation_id="stop")
    def stop(eid: str) -> dict[str, Any]:
        return lab.stop(_eid(eid))

    @app.post("/api/experiments/{eid}/reset_fault", operation_id="reset_fault")
    def reset_fault(eid: str, client: str = CLIENT) -> dict[str, Any]:
        return lab.reset_fault(_eid(eid), client)

    @app.post("/api/estop")
    def estop() -> dict[str, Any]:
        return {"stopped": lab.estop()}

    @app.patch("/api/experiments/{eid}/gains", operation_id="gains")
    def gains(request: Request, eid: str, body: dict[str, Any] = Body(...),  # noqa: B008
              client: str = CLIENT) -> dict[str, Any]:
        """Change gains live: validated against the law's gain schema, applied by the worker
        (bumpless, through its torque rate limit). 200 with the gains in force, the tick from
        which they apply and ``received_s`` (CLOCK_MONOTONIC, the clock of the recording's
        ``wall`` column) for latency measurements."""
        if not body:
            raise LabError("the body names no gain; give e.g. {\"ks\": 3.5}")
        return {**lab.set_gains(_eid(eid), body, client), "received_s": request.state.received}

    @app.get("/api/experiments/{eid}/walls", operation_id="get_walls")
    def get_walls(eid: str) -> dict[str, Any]:
        return lab.walls(_eid(eid))

    @app.put("/api/experiments/{eid}/walls", operation_id="put_walls")
    def put_walls(eid: str, body: dict[str, Any] = Body(...), client: str = CLIENT) -> dict[str, Any]:  # noqa: B008
        walls = body.get("walls")
        if not isinstance(walls, dict) or set(body) != {"walls"}:
            raise LabError('the body must be {"walls": {NAME: WALL, ...}}')
        return lab.put_walls(_eid(eid), walls, client)

    @app.post("/api/experiments/{eid}/operator", operation_id="operator")
    def operator(eid: str, req: OperatorRequest, client: str = CLIENT) -> dict[str, Any]:
        return lab.operator(_eid(eid), req.target, client)

    @app.get("/api/experiments/{eid}/data", operation_id="data")
    def data(eid: str, format: str = "mcap", signals: Annotated[str | None, Query(max_length=4096)] = None,
             t0: FiniteSeconds | None = None, t1: FiniteSeconds | None = None) -> StreamingResponse:
        if format not in recording.FORMATS:
            raise LabError(f"format = {format!r}: allowed: {', '.join(recording.FORMATS)}")
        sig = [s for s in (signals or "").split(",") if s] or None
        stream = lab.data(_eid(eid), format, sig, t0, t1)
        ext = {"parquet": "parquet", "mat": "mat", "csv": "csv", "json": "json", "mcap": "mcap"}[format]
        return StreamingResponse(stream, media_type=recording.MEDIA_TYPES[format],
                                 headers={"Content-Disposition": f'attachment; filename="{eid}.{ext}"'})

    origins = {o.rstrip("/").lower() for o in cors_origins}

    # -- batches ---------------------------------------------------------------------------

    def _batch(fn: Any, *args: Any) -> Any:
        from .batches import NotRunning

        try:
            return fn(*args)
        except _store.NotFound as exc:
            raise NotFound(str(exc)) from None
        except NotRunning as exc:
            raise Conflict(str(exc)) from None

    @app.post("/api/batches", status_code=201, responses=_links("bid", ["get_batch", "cancel_batch", "batch_figure",
                                                                            "batch_results"]))
    def create_batch(spec: BatchSpec) -> dict[str, Any]:
        """Validate every run of the batch (a bad one is refused, naming the run, the path and
        the value; nothing is stored), store it and start it on the local process pool."""
        try:
            return lab.batches.submit(spec)
        except ScenarioError as exc:
            raise BadRequest(str(exc)) from None

    @app.get("/api/batches")
    def list_batches(limit: Limit = 50, offset: Offset = 0) -> dict[str, Any]:
        rows, total = lab.store.batches(limit, offset)
        return {"items": [lab.batches.describe(r.id, results=False) for r in rows], "total": total,
                "limit": limit, "offset": offset}

    @app.get("/api/batches/{bid}", operation_id="get_batch")
    def get_batch(bid: str) -> dict[str, Any]:
        """Status, done/total, failed, ETA and the results so far."""
        return _batch(lab.batches.describe, bid)

    @app.post("/api/batches/{bid}/cancel", operation_id="cancel_batch")
    def cancel_batch(bid: str) -> dict[str, Any]:
        return _batch(lab.batches.cancel, bid)

    @app.get("/api/batches/{bid}/figures/{metric}.png", response_class=Response, operation_id="batch_figure")
    def batch_figure(bid: str, metric: str) -> Response:
        """A summary figure of one metric over the runs so far: against the swept parameter, a
        heat map for a 2-D grid, a histogram for random samples (redrawn until the batch ends)."""
        from .batches import figures

        row = _batch(lab.store.batch, bid)
        rows = [r.row() for r in lab.store.runs(bid)]
        folder = lab.data_dir / "batches" / bid / "figures"
        png = folder / f"{metric}.png"
        if row.status == "running" or not png.exists():
            drawn = figures(BatchSpec.model_validate(row.spec), rows, folder)
            if png not in drawn:
                raise NotFound(f"batch {bid} has no figure of {metric!r}; it has: "
                               f"{', '.join(p.stem for p in drawn) or 'none yet'}")
        return Response(png.read_bytes(), media_type="image/png")

    @app.get("/api/batches/{bid}/results", response_class=Response, operation_id="batch_results")
    def batch_results(bid: str, format: str = Query("json", description="csv, parquet or json")) -> Response:
        """One row per run finished so far: its parameters, status, reason and metrics."""
        if format not in ("csv", "parquet", "json"):
            raise BadRequest(f"format = {format!r}: allowed: csv, parquet, json")
        rows = _batch(lambda: [r.row() for r in lab.store.runs(lab.store.batch(bid).id)])
        if format == "json":
            return JSONResponse(rows)
        import tempfile
        from pathlib import Path

        from .batches import write_results

        with tempfile.TemporaryDirectory() as tmp:
            paths = write_results(rows, Path(tmp))
            body = (paths[1] if format == "csv" else paths[2]).read_bytes()
        media = "text/csv" if format == "csv" else "application/vnd.apache.parquet"
        return Response(body, media_type=media,
                        headers={"Content-Disposition": f'attachment; filename="{bid}.{format}"'})

    @app.get("/api/experiments/{eid}/figure.png", response_class=Response, operation_id="figure")
    def figure(eid: str) -> Response:
        """A summary figure of a finished experiment (task or coordination error, torques,
        missed ticks), drawn from its recording once and kept beside it."""
        d = lab.describe(_eid(eid))
        if d["status"] in ("created", "running", "paused"):
            raise Conflict(f"experiment {eid} is {d['status']}; its figure is drawn once it has ended")
        folder = lab.folder(eid)
        png = folder / "summary.png"
        if not png.exists():
            from .store.figure import summary_png

            rec = folder / "recording.mcap"
            if not rec.exists() or recording.file_size(rec) == 0:
                raise NotFound(f"experiment {eid} has no recording")
            try:
                summary_png(rec, png.with_suffix(".tmp.png"), f"{d['scenario_id']} ({eid}, {d['status']})")
            except ValueError as exc:
                raise NotFound(str(exc)) from None
            png.with_suffix(".tmp.png").replace(png)
        return Response(png.read_bytes(), media_type="image/png")

    @app.websocket("/api/experiments/{eid}/stream")
    async def stream(ws: WebSocket, eid: str, rate: float = 30.0,
                     token_q: Annotated[str | None, Query(alias="token", max_length=512)] = None) -> None:
        """Live telemetry for scripts: the newest sample at ``rate`` Hz (at most 100), as JSON
        ``{"status": ..., "sample": {name: value}}``; a slow client misses samples instead of
        holding anything up. Ends with the experiment's final status. A browser's ``Origin``
        must be this server's own or one given with ``--cors``."""
        import asyncio
        import math

        async def reject(reason: str) -> None:
            # accepted, then closed with 1008 and the reason: a rejected handshake would say only 403
            await ws.accept()
            await ws.close(code=1008, reason=reason[:120])

        origin = (ws.headers.get("origin") or "").rstrip("/").lower()
        if origin:
            host = origin.split("://", 1)[-1]
            name = host.rsplit(":", 1)[0] if not host.startswith("[") else host.split("]")[0] + "]"
            if origin not in origins and name not in allowed_hosts:
                return await reject(f"origin {origin!r} is not allowed")
        hosts = ws.headers.getlist("host")
        if len(hosts) != 1 or hosts[0].lower().rsplit(":", 1)[0] not in allowed_hosts:
            return await reject("Host is not a name this server is bound to (exactly one Host header)")
        if token is not None:
            got = ws.headers.get("authorization", "")
            if not (hmac.compare_digest(got.encode(), f"Bearer {token}".encode())
                    or (token_q is not None and hmac.compare_digest(token_q.encode(), token.encode()))):
                return await reject("this server needs a bearer token")
        if not _ID.fullmatch(eid):
            return await reject(f"experiment id {eid!r} is not an id of this server")
        if not (math.isfinite(rate) and 0 < rate <= MAX_STREAM_HZ):
            return await reject(f"rate = {rate!r}: allowed: 0 < rate <= {MAX_STREAM_HZ:g} Hz")
        try:
            lab.latest(eid)
        except LabError as exc:
            return await reject(str(exc)[:120])
        await ws.accept()
        period = 1.0 / rate
        try:
            while True:
                status, sample = await asyncio.to_thread(lab.latest, eid)
                if status not in ("created", "running", "paused"):
                    await ws.send_json({"status": status, "sample": None})
                    await ws.close()
                    return
                await ws.send_json({"status": status, "sample": sample})
                await asyncio.sleep(period)
        except WebSocketDisconnect:
            return

    return app


def _scenario_row(sc: Any, source: str) -> dict[str, Any]:
    robot = sc.robot if sc.kind == "arm" else f"{sc.master}->{sc.slave}"
    law = sc.law.type if hasattr(sc.law, "type") else str(sc.law)
    return {"id": sc.id, "title": sc.title, "thesis": sc.thesis, "kind": sc.kind, "robot": robot, "law": law,
            "duration": sc.duration, "source": source}


__all__ = ["MAX_BODY", "create_app"]
