"""Processes the server starts end when it dies, whatever kills it.

A SIGKILL of ``teletune serve`` runs no clean-up: without this, a batch's pool processes, a
simulate run's process or a worker still starting were left behind (adopted by PID 1, idle for
good, holding their memory), and with them multiprocessing's resource tracker.

The mechanism is a pipe (a "lifeline"): the parent process creates it once and keeps its only
write end; every process it spawns gets the read end (:func:`reader`, passed as a spawn
argument) and runs :func:`watch` first thing (:func:`run` is the entry point that does, before
it imports the child's own code), a thread blocked on it. When the parent dies, for
any reason, the kernel closes the write end, the read returns end-of-file and the child exits
(``os._exit``) after ``grace`` seconds. The write end is never inherited (Python's descriptors
are not), so no other process keeps a lifeline alive.

PR_SET_PDEATHSIG was the other choice and was not taken: it fires when the *thread* that
spawned the child exits, not the process, and the server spawns from request threads that a
thread pool may retire while the child should go on (a realtime run). The resource tracker needs
nothing of its own: it exits when the last process holding its pipe (the parent and these
children) is gone.

The realtime worker also checks its parent at every tick and zeroes the torques itself (within
a tick); its lifeline, with a grace of 0.5 s, covers the start-up and the warm worker's wait.
"""

from __future__ import annotations

import multiprocessing as mp
import os
import threading
import time
from typing import Any

_lock = threading.Lock()
_pipe: tuple[Any, Any] | None = None
_pid: int | None = None


def reader() -> Any:
    """The read end of this process's lifeline (a multiprocessing Connection), to pass to a
    child as a spawn argument; the pipe is made on first use and lives as long as this process."""
    global _pipe, _pid
    with _lock:
        if _pipe is None or _pid != os.getpid():  # a forked child makes its own
            _pipe = mp.get_context("spawn").Pipe(duplex=False)
            _pid = os.getpid()
        return _pipe[0]


def _wait(conn: Any, grace: float, code: int) -> None:
    try:
        while True:
            conn.recv_bytes()  # nothing is ever sent: this returns only at end-of-file
    except (EOFError, OSError):
        pass
    time.sleep(grace)
    os._exit(code)


def run(conn: Any, grace: float, target: str, *args: Any) -> Any:
    """A spawned child's entry point: watch the lifeline ``conn`` first, then import and call
    ``target`` (``"package.module:function"``) with ``args``. Importing the target's module can
    take seconds (the compiled kernels load): the lifeline is watched from the start, so a
    parent that dies meanwhile does not leave the child behind. (This module imports nothing
    heavy, so unpickling the child's target costs nothing.)"""
    import importlib

    watch(conn, grace)
    module, _, name = target.partition(":")
    return getattr(importlib.import_module(module), name)(*args)


def watch(conn: Any, grace: float = 0.0, code: int = 70) -> threading.Thread | None:
    """In a child: exit (``os._exit(code)``) ``grace`` [s] after the parent that gave it ``conn``
    (:func:`reader`) has died. ``conn`` None: nothing to watch.

    The watching thread needs the interpreter's lock, which a long compiled call holds for its
    whole length (a simulate run's process is in one such call for most of its life, a minute
    for a long study): it left the child running that long after the server's death. With no
    grace the kernel ends the child itself: the pipe is set to signal SIGIO on end-of-file
    (O_ASYNC, owned by this process), and SIGIO's default action ends the process at once,
    whatever it is running. (The realtime worker has a grace: it checks its parent at every
    tick and zeroes its device's torque before it leaves.)"""
    if conn is None:
        return None
    if grace == 0.0:
        _die_with_the_pipe(conn.fileno())
    t = threading.Thread(target=_wait, args=(conn, grace, code), name="teletune-lifeline", daemon=True)
    t.start()
    return t


def _die_with_the_pipe(fd: int) -> None:
    """SIGIO (default action: end the process) when the pipe's write end closes (Linux)."""
    import fcntl
    import signal

    try:
        signal.signal(signal.SIGIO, signal.SIG_DFL)
        fcntl.fcntl(fd, fcntl.F_SETOWN, os.getpid())
        fcntl.fcntl(fd, fcntl.F_SETFL, fcntl.fcntl(fd, fcntl.F_GETFL) | os.O_ASYNC)
    except (OSError, ValueError, AttributeError):  # not Linux, or not the main thread: the thread alone
        pass
