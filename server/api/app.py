"""The REST API's app (FastAPI): the guard every request passes, the error answers, and the
routers by resource (:mod:`.reference`, :mod:`.scenarios`, :mod:`.experiments`,
:mod:`.batches`, :mod:`.stream`). Every route has a response model (:mod:`.models`).

Security: :func:`create_app` takes the names the server is bound to and checks every request's
``Host`` header against them (DNS rebinding); bodies over 1 MB get 413; with a ``token``, every
route except ``/api/health`` needs ``Authorization: Bearer TOKEN``; CORS only for the origins
given. Errors are JSON ``{"detail": {"message": ..., ...}}``; a 422 names the field, the value
given and what is allowed, and a rejected request changes nothing.
"""

from __future__ import annotations

import hmac
import logging
from collections.abc import Sequence
from typing import Any

from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse
from starlette.exceptions import HTTPException as StarletteHTTPException

from ..lab import Lab, LabError
from . import batches, experiments, reference, scenarios, stream
from .common import clean, error, version

MAX_BODY = 1 << 20
log = logging.getLogger("teletune.api")


def bug_answer(exc: BaseException) -> JSONResponse:
    """The answer to a request that met a bug: anything but bad input (server/realtime/inputs.py)
    is a 500 in the one error body, never a 4xx that blames the request."""
    return error(500, f"a fault of the server ({type(exc).__name__}), logged with its traceback; not a fault of the "
                 "request")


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
        errors.append({"loc": loc, "type": e.get("type"), "msg": e.get("msg"), "input": clean(value)})
    return "; ".join(lines), errors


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
            return await error(400, f"the request has {len(hosts)} Host headers; exactly one is allowed")(
                scope, receive, send)
        host = headers.get("host", "").lower()
        name = host.rsplit(":", 1)[0] if not host.startswith("[") else host.split("]")[0] + "]"
        if name not in self.allowed_hosts:
            return await error(421, f"Host {host!r} is not a name this server is bound to; allowed: "
                                f"{sorted(self.allowed_hosts)}")(scope, receive, send)
        size = headers.get("content-length")
        if size is not None and (not size.isdigit() or int(size) > MAX_BODY):
            return await error(413, f"the body is {size} bytes; the limit is {MAX_BODY} bytes")(scope, receive, send)
        path = scope.get("path", "")
        if self.token is not None and path != "/api/health" and path.startswith("/api"):
            got = headers.get("authorization", "")
            if not hmac.compare_digest(got.encode(), f"Bearer {self.token}".encode()):
                return await error(401, "this server needs 'Authorization: Bearer TOKEN' (printed when it started)")(
                    scope, receive, send)
        if size is None and scope.get("method") in ("POST", "PUT", "PATCH"):  # chunked: read it here, bounded
            body, more = b"", True
            while more:
                message = await receive()
                body += message.get("body", b"")
                more = message.get("more_body", False)
                if len(body) > MAX_BODY:
                    return await error(413, f"the body is over {MAX_BODY} bytes, the limit")(scope, receive, send)
            sent = False

            async def replay() -> Any:
                nonlocal sent
                if not sent:
                    sent = True
                    return {"type": "http.request", "body": body, "more_body": False}
                return await receive()

            return await self._answer(scope, replay, send)
        return await self._answer(scope, receive, send)

    async def _answer(self, scope: Any, receive: Any, send: Any) -> None:
        """The app's answer; an exception that reaches here is a bug: its traceback is logged
        and the answer is a 500 in the one error body, on a connection that stays usable (were
        it left to the server, it would close the connection after its own 500)."""
        started = False

        async def sending(message: Any) -> None:
            nonlocal started
            started = started or message["type"] == "http.response.start"
            await send(message)

        try:
            await self.app(scope, receive, sending)
        except Exception as exc:
            log.error("%s %s failed (a fault of the server)", scope.get("method"), scope.get("path"), exc_info=exc)
            if started:  # too late for an answer of its own
                raise
            await bug_answer(exc)(scope, receive, send)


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
    app = FastAPI(title="teletune", version=version(), telemetry=off,  # type: ignore[arg-type]
                  description="Teleoperation and live controller tuning of robot arms (thesis laws of Ch3-Ch8).")
    allowed_hosts = {h.lower() for h in hosts}
    # what the routers read (request.app.state)
    app.state.lab, app.state.dashboard, app.state.kernels, app.state.viser_url = lab, dashboard, kernels, viser_url
    app.state.allowed_hosts, app.state.token = allowed_hosts, token
    app.state.origins = {o.rstrip("/").lower() for o in cors_origins}

    app.add_middleware(_Guard, allowed_hosts=allowed_hosts, token=token)
    if cors_origins:
        from fastapi.middleware.cors import CORSMiddleware

        app.add_middleware(CORSMiddleware, allow_origins=list(cors_origins), allow_methods=["*"],
                           allow_headers=["*"])

    @app.exception_handler(LabError)
    async def lab_error(request: Request, exc: LabError) -> JSONResponse:
        return JSONResponse({"detail": clean(exc.detail)}, status_code=exc.status)

    @app.exception_handler(StarletteHTTPException)
    async def http_error(request: Request, exc: StarletteHTTPException) -> JSONResponse:
        # FastAPI's and Starlette's own errors (an unparsable body, an unknown path, a method
        # not allowed) in the one error body, {"detail": {"message": ...}}
        detail = exc.detail if isinstance(exc.detail, dict) else {"message": str(exc.detail)}
        return JSONResponse({"detail": clean(detail)}, status_code=exc.status_code, headers=exc.headers)

    @app.exception_handler(RequestValidationError)
    async def invalid(request: Request, exc: RequestValidationError) -> JSONResponse:
        message, errors = _validation_message(exc)
        return error(422, message, errors=errors)

    for module in (reference, scenarios, experiments, batches, stream):
        app.include_router(module.router)
    return app


__all__ = ["MAX_BODY", "create_app"]
