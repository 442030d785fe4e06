"""The live telemetry websocket for scripts."""

from __future__ import annotations

import asyncio
import hmac
import math
from typing import Annotated

from fastapi import APIRouter, Query, WebSocket, WebSocketDisconnect

from ..lab import LabError
from .common import EID

router = APIRouter()
#: the most samples per second a telemetry stream sends
MAX_STREAM_HZ = 100.0


@router.websocket("/api/experiments/{eid}/stream")
async def stream(ws: WebSocket, eid: str, rate: float = 30.0,
                 token_q: Annotated[str | None, Query(alias="token", max_length=512)] = None) -> None:
    """Live telemetry for scripts: the newest sample at ``rate`` Hz (at most 100), as JSON
    ``{"status": ..., "sample": {name: value}}``; a slow client misses samples instead of
    holding anything up. Ends with the experiment's final status. A browser's ``Origin``
    must be this server's own or one given with ``--cors``."""
    st = ws.app.state
    lab, allowed_hosts, token = st.lab, st.allowed_hosts, st.token

    async def reject(reason: str) -> None:
        # accepted, then closed with 1008 and the reason: a rejected handshake would say only 403
        await ws.accept()
        await ws.close(code=1008, reason=reason[:120])

    origin = (ws.headers.get("origin") or "").rstrip("/").lower()
    if origin:
        host = origin.split("://", 1)[-1]
        name = host.rsplit(":", 1)[0] if not host.startswith("[") else host.split("]")[0] + "]"
        if origin not in st.origins and name not in allowed_hosts:
            return await reject(f"origin {origin!r} is not allowed")
    hosts = ws.headers.getlist("host")
    if len(hosts) != 1 or hosts[0].lower().rsplit(":", 1)[0] not in allowed_hosts:
        return await reject("Host is not a name this server is bound to (exactly one Host header)")
    if token is not None:
        got = ws.headers.get("authorization", "")
        if not (hmac.compare_digest(got.encode(), f"Bearer {token}".encode())
                or (token_q is not None and hmac.compare_digest(token_q.encode(), token.encode()))):
            return await reject("this server needs a bearer token")
    if not EID.fullmatch(eid):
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
