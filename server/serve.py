"""``teletune serve``: the REST API under uvicorn, the store and the worker machinery, on the
built-in simulator by default.

Binds to 127.0.0.1 unless told otherwise. Off loopback a token is required: ``--token``, else
``$TELETUNE_TOKEN``, else one generated and printed; every route but ``/api/health`` then
needs ``Authorization: Bearer TOKEN``. On Ctrl-C or SIGTERM uvicorn stops taking requests and
:meth:`server.lab.Lab.close` stops the running experiments and closes their recordings.
"""

from __future__ import annotations

import ipaddress
import os
import secrets
import sys
from pathlib import Path
from typing import Any


def default_data_dir() -> Path:
    import platformdirs

    return Path(platformdirs.user_data_dir("teletune", appauthor=False))


def is_loopback(host: str) -> bool:
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


def host_names(host: str) -> list[str]:
    """The names a client may use in its Host header for a server bound to ``host``."""
    import socket

    names = {host, "127.0.0.1", "localhost", "[::1]"} if is_loopback(host) else {host}
    if host in ("0.0.0.0", "::"):
        names |= {"127.0.0.1", "localhost", socket.gethostname(), socket.getfqdn()}
        try:
            names |= {str(a[4][0]) for a in socket.getaddrinfo(socket.gethostname(), None)}
        except OSError:
            pass
    return sorted(n.lower() for n in names)


def resolve_token(host: str, token: str | None) -> tuple[str | None, bool]:
    """(the token, whether it was generated here)."""
    token = token or os.environ.get("TELETUNE_TOKEN") or None
    if token is None and not is_loopback(host):
        return secrets.token_urlsafe(24), True
    return token, False


def serve(host: str = "127.0.0.1", port: int = 8000, data_dir: str | Path | None = None, db: str | None = None,
          token: str | None = None, warm: bool = True, cors: list[str] | None = None,
          ready: Any = None, viser_port: int | None = 8080, law_wrapper: str | None = None) -> int:
    """Run until Ctrl-C or SIGTERM. ``viser_port`` None: no 3D dashboard. The dashboard (viser)
    has no authentication of its own, so it is always bound to loopback (127.0.0.1), whatever
    ``host`` is; reach it remotely through an SSH tunnel."""
    import uvicorn

    from .api import create_app
    from .lab import Lab

    # the API's threads wait for the interpreter behind the recorder's and the monitor's: a
    # shorter switch interval than the default 5 ms keeps a status GET's latency to about 1 ms
    sys.setswitchinterval(5e-4)
    folder = Path(data_dir) if data_dir else default_data_dir()
    token, generated = resolve_token(host, token)
    from .spec import WorkerConfig

    lab = Lab(folder, db, warm=warm, config=WorkerConfig(law_wrapper=law_wrapper) if law_wrapper else None)
    if lab.recovered:
        print(f"teletune serve: marked {len(lab.recovered)} experiment(s) left running by a stopped server as failed: "
              f"{', '.join(lab.recovered)}", file=sys.stderr)
    dash = None
    shown = f"[{host}]" if ":" in host else host
    if viser_port is not None:
        from .dashboard import Dashboard

        api_host = "127.0.0.1" if host in ("0.0.0.0", "::") else shown
        try:
            dash = Dashboard(lab, "127.0.0.1", viser_port, api_url=f"http://{api_host}:{port}")
        except OSError as exc:
            lab.close()
            raise ValueError(f"--viser-port {viser_port}: cannot listen there ({exc.strerror or exc}); choose another "
                             "port") from None
    app = create_app(lab, hosts=host_names(host), token=token, cors_origins=cors or (), dashboard=dash)
    config = uvicorn.Config(app, host=host, port=port, log_level="warning", lifespan="off")
    server = uvicorn.Server(config)
    print(f"teletune serve: dashboard on http://{shown}:{port}/ (3D view: "
          f"{dash.url if dash is not None else 'off'})", flush=True)
    print(f"teletune serve: API on http://{shown}:{port}/api (docs: http://{shown}:{port}/docs); "
          f"data in {folder}; store {lab.store.engine.dialect.name}", flush=True)
    if generated:
        print(f"teletune serve: bound off loopback; clients need 'Authorization: Bearer {token}'", flush=True)
    import faulthandler
    import signal

    # `kill -USR1 PID` prints every thread's stack to stderr (support: a stuck thread names itself)
    faulthandler.register(signal.SIGUSR1, all_threads=True)
    # uvicorn catches SIGINT/SIGTERM for its graceful shutdown and raises the signal again once
    # it has stopped, with the handler it found: with these, that second delivery does nothing
    # and the experiments are stopped below (with the default handler the process would die
    # there, before its recordings are closed)
    stopped: list[int] = []
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda signum, frame: stopped.append(signum))
    try:
        server.run()
    finally:
        if dash is not None:
            dash.close()
        lab.close()
        print("teletune serve: stopped; running experiments were stopped and their recordings closed", flush=True)
    return 0


__all__ = ["default_data_dir", "host_names", "is_loopback", "resolve_token", "serve"]
