"""Run inside a private network namespace (tests/test_routes.py): start ``teletune serve`` on a
non-loopback address of that namespace and check the off-loopback security rules. Prints what
it found, one rule per key, as one JSON line at the end; exits 1 on the first surprise."""

from __future__ import annotations

import json
import subprocess
import sys
import time
from pathlib import Path

import httpx

HOST = "10.254.0.1"


def main(tmp: str) -> int:
    import socket

    with socket.socket() as sk:
        sk.bind((HOST, 0))
        port = sk.getsockname()[1]
    url = f"http://{HOST}:{port}"
    log = open(Path(tmp) / "serve-offloopback.log", "w")
    proc = subprocess.Popen([sys.executable, "-m", "teletune.cli", "serve", "--host", HOST, "--port", str(port),
                             "--data-dir", str(Path(tmp) / "data"), "--no-dashboard", "--no-warm",
                             "--cors", "http://allowed.example"], stdout=subprocess.PIPE, stderr=log, text=True)
    out: dict = {}
    try:
        token = None
        deadline = time.monotonic() + 120
        while token is None:
            line = proc.stdout.readline()
            if not line:
                raise SystemExit(f"the server ended: {open(Path(tmp) / 'serve-offloopback.log').read()[-2000:]}")
            if "clients need 'Authorization: Bearer " in line:
                token = line.split("Bearer ", 1)[1].rstrip().rstrip("'")
            if time.monotonic() > deadline:
                raise SystemExit("no token printed within 120 s")
        out["token printed"] = len(token) >= 24
        while True:
            try:
                h = httpx.get(url + "/api/health", timeout=2)
                break
            except httpx.HTTPError:
                time.sleep(0.2)
        out["health without token"] = h.status_code
        auth = {"Authorization": f"Bearer {token}"}
        spec = httpx.get(url + "/openapi.json", headers=auth).json()
        refused, let_in = [], []
        for path, ops in spec["paths"].items():
            concrete = path.replace("{eid}", "0123456789ab").replace("{bid}", "b1").replace("{sid}", "ch3-emk") \
                           .replace("{metric}", "e_final")
            for method in ops:
                if path == "/api/health":
                    continue
                r = httpx.request(method.upper(), url + concrete, json={})
                refused.append(r.status_code == 401)
                r = httpx.request(method.upper(), url + concrete, json={}, headers=auth)
                let_in.append(r.status_code != 401)
        out["routes without token"] = "all 401" if all(refused) and len(refused) > 20 else f"{refused}"
        out["routes with token"] = "none 401" if all(let_in) else f"{let_in}"
        eid = httpx.post(url + "/api/experiments", headers=auth,
                         json={"scenario": "ch3-emk", "mode": "realtime", "duration_s": 600}).json()["id"]
        assert httpx.post(url + f"/api/experiments/{eid}/start", headers=auth, timeout=120).status_code == 200
        from websockets.exceptions import ConnectionClosed, InvalidStatus
        from websockets.sync.client import connect

        ws_url = f"ws://{HOST}:{port}/api/experiments/{eid}/stream?rate=20"

        def sample(**kw):
            with connect(ws_url + kw.pop("query", ""), open_timeout=30, **kw) as ws:
                return "sample" in json.loads(ws.recv(timeout=30))

        out["websocket header token"] = sample(additional_headers=auth)
        out["websocket query token"] = sample(query=f"&token={token}")
        for key, kw in (("websocket no token", {}), ("websocket bad host", {"additional_headers": {**auth, "Host": "evil.example"}})):
            try:
                sample(**kw)
                out[key] = "accepted"
            except ConnectionClosed as exc:  # refused after the handshake: closed with a policy violation
                out[key] = "refused" if exc.rcvd is not None and exc.rcvd.code == 1008 else f"closed {exc}"
            except (InvalidStatus, ConnectionError, OSError) as exc:
                out[key] = "refused" if not isinstance(exc, TimeoutError) else "timeout"
        pre = {"Origin": "http://allowed.example", "Access-Control-Request-Method": "POST"}
        r = httpx.options(url + "/api/experiments", headers=pre)
        out["cors allowed origin"] = r.headers.get("access-control-allow-origin") == "http://allowed.example"
        r = httpx.options(url + "/api/experiments", headers={**pre, "Origin": "http://other.example"})
        out["cors other origin"] = "access-control-allow-origin" in r.headers

        def chunks():
            for _ in range(32):
                yield b"x" * 65536

        r = httpx.post(url + "/api/scenarios", content=chunks(), headers={**auth, "Content-Type": "application/json"})
        out["chunked 2 MB body"] = r.status_code
        httpx.post(url + "/api/estop", headers=auth)
    finally:
        proc.terminate()
        proc.wait(60)
    print(json.dumps(out))
    return 0


if __name__ == "__main__":
    sys.path.insert(0, str(Path(__file__).resolve().parent.parent))
    raise SystemExit(main(sys.argv[1]))
