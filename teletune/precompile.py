"""``teletune precompile``: every kernel a built-in scenario uses, compiled into the cache.

A cold compilation is numba's single-threaded work of several minutes (about 470 s on one
core of the 2-core CI machine), in a few large units that do not depend on each other once the
robots' and the plant's kernels exist:

* importing the packages compiles the robots' kernels and the plant integrator (their explicit
  signatures compile them eagerly): about 105 s, done first, in this process;
* the offline simulator of the single-arm laws (``sim._fast.run``, every law inlined): ~100 s;
* the realtime loop of the single arm (``server._fast_tick.arm_tick`` and its loop): ~80 s;
* the offline teleoperation laws (``controllers._teleop``): ~35 s;
* the realtime teleoperation tick, once per kind of pair of arms (the tuple types differ):
  ~130 s for the similar arms of Chapter 7, ~35 s for the redundant slave of Chapter 8.

So after the import the units are spread over ``jobs`` processes (default: two, or one on a
single core): first the first job of each unit, so that no two processes compile the same unit
at once, then the rest, which only load from the cache. A last pass in this process loads
everything once more and compiles what is missing (numba's cache index is written without a
lock, so two processes saving different signatures of one function at once can drop one; the
pass then compiles it again). Nothing is written but the cache; nothing moves.
"""

from __future__ import annotations

import os
import sys
import time
from collections.abc import Callable
from typing import Any

Job = tuple[str, str]  # ("offline" | "loop", scenario id)


def compile_job(job: Job) -> tuple[Job, float]:
    """Run one job (in any process): a scenario offline for 10 ms in its own mode and sampled at
    1 kHz, or built as a realtime experiment with its compiled loop loaded. Returns the job and
    its wall time [s]."""
    import scenarios
    from scenarios.run import run
    from server.worker import _load_compiled_code

    kind, sid = job
    t0 = time.perf_counter()
    if kind == "offline":
        sc = scenarios.load(sid)
        modes = sorted({sc.mode, "sampled"}) if isinstance(sc, scenarios.ArmScenario) else [None]
        for mode in modes:
            over: dict[str, Any] = {"duration": 0.01}
            if mode is not None:
                over.update({"mode": mode, "rate": 1000.0} if mode == "sampled" else {"mode": mode})
            run(scenarios.with_overrides(sc, over))
    elif kind == "loop":
        _load_compiled_code((sid,))
    else:
        raise ValueError(f"job kind {kind!r}: allowed: 'offline', 'loop'")
    return job, time.perf_counter() - t0


def _unit(job: Job) -> tuple[Any, ...]:
    """The compiled unit a job needs (the list in the module's docstring)."""
    import scenarios

    kind, sid = job
    sc = scenarios.load(sid)
    if isinstance(sc, scenarios.ArmScenario):
        return (kind, "arm")
    return (kind, "teleop") if kind == "offline" else (kind, "teleop", sc.master, sc.slave, sc.observer is None)


def plan(ids: list[str]) -> tuple[list[Job], list[Job]]:
    """The jobs in two stages: the first job of each compiled unit (the longest units first), then
    every other job."""
    jobs = [(kind, sid) for sid in ids for kind in ("offline", "loop")]
    unit = {job: _unit(job) for job in jobs}
    heads: dict[tuple[Any, ...], Job] = {}
    for job in jobs:
        heads.setdefault(unit[job], job)
    # the longest first (cold seconds measured, module docstring), so that the processes end close
    # together; a later kind of teleop pair reuses most of the first one's code (and compiles
    # another signature of the same tick, which must not be saved at the same time as the first)
    weight = {("offline", "arm"): 100.0, ("loop", "arm"): 80.0, ("offline", "teleop"): 35.0}
    teleop_loops = [u for u in heads if u[:2] == ("loop", "teleop")]
    weight.update({u: 135.0 if i == 0 else 30.0 - i for i, u in enumerate(teleop_loops)})
    first = sorted(heads.values(), key=lambda j: -weight.get(unit[j], 0.0))
    return first, [j for j in jobs if j not in first]


def precompile(jobs: int | None = None, progress: Callable[[int, int, str], None] | None = None) -> dict[str, Any]:
    """Compile every built-in scenario's kernels into the cache with ``jobs`` processes (default
    min(2, cores)). ``progress(done, total, what)`` is called as jobs end. Returns the cache
    directory, the number of scenarios, the number of processes, the wall time [s] and the Omni's
    servo library."""
    import multiprocessing
    from concurrent.futures import ProcessPoolExecutor, as_completed

    n = max(1, min(2, os.cpu_count() or 1)) if jobs is None else int(jobs)
    if n < 1:  # before the import, which compiles for minutes on a cold cache
        raise ValueError(f"jobs = {jobs}: allowed: 1 or more")
    t0 = time.perf_counter()
    import scenarios  # compiles the robots' and the plant's kernels (eager signatures)
    from robots._cache import CACHE_DIR

    ids = list(scenarios.available())
    first, rest = plan(ids)
    total = len(first) + len(rest) + 1
    done = 0

    def tick(what: str) -> None:
        nonlocal done
        done += 1
        if progress is not None:
            progress(done, total, what)

    if progress is not None:
        progress(0, total, "started")
    if n == 1:
        for job in first + rest:
            compile_job(job)
            tick(f"{job[0]} {job[1]}")
    else:
        with ProcessPoolExecutor(max_workers=n, mp_context=multiprocessing.get_context("spawn")) as pool:
            for stage in (first, rest):  # every unit compiled (stage 1) before its other jobs load it
                futures = [pool.submit(compile_job, job) for job in stage]
                for fut in as_completed(futures):
                    job, _ = fut.result()
                    tick(f"{job[0]} {job[1]}")
    for job in first + rest:  # loads everything here; compiles what a racing cache write dropped
        compile_job(job)
    tick("checked")
    from server import hd

    try:  # the Omni's servo callback in C (server/hd_servo.c), for a device plugged in later
        servo = str(hd.servo_library()._name)
    except (hd.HDServoUnavailable, OSError) as exc:
        servo = f"not built: {exc}"
    return {"cache": str(CACHE_DIR), "scenarios": len(ids), "jobs": n,
            "seconds": round(time.perf_counter() - t0, 2), "omni_servo": servo}


if __name__ == "__main__":  # pragma: no cover - python -m teletune.precompile
    print(precompile(progress=lambda d, t, w: print(f"{d}/{t} {w}", file=sys.stderr)))
