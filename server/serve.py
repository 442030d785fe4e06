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


class BackgroundPrecompile:
    """``teletune precompile`` in a child process at nice 10, its progress in a JSON file of the
    data directory (``state`` reads it for /api/health). The child gets SIGKILL when the server
    dies (PR_SET_PDEATHSIG: it is started from the main thread, which lives as long as the
    server), and its compiling pool is tied to it by server.realtime.lifeline."""

    def __init__(self, folder: Path):
        import signal
        import subprocess

        folder.mkdir(parents=True, exist_ok=True)
        self.path = folder / "precompile.json"
        self.path.unlink(missing_ok=True)
        self.log = folder / "precompile.log"

        def child() -> None:  # in the child, before exec
            import ctypes

            ctypes.CDLL(None, use_errno=True).prctl(1, int(signal.SIGKILL), 0, 0, 0)  # PR_SET_PDEATHSIG
            os.nice(10)

        with open(self.log, "w") as log:
            self.proc = subprocess.Popen([sys.executable, "-m", "teletune.cli", "precompile", "--json",
                                          "--progress-file", str(self.path)], stdout=log, stderr=log,
                                         stdin=subprocess.DEVNULL, preexec_fn=child)

    def state(self) -> dict[str, Any]:
        """{"running", "done", "total", "last", "finished", "error", "elapsed_s"}."""
        import json

        try:
            st = json.loads(self.path.read_text())
        except (OSError, ValueError):
            st = {"done": 0, "total": None, "last": None, "finished": False, "error": None}
        running = self.proc.poll() is None
        if not running and not st.get("finished"):
            st.update(finished=True, error=f"teletune precompile ended with code {self.proc.returncode} (see {self.log})")
        return {"running": running, **st}

    def close(self) -> None:
        if self.proc.poll() is None:
            self.proc.kill()
        self.proc.wait()


def serve(host: str = "127.0.0.1", port: int = 8000, data_dir: str | Path | None = None, db: str | None = None,
          token: str | None = None, warm: bool = True, cors: list[str] | None = None,
          ready: Any = None, viser_port: int | None = 8080, law_wrapper: str | None = None,
          dashboard_fps: float = 60.0, precompile: bool = False) -> int:
    """Run until Ctrl-C or SIGTERM. ``viser_port`` None: no 3D dashboard. The dashboard (viser)
    has no authentication of its own, so it is always bound to loopback (127.0.0.1), whatever
    ``host`` is; reach it remotely through an SSH tunnel. ``precompile``: compile every
    built-in scenario's kernels in the background (:class:`BackgroundPrecompile`)."""
    import uvicorn

    from .api import create_app
    from .lab import Lab

    # the API's threads wait for the interpreter behind the recorder's and the monitor's: a
    # shorter switch interval than the default 5 ms keeps a status GET's latency to about 1 ms
    sys.setswitchinterval(5e-4)
    folder = Path(data_dir) if data_dir else default_data_dir()
    token, generated = resolve_token(host, token)
    from .realtime.spec import WorkerConfig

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
            dash = Dashboard(lab, "127.0.0.1", viser_port, api_url=f"http://{api_host}:{port}", fps=dashboard_fps)
        except OSError as exc:
            lab.close()
            raise ValueError(f"--viser-port {viser_port}: cannot listen there ({exc.strerror or exc}); choose another "
                             "port") from None
    background = BackgroundPrecompile(folder) if precompile else None
    app = create_app(lab, hosts=host_names(host), token=token, cors_origins=cors or (), dashboard=dash,
                     kernels=background.state if background is not None else None)
    import logging

    if not logging.getLogger().handlers:  # the server's own warnings and errors (a bug's traceback) on stderr
        logging.basicConfig(level=logging.WARNING, format="%(asctime)s %(name)s %(levelname)s: %(message)s")
    config = uvicorn.Config(app, host=host, port=port, log_level="warning", lifespan="off")
    server = uvicorn.Server(config)
    print(f"teletune serve: dashboard on http://{shown}:{port}/ (3D view: "
          f"{dash.url if dash is not None else 'off'})", flush=True)
    print(f"teletune serve: API on http://{shown}:{port}/api (docs: http://{shown}:{port}/docs); "
          f"data in {folder}; store {lab.store.engine.dialect.name}", flush=True)
    if generated:
        print(f"teletune serve: bound off loopback; clients need 'Authorization: Bearer {token}'", flush=True)
    if background is not None:
        print("teletune serve: compiling the built-in scenarios' kernels in the background (progress: "
              f"/api/health's 'kernels'; log {background.log}); a study started meanwhile compiles what it "
              "needs itself", flush=True)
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
        if background is not None:
            background.close()
        if dash is not None:
            dash.close()
        lab.close()
        print("teletune serve: stopped; running experiments were stopped and their recordings closed", flush=True)
    return 0


__all__ = ["default_data_dir", "host_names", "is_loopback", "resolve_token", "serve"]
