"""robots/_cache.py: the numba cache directory keyed on the sources, and its pruning."""

import os
import time

from robots import _cache


def test_cache_dir_is_keyed_on_the_sources_and_old_caches_are_pruned(tmp_path):
    assert _cache.CACHE_DIR.name == f"numba-{_cache.source_hash()}"
    keep = tmp_path / "numba-current"
    old, recent, other = tmp_path / "numba-old", tmp_path / "numba-recent", tmp_path / "notes-old"
    for d in (keep, old, recent, other):
        d.mkdir()
        (d / "f.nbi").write_bytes(b"x")
    stale = time.time() - (_cache.KEEP_DAYS + 1) * 86400
    for d in (old, other):
        os.utime(d, (stale, stale))
    _cache._prune(keep)
    assert keep.exists() and recent.exists() and other.exists()  # only numba-* caches are ours
    assert not old.exists()
