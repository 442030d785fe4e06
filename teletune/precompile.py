"""``teletune precompile``: every compiled unit a built-in scenario uses, into the cache.

The compiled code is cut into units (teletune/units.py): one per law and robot model for the
single-arm offline simulator and realtime loop, one per pair of models for teleoperation; a unit
holds only its own law and robots, and units share what they have in common (a law on one model
is compiled once and loaded by the offline and the realtime unit). A first run compiles just the
units it uses (a minute or so for one scenario, cold); this command compiles all of the built-in
scenarios' units at once, in ``jobs`` processes (default: two, or one on a single core), the
longest first, with a progress bar that names each unit as it is done. numba's cache index is
written under a lock (robots/_cache.py), so processes that compile different signatures of one
function at once lose none. A last pass in this process loads everything once more (and
compiles what is missing, if anything). Nothing is written but the cache; nothing moves.
"""

from __future__ import annotations

import os
import sys
import time
from collections.abc import Callable
from typing import Any

Job = tuple[str, str]  # ("offline" | "loop", scenario id)


def compile_job(job: Job, wait: bool = True) -> tuple[Job, float | None]:
    """Run one job (in any process): a scenario offline for 10 ms in its own mode and sampled at
    1 kHz, or built as a realtime experiment with its compiled loop loaded. Holds the unit's
    compile claim (robots.claims) meanwhile: another process compiling the unit is waited for
    (then this one loads it), or with ``wait=False`` left to it (the job is not run: the time is
    None). Returns the job and its wall time [s]."""
    import scenarios
    from robots.claims import claim
    from scenarios.run import run
    from server.realtime.worker import load_loop, unit_name

    kind, sid = job
    if kind not in ("offline", "loop"):
        raise ValueError(f"job kind {kind!r}: allowed: 'offline', 'loop'")
    t0 = time.perf_counter()
    with claim(unit_name(kind, sid), wait=wait) as held:
        if not held:
            return job, None
        if kind == "offline":
            sc = scenarios.load(sid)
            modes = sorted({sc.mode, "sampled"}) if isinstance(sc, scenarios.ArmScenario) else [None]
            for mode in modes:
                over: dict[str, Any] = {"duration": 0.01}
                if mode is not None:
                    over.update({"mode": mode, "rate": 1000.0} if mode == "sampled" else {"mode": mode})
                run(scenarios.with_overrides(sc, over))
        else:
            load_loop(sid)
    return job, time.perf_counter() - t0


def _unit(job: Job) -> tuple[Any, ...]:
    """The compiled unit a job needs: (kind, law id, model id) of a single arm, (kind,
    "teleop", master model id, slave model id) of teleoperation (server.realtime.generated.units, sim.generated.units)."""
    from server.realtime.worker import unit_ids

    return (job[0], *unit_ids(job[1]))


#: how long a unit takes cold, relatively (measured: a realtime teleoperation tick is the
#: largest; the single-arm units are alike): the longest go first, so the processes end together
_WEIGHT = {("loop", True): 3.0, ("offline", False): 2.0, ("loop", False): 2.0, ("offline", True): 1.5}


def plan(ids: list[str]) -> tuple[list[Job], list[Job]]:
    """The jobs in two stages: the first job of each compiled unit (the longest units first),
    then every other job (they only load what the first stage compiled)."""
    jobs = [(kind, sid) for sid in ids for kind in ("offline", "loop")]
    unit = {job: _unit(job) for job in jobs}
    heads: dict[tuple[Any, ...], Job] = {}
    for job in jobs:
        heads.setdefault(unit[job], job)
    first = sorted(heads.values(), key=lambda j: -_WEIGHT[(j[0], unit[j][1] == "teleop")])
    return first, [j for j in jobs if j not in first]


def describe(job: Job) -> str:
    """A job as the progress bar names it: what it compiles."""
    from teletune.units import LAWS, MODELS

    u = _unit(job)
    what = "realtime loop" if job[0] == "loop" else "offline simulator"
    if u[1] == "teleop":
        return f"{what}: teleoperation {MODELS[u[2]]} -> {MODELS[u[3]]} ({job[1]})"
    return f"{what}: {LAWS.get(u[1], '?')} on {MODELS.get(u[2], '?')} ({job[1]})"


def parse_job(text: str, known: list[str]) -> Job:
    """``loop:ID`` or ``offline:ID`` (ID one of the built-in scenarios ``known``) as a job; a
    ValueError naming what is allowed otherwise."""
    kind, _, sid = text.partition(":")
    if kind not in ("loop", "offline") or not sid:
        raise ValueError(f"--only {text!r}: allowed: loop:ID or offline:ID")
    if sid not in known:
        raise ValueError(f"--only {text!r}: unknown scenario {sid!r}; built-in scenarios: {', '.join(known)}")
    return kind, sid


def precompile(jobs: int | None = None, progress: Callable[[int, int, str], None] | None = None,
               only: list[Job] | None = None) -> dict[str, Any]:
    """Compile every built-in scenario's kernels into the cache with ``jobs`` processes (default
    min(2, cores)), or only the jobs ``only`` (in order, in this process: ``make run`` compiles
    the dashboard's default study this way while the rest installs). ``progress(done, total,
    what)`` is called as jobs end. Returns the cache directory, the number of scenarios, the
    number of processes, the wall time [s] and the Omni's servo library."""
    import multiprocessing
    from concurrent.futures import ProcessPoolExecutor, as_completed

    n = max(1, min(2, os.cpu_count() or 1)) if jobs is None else int(jobs)
    if n < 1:  # before the import, which compiles for minutes on a cold cache
        raise ValueError(f"jobs = {jobs}: allowed: 1 or more")
    t0 = time.perf_counter()
    import scenarios
    from robots import CACHE_DIR

    ids = list(scenarios.available()) if only is None else sorted({sid for _, sid in only})
    rest: list[Job]
    if only is not None:
        n, first, rest = 1, list(dict.fromkeys(only)), []
    else:
        first, rest = plan(ids)
    names = {job: describe(job) for job in first + rest}
    total = len(first) + len(rest) + (0 if only is not None else 1)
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
            tick(names[job])
    else:
        from server.realtime import lifeline
        # the pool's processes end with this one, whatever ends it (server/realtime/lifeline.py): a
        # background precompile of `teletune serve --precompile` dies with the server
        with ProcessPoolExecutor(max_workers=n, mp_context=multiprocessing.get_context("spawn"),
                                 initializer=lifeline.watch, initargs=(lifeline.reader(),)) as pool:
            for stage in (first, rest):  # every unit compiled (stage 1) before its other jobs load it
                # a unit another process is compiling (the dashboard's warm worker, make run's
                # early precompile) is left to it and taken up again after the others
                later = []
                for fut in as_completed([pool.submit(compile_job, job, False) for job in stage]):
                    job, took = fut.result()
                    if took is None:
                        later.append(job)
                    else:
                        tick(names[job])
                for fut in as_completed([pool.submit(compile_job, job) for job in later]):
                    tick(names[fut.result()[0]])
    if only is not None:  # compiled and loaded in this process already; the servo is make install's
        return {"cache": str(CACHE_DIR), "scenarios": len(ids), "jobs": n,
                "seconds": round(time.perf_counter() - t0, 2), "omni_servo": "not built (--only)"}
    for job in first + rest:  # loads everything here; compiles what a racing cache write dropped
        compile_job(job)
    tick("checked")
    from server.realtime import hd
    try:  # the Omni's servo callback in C (server/realtime/hd_servo.c), for a device plugged in later
        servo = str(hd.servo_library()._name)
    except (hd.HDServoUnavailable, OSError) as exc:
        servo = f"not built: {exc}"
    return {"cache": str(CACHE_DIR), "scenarios": len(ids), "jobs": n,
            "seconds": round(time.perf_counter() - t0, 2), "omni_servo": servo}


if __name__ == "__main__":  # pragma: no cover - python -m teletune.precompile
    print(precompile(progress=lambda d, t, w: print(f"{d}/{t} {w}", file=sys.stderr)))
