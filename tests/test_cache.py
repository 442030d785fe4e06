"""robots/_cache.py: the numba cache directory keyed on the sources, its override and pruning."""

import json
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

from robots import _cache

ROOT = Path(__file__).resolve().parent.parent


def test_the_hash_follows_compiled_sources_only(tmp_path):
    """On a copy of the tree: editing a file with compiled code changes the key, editing a
    pure-Python file (or one outside the compiled packages) does not."""
    for pkg in (*_cache._PACKAGES, "teletune"):
        shutil.copytree(ROOT / pkg, tmp_path / pkg, ignore=shutil.ignore_patterns("__pycache__"))
    base = _cache.source_hash(tmp_path)
    assert base == _cache.source_hash(ROOT)  # the copy hashes like the checkout
    assert _cache.CACHE_DIR.name == f"numba-{base}" or "TELETUNE_CACHE_DIR" in os.environ

    def edited(rel: str) -> str:
        path = tmp_path / rel
        original = path.read_bytes()
        path.write_bytes(original + b"\n# an edit\n")
        try:
            return _cache.source_hash(tmp_path)
        finally:
            path.write_bytes(original)

    for compiled in ("controllers/law_kernels.py", "robots/generated/rrr.py", "sim/plant_kernels.py", "server/realtime/_fast_tick.py"):
        assert edited(compiled) != base, compiled
    for pure in ("controllers/null_space.py", "sim/simulator.py", "server/realtime/worker.py", "teletune/cli.py"):
        assert edited(pure) == base, pure
    assert _cache.source_hash(tmp_path) == base  # restored


def test_teletune_cache_dir_overrides_where_numba_caches(tmp_path):
    """TELETUNE_CACHE_DIR: numba's cache goes to $TELETUNE_CACHE_DIR/numba-<hash>, and a compiled
    function defined afterwards writes its cache files there. (robots/_cache.py is loaded on
    its own: importing ``robots`` with an empty cache would compile every kernel first.)"""
    (tmp_path / "mods").mkdir()
    (tmp_path / "mods" / "tiny.py").write_text("import numba\n\n@numba.njit(cache=True)\ndef f(x):\n    return x + 1.0\n")
    code = (
        "import importlib.util, sys\n"
        f"spec = importlib.util.spec_from_file_location('tt_cache', {str(ROOT / 'robots' / '_cache.py')!r})\n"
        "m = importlib.util.module_from_spec(spec); spec.loader.exec_module(m)\n"
        "import numba\n"
        "print(m.CACHE_DIR); print(numba.config.CACHE_DIR)\n"
        f"sys.path.insert(0, {str(tmp_path / 'mods')!r})\n"
        "import tiny; assert tiny.f(1.0) == 2.0\n"
    )
    env = dict(os.environ, TELETUNE_CACHE_DIR=str(tmp_path / "cache"))
    p = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, timeout=120)
    assert p.returncode == 0, p.stderr
    cache_dir, numba_dir = p.stdout.split()
    assert cache_dir == numba_dir == str(tmp_path / "cache" / f"numba-{_cache.source_hash()}")
    written = [f.name for f in Path(cache_dir).rglob("*") if f.suffix in (".nbi", ".nbc")]
    assert any(name.startswith("tiny.f") for name in written), written


def test_old_caches_are_pruned(tmp_path):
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


def test_a_second_checkout_of_the_same_sources_loads_the_compiled_code(tmp_path):
    """A copy of the compiled packages in another folder (a second clone, a CI checkout) finds
    the code this checkout compiled: numba files it under the module's folder relative to the
    checkout (robots/_cache.py, CheckoutLocator), not under a hash of its absolute path."""
    import numpy as np

    from robots import get_robot
    from robots.generated import rrr  # the kernels the robot's methods call

    r = get_robot("planar_rrr")
    r.mass(r.home)  # compiled or loaded here: the cache holds it now
    assert rrr.mass.signatures
    copy = tmp_path / "other-clone"
    for pkg in (*_cache._PACKAGES, "teletune", "scenarios", "web"):
        shutil.copytree(ROOT / pkg, copy / pkg, ignore=shutil.ignore_patterns("__pycache__"))
    code = (
        "import numpy as np, robots\n"
        "from robots import get_robot, _cache\nfrom robots.generated import rrr\n"
        "r = get_robot('planar_rrr'); M = r.mass(r.home)\n"
        "print(robots.__file__); print(_cache.CACHE_DIR)\n"
        "print(sum(rrr.mass.stats.cache_hits.values()), sum(rrr.mass.stats.cache_misses.values()))\n"
        "import json; print(json.dumps(M.tolist()))\n"
    )
    env = dict(os.environ, PYTHONPATH=str(copy))
    env.pop("NUMBA_CACHE_DIR", None)
    env.pop("NUMBA_CACHE_LOCATOR_CLASSES", None)
    p = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, cwd=copy, timeout=300)
    assert p.returncode == 0, p.stderr
    where, cache_dir, counts, mass = p.stdout.strip().splitlines()
    assert Path(where).resolve().parent == (copy / "robots").resolve()  # the copy's code ran
    assert cache_dir == str(_cache.CACHE_DIR)  # the same sources: the same cache directory
    hits, misses = map(int, counts.split())
    assert hits == 1 and misses == 0, (hits, misses)  # loaded, not compiled
    np.testing.assert_array_equal(np.array(json.loads(mass)), r.mass(r.home))
    assert not list(Path(cache_dir).glob("robots_*"))  # nothing filed under an absolute folder's hash


HOLDER = """
import sys, time
from pathlib import Path
from robots.claims import claim
d = Path(sys.argv[1])
with claim(sys.argv[2]):
    (d / "in").write_text(repr(time.time()))
    while not (d / "release").exists():
        time.sleep(0.01)
    (d / "out").write_text(repr(time.time()))
"""


def _holder(tmp_path, name):
    p = subprocess.Popen([sys.executable, "-c", HOLDER, str(tmp_path), name], cwd=ROOT)
    end = time.monotonic() + 60
    while not (tmp_path / "in").exists():
        assert p.poll() is None and time.monotonic() < end, "the holder never took the claim"
        time.sleep(0.01)
    return p


def test_a_compile_claim_is_held_by_one_process_at_a_time_and_dies_with_it(tmp_path):
    """robots.claims: while a process holds a claim, another is told so at once (wait=False) or
    waits for it (its block starts after the holder's ended); a killed holder frees it."""
    from robots.claims import claim

    name = f"test-claim-{os.getpid()}"
    p = _holder(tmp_path, name)
    try:
        with claim(name, wait=False) as held:
            assert held is False
        with claim("another-unit", wait=False) as held:
            assert held is True  # claims are per name
        (tmp_path / "release").touch()
        with claim(name) as held:  # waits for the holder
            got = time.time()
            assert held is True
        assert p.wait(30) == 0 and float((tmp_path / "out").read_text()) <= got
    finally:
        p.kill()
        p.wait()
    for f in ("in", "out", "release"):
        (tmp_path / f).unlink(missing_ok=True)
    p = _holder(tmp_path, name)
    p.kill()  # dies holding it
    p.wait()
    with claim(name, wait=False) as held:
        assert held is True


def test_a_precompile_job_whose_unit_another_process_compiles_is_left_to_it(tmp_path):
    """teletune.precompile.compile_job(wait=False) does not compile a unit whose claim another
    process holds (the dashboard's warm worker, make run's early precompile): it returns at once
    with no time, and the pool takes it up after the others."""
    from server.realtime.worker import unit_name
    from teletune.precompile import compile_job

    job = ("offline", "ch3-emk")
    assert unit_name(*job) == unit_name("offline", "ch3-emk-nullspace")  # one unit, one claim
    assert unit_name(*job) != unit_name("loop", "ch3-emk")
    p = _holder(tmp_path, unit_name(*job))
    try:
        assert compile_job(job, wait=False) == (job, None)
    finally:
        (tmp_path / "release").touch()
        p.wait(30)
    done, took = compile_job(job, wait=False)
    assert done == job and took is not None and took > 0


def test_the_warm_up_waits_for_a_unit_another_process_is_compiling(tmp_path):
    """The dashboard's warm worker (server.realtime.worker._load_compiled_code) does not compile a unit
    a second time while another process holds its claim (make run's early compile): its
    warm-up ends after the holder lets go."""
    import threading

    from server.realtime.worker import _load_compiled_code, unit_name

    p = _holder(tmp_path, unit_name("loop", "ch3-emk-nullspace"))
    ended = []
    th = threading.Thread(target=lambda: (_load_compiled_code(("ch3-emk-nullspace",)), ended.append(time.time())))
    try:
        th.start()
        time.sleep(3.0)  # a warm load takes about a second: it would have ended by now
        released = time.time()
        (tmp_path / "release").touch()
        th.join(120)
    finally:
        p.kill()
        p.wait()
    assert ended and ended[0] >= released
