"""The processes a test run leaves behind.

The suite marks itself: ``conftest`` puts ``TELETUNE_SUITE_ID`` into its own environment at
start-up, and every process a test starts inherits it (servers, workers, pools, Chromium,
PostgreSQL), whoever its parent is by the end: an orphan adopted by PID 1 still carries it.
At the end of the session ``conftest`` waits a moment for the last ones to exit, then lists
those still running (walking /proc, never trusting ``kill -0``, which a zombie answers) and
fails the run if there are any.
"""

from __future__ import annotations

import os
import time
from pathlib import Path

MARKER = "TELETUNE_SUITE_ID"


def _environ(pid: int) -> bytes:
    try:
        return Path(f"/proc/{pid}/environ").read_bytes()
    except OSError:  # gone, or not ours to read
        return b""


def _state_and_cmdline(pid: int) -> tuple[str, str]:
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
        state = stat[stat.rindex(")") + 2]
        cmd = Path(f"/proc/{pid}/cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace").strip()
    except (OSError, ValueError):
        return "?", ""
    return state, cmd


def left_running(suite_id: str, exclude: set[int] | None = None) -> list[tuple[int, str]]:
    """(pid, command line) of every live process (zombies are not: they hold no resources but
    their entry, and their parent reaps them) whose environment carries ``MARKER=suite_id``,
    but those in ``exclude`` (this process and its ancestors)."""
    needle = f"{MARKER}={suite_id}".encode()
    exclude = exclude or set()
    out = []
    for entry in os.listdir("/proc"):
        if not entry.isdigit() or int(entry) in exclude:
            continue
        pid = int(entry)
        if needle not in _environ(pid).split(b"\0"):
            continue
        state, cmd = _state_and_cmdline(pid)
        if state in ("Z", "X", "?"):
            continue
        out.append((pid, cmd))
    return out


def ancestors(pid: int | None = None) -> set[int]:
    """``pid`` (default: this process) and its ancestors."""
    pid = os.getpid() if pid is None else pid
    out = set()
    while pid > 1:
        out.add(pid)
        try:
            stat = Path(f"/proc/{pid}/stat").read_text()
            pid = int(stat[stat.rindex(")") + 2 :].split()[1])
        except (OSError, ValueError, IndexError):
            break
    return out


def _own_helpers() -> set[int]:
    """This process's multiprocessing resource tracker: it lives as long as this process and
    ends with it (it is not something a test left behind)."""
    from multiprocessing import resource_tracker

    pid = getattr(resource_tracker._resource_tracker, "_pid", None)
    return set() if pid is None else {pid}


def _parent(pid: int) -> int | None:
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
        return int(stat[stat.rindex(")") + 2 :].split()[1])
    except (OSError, ValueError, IndexError):
        return None


def _xdist_workers() -> set[int]:
    """This process's pytest-xdist workers (execnet's bootstrap: ``exec(eval(sys.stdin...``)
    and their multiprocessing resource trackers: the controller checks for leftovers before
    xdist shuts its workers down (their tests and fixtures are all done by then); whatever a
    worker's tests started is still checked."""
    me = os.getpid()
    workers, trackers = set(), set()
    for entry in os.listdir("/proc"):
        if not entry.isdigit():
            continue
        pid = int(entry)
        _, cmd = _state_and_cmdline(pid)
        if _parent(pid) == me and "exec(eval(sys.stdin.readline()))" in cmd:
            workers.add(pid)
        elif "multiprocessing.resource_tracker" in cmd:
            trackers.add(pid)
    return workers | {t for t in trackers if _parent(t) in workers}


def wait_left_running(suite_id: str, grace: float = 5.0) -> list[tuple[int, str]]:
    """:func:`left_running` (but this process, its ancestors, its own helpers and its xdist
    workers) once the stragglers have had ``grace`` [s] to exit."""
    deadline = time.monotonic() + grace
    while True:
        left = left_running(suite_id, ancestors() | _own_helpers() | _xdist_workers())
        if not left or time.monotonic() > deadline:
            return left
        time.sleep(0.1)
