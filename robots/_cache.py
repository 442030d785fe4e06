"""Where numba caches compiled code, keyed on the sources.

numba invalidates a cached function only when its *own* source file changes, not when a
function it calls (in another module) does: after an edit or an upgrade, a caller could keep
running stale compiled code of its callees. We therefore point numba's cache at a directory
named by a hash of the numba version and of every source file that holds compiled code (those
mentioning numba or njit) in robots, sim and controllers. Any change to them gives a fresh
cache; edits to pure-Python files do not cost a recompilation.

Caches of other source versions that have not been used for ``KEEP_DAYS`` are removed (each is
tens of MB; one that is still wanted is simply compiled again).

Inside that directory numba would file each module's code under a hash of the module's
*absolute* folder, so a second clone of the same sources (another folder, a CI checkout, a
worktree) compiled everything again (about 10 minutes here). :class:`CheckoutLocator` files
the code of this checkout's modules under their folder relative to the checkout instead
(``robots``, ``server``, ...): every checkout of the same sources shares one cache. That is safe
because the directory is already keyed on the content of every compiled source, and numba
checks each file's content hash besides.

Must run before any ``@njit(cache=True)`` function is defined: ``robots/__init__.py`` imports it
first. The base directory is ``$TELETUNE_CACHE_DIR`` or ``$XDG_CACHE_HOME/teletune``
(default ``~/.cache/teletune``).
"""

from __future__ import annotations

import hashlib
import os
import shutil
import time
from pathlib import Path
from typing import Any

_PACKAGES = ("robots", "sim", "controllers", "server")
KEEP_DAYS = 7


def source_hash(root: Path | None = None) -> str:
    """The cache key of the checkout at ``root`` (default: this one)."""
    root = Path(__file__).resolve().parent.parent if root is None else Path(root)
    h = hashlib.sha1()
    import numba

    h.update(numba.__version__.encode())
    for pkg in _PACKAGES:
        for path in sorted((root / pkg).rglob("*.py")):
            src = path.read_bytes()
            if b"njit" not in src and b"numba" not in src:
                continue  # pure Python: its edits cannot make compiled code stale
            h.update(str(path.relative_to(root)).encode())
            h.update(src)
    return h.hexdigest()[:16]


def configure() -> Path:
    base = os.environ.get("TELETUNE_CACHE_DIR") or os.path.join(
        os.environ.get("XDG_CACHE_HOME") or os.path.expanduser("~/.cache"), "teletune"
    )
    path = Path(base) / f"numba-{source_hash()}"
    try:
        path.mkdir(parents=True, exist_ok=True)
        os.utime(path)  # in use
    except OSError:
        return path  # unwritable: numba falls back to its own locators
    _prune(path)
    import numba

    os.environ["NUMBA_CACHE_DIR"] = str(path)
    numba.config.CACHE_DIR = str(path)  # type: ignore[attr-defined]
    # ours first; numba's own (its names, in numba.core.caching) for code outside the checkout
    locators = ",".join(["robots._cache.CheckoutLocator", "UserProvidedCacheLocator", "InTreeCacheLocator",
                         "UserWideCacheLocator", "IPythonCacheLocator", "ZipCacheLocator"])
    os.environ["NUMBA_CACHE_LOCATOR_CLASSES"] = locators  # the processes this one starts
    numba.config.CACHE_LOCATOR_CLASSES = locators  # type: ignore[attr-defined]
    return path


_ROOT = Path(__file__).resolve().parent.parent


def _checkout_locator() -> type:
    from numba.core.caching import UserProvidedCacheLocator

    class CheckoutLocator(UserProvidedCacheLocator):
        """numba's user-directory locator with the module's folder taken relative to the
        checkout (see the module docstring); None for code outside it (numba's own then)."""

        @classmethod
        def from_function(cls, py_func: Any, py_file: str) -> Any:
            if not os.path.abspath(py_file).startswith(str(_ROOT) + os.sep):
                return None
            return super().from_function(py_func, py_file)

        @classmethod
        def get_suitable_cache_subpath(cls, py_file: str) -> str:
            rel = Path(os.path.abspath(py_file)).parent.relative_to(_ROOT)
            return "checkout_" + "_".join(rel.parts)

    return CheckoutLocator


def _prune(keep: Path) -> None:
    cutoff = time.time() - KEEP_DAYS * 86400
    for old in keep.parent.glob("numba-*"):
        try:
            if old != keep and old.is_dir() and old.stat().st_mtime < cutoff:
                shutil.rmtree(old, ignore_errors=True)
        except OSError:
            pass


def _lock_index_writes() -> None:
    """numba saves a function's cache index (its signatures) by reading it, adding one and
    writing it back, without a lock: two processes compiling different signatures of one
    function at once (``teletune precompile`` in parallel, two workers) could lose one, which
    then compiled again in the next process. Hold an exclusive lock on the index's own lock
    file around that read-modify-write, so every signature saved stays in the index."""
    import fcntl

    from numba.core import caching

    if getattr(caching.IndexDataCacheFile.save, "_teletune_locked", False):
        return
    save = caching.IndexDataCacheFile.save

    def locked_save(self: Any, key: Any, data: Any) -> None:
        try:
            fh = open(self._index_path + ".lock", "a")
        except OSError:
            return save(self, key, data)
        with fh:
            fcntl.flock(fh, fcntl.LOCK_EX)
            try:
                return save(self, key, data)
            finally:
                fcntl.flock(fh, fcntl.LOCK_UN)

    locked_save._teletune_locked = True  # type: ignore[attr-defined]
    caching.IndexDataCacheFile.save = locked_save  # type: ignore[method-assign]


def _quiet() -> None:
    """numba's pedantic IR check warns about variables of functions inlined into others
    (``inline="always"``; NumbaIRAssumptionWarning, "not in scope") while it compiles them: the
    compiled code is right (its tests compare it with the NumPy references); the warnings only
    bury the output of a first run."""
    import warnings

    from numba.core import errors

    warnings.filterwarnings("ignore", category=errors.NumbaIRAssumptionWarning)


CheckoutLocator = _checkout_locator()
CACHE_DIR = configure()
_lock_index_writes()
_quiet()
