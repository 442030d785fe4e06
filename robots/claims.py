"""Claims on compiling a unit of the kernel cache, across processes.

Several processes may set out to compile the same code at once: the dashboard's warm worker,
a background ``teletune precompile`` (two processes), ``make run``'s early one, a first
``teletune run``. Each would compile it in full, on a core another unit could use, and the
first to finish writes the cache for nothing the others can take. A claim is an exclusive lock
on ``claims/NAME.lock`` in the cache directory (robots/_cache.py): the process that holds it
compiles; another that needs the unit waits for it and then loads it from the cache, and one
that can do other work first (``wait=False``) does that. The lock goes with the process that
holds it, however it ends.

(No compiled code here: editing this file does not change the cache's key.)
"""

from __future__ import annotations

import contextlib
import fcntl
import re
from collections.abc import Iterator
from pathlib import Path


@contextlib.contextmanager
def claim(name: str, wait: bool = True) -> Iterator[bool]:
    """Hold the claim on compiling ``name`` (e.g. ``loop-teleop-1-2``) for the block. Yields
    True once held; with ``wait=False``, False at once (not held) when another process holds
    it. True without a lock where the cache directory cannot be written."""
    from ._cache import CACHE_DIR

    try:
        folder = Path(CACHE_DIR) / "claims"
        folder.mkdir(exist_ok=True)
        fh = open(folder / (re.sub(r"[^A-Za-z0-9_.-]", "_", name) + ".lock"), "a")
    except OSError:
        yield True
        return
    with fh:
        try:
            fcntl.flock(fh, fcntl.LOCK_EX | (0 if wait else fcntl.LOCK_NB))
        except BlockingIOError:
            yield False
            return
        try:
            yield True
        finally:
            fcntl.flock(fh, fcntl.LOCK_UN)
