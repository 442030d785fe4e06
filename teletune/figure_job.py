"""Where a run's figures are drawn: now, in a background process, or not at all.

Drawing the PNGs of a run takes matplotlib's import and some 0.2 s per figure, more than the
run of a short study. ``teletune run`` therefore writes its data (CSV, MAT, summary.json) and
returns, and a forked child draws the figures (``--figures background``, the default without
``--json``). The child writes each PNG under a temporary name and renames it, so a figure file
is whole or absent, and writes ``figures.json`` last: ``{"files": [...], "error": null}``, or the
error (and ``figures.log`` the traceback) when drawing failed. A script that reads the PNGs runs
with ``--json`` or ``--figures wait`` (drawn before the command returns, as before).
"""

from __future__ import annotations

import json
import os
import sys
import traceback
from collections.abc import Callable
from pathlib import Path
from typing import Any

MODES = ("wait", "background", "none")
DONE_FILE = "figures.json"  # written by the drawing process when it has finished, last
LOG_FILE = "figures.log"


def default_mode(json_output: bool) -> str:
    """wait with ``--json`` (a script reads the files it is told about), background otherwise."""
    return "wait" if json_output else "background"


def _write_done(out: Path, files: list[Path], error: str | None) -> None:
    tmp = out / (DONE_FILE + ".part")
    tmp.write_text(json.dumps({"files": [str(f) for f in files], "error": error}, indent=2))
    os.replace(tmp, out / DONE_FILE)


def draw(mode: str, out: Path, figures: Callable[[], list[Path]]) -> dict[str, Any]:
    """Draw a run's figures as ``mode`` says; returns what the summary says of them.

    wait: ``{"files": [...]}`` once drawn (an error propagates, as any error of the run);
    none: ``{}``; background: ``{"figures": {"state": "drawing", "pid": PID, "done": PATH}}``,
    at once, with a forked child drawing (where ``os.fork`` is missing: drawn now, as wait).
    """
    if mode not in MODES:
        raise ValueError(f"figures = {mode!r} is not allowed; allowed: {', '.join(MODES)}")
    (out / DONE_FILE).unlink(missing_ok=True)  # a marker from an earlier run in this folder is stale
    if mode == "none":
        return {}
    if mode == "wait" or not hasattr(os, "fork"):
        files = figures()
        _write_done(out, files, None)
        return {"files": files}
    sys.stdout.flush()
    sys.stderr.flush()
    r, w = os.pipe()
    pid = os.fork()
    if pid == 0:  # a first child forks the drawing one and exits: no zombie is left to the caller
        try:
            os.close(r)
            os.setsid()
            grandchild = os.fork()
            if grandchild == 0:
                os.close(w)
                _draw_detached(out, figures)  # never returns
            os.write(w, str(grandchild).encode())
        finally:
            os._exit(0)
    os.close(w)
    with os.fdopen(r) as fh:
        drawer = int(fh.read() or 0)
    os.waitpid(pid, 0)
    return {"figures": {"state": "drawing", "pid": drawer, "done": str(out / DONE_FILE)}}


def _draw_detached(out: Path, figures: Callable[[], list[Path]]) -> None:
    """The drawing process: stdin and stdout on /dev/null, stderr into figures.log (so a caller
    reading the command's pipes gets their end when the command exits), figures.json last."""
    code = 1
    try:
        fd = os.open(os.devnull, os.O_RDWR)
        log = os.open(out / LOG_FILE, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o644)
        os.dup2(fd, 0)
        os.dup2(fd, 1)
        os.dup2(log, 2)
        sys.stdout = open(os.devnull, "w")
        sys.stderr = os.fdopen(2, "w", buffering=1)  # a replaced sys.stderr (a test's capture) too
        try:
            files = figures()
            _write_done(out, files, None)
            code = 0
        except BaseException as exc:
            traceback.print_exc()
            _write_done(out, [], f"{type(exc).__name__}: {exc} (traceback in {out / LOG_FILE})")
    finally:
        os._exit(code)  # no atexit handlers, no second flush of the parent's buffers
