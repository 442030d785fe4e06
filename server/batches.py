"""Running a batch (:class:`scenarios.batch.BatchSpec`) offline on a local process pool.

Each run is :func:`scenarios.run.run` of the base scenario with the run's overrides, in a
worker process (spawned: compiled code and threads do not survive a fork). A run that fails (its
simulation diverges or stops on a non-finite state, or it raises) is recorded as failed with
its reason, and the batch goes on. Rows come back as each run finishes (``on_row``, e.g. to
store them); :func:`write_results` writes the table as CSV, JSON and Parquet.

The server's side (batches stored, run on threads, cancelled and resumed after a restart) is
:class:`server.lab.batches.BatchManager`.

Runs may sweep the plant's parameters with the law on its nominal model (``plant.scale.p1``,
``plant.friction``: :class:`scenarios.models.PlantModel`), collect metric expressions over the
recorded signals and be cut by stop rules (:mod:`scenarios.signals`).
"""

from __future__ import annotations

import functools
import json
import math
import multiprocessing as mp
import shutil
import threading
from collections.abc import Callable
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from pathlib import Path
from typing import Any

from scenarios.batch import BatchSpec


def run_one(base: dict[str, Any], overrides: dict[str, Any], metrics: tuple[str, ...],
            expressions: dict[str, str] | None = None, stop: tuple[str, ...] = ()) -> dict[str, Any]:
    """One run in a worker: status (finished | stopped | failed), reason and the metrics (the
    summary keys ``metrics``, default all, and the ``expressions`` over the recorded signals;
    a stop rule that held cuts the run, and the metrics are those at the cut)."""
    import scenarios
    from scenarios.run import run
    from scenarios.signals import metric, signals

    from .realtime.offline import simulate_teleop

    try:
        out = run(scenarios.with_overrides(scenarios.parse(base), overrides), stop=tuple(stop), teleop=simulate_teleop)
        s = out.summary
        keys = metrics or tuple(k for k, v in s.items()
                                if isinstance(v, int | float | type(None)) and not isinstance(v, bool))
        values = {k: s.get(k) for k in keys}
        if expressions:
            env = signals(out.result)
            values.update({name: metric(expr, env) for name, expr in expressions.items()})
    except Exception as exc:  # a run that raises is a failed run, not a failed batch
        return {"status": "failed", "reason": f"{type(exc).__name__}: {exc}", "metrics": {}}
    reason = out.failed
    bad = [k for k, v in values.items() if isinstance(v, float) and not math.isfinite(v)]
    if reason is None and bad:
        reason = f"non-finite metrics: {', '.join(bad)}"
    values = {k: None if k in bad else v for k, v in values.items()}  # JSON (and PostgreSQL) have no NaN
    if reason:
        return {"status": "failed", "reason": reason, "metrics": values}
    if out.stopped:
        return {"status": "stopped", "reason": out.stopped, "metrics": values}
    return {"status": "finished", "reason": None, "metrics": values}


def realtime_signals(rows: Any, layout: Any) -> dict[str, Any]:
    """The names an expression can use for recorded realtime ``rows`` (k, width): every
    telemetry block by name (``t``, ``q``, ``qd``, ``tau``, ``tau_cmd``, ``x``, ``xd`` (the
    reference), ``z``, the law's diagnostics without their ``diag.`` prefix, ...), ``t_end``
    and ``pi``."""
    import numpy as np

    env: dict[str, Any] = {}
    for name, width in layout.columns:
        a = rows[:, layout.slice(name)]
        key = name[5:] if name.startswith("diag.") else name
        env.setdefault(key, a[:, 0] if width == 1 else a)
    env["t_end"] = float(rows[-1, layout.index("t")]) if len(rows) else 0.0
    env["pi"] = float(np.pi)
    return env


def probe_realtime(spec: BatchSpec, files: Any = None) -> None:
    """A realtime batch's expressions and stop rules evaluated on 20 ticks of its base
    scenario's experiment, built here and ticked in lockstep (nothing is spawned): a name the
    telemetry does not have raises ScenarioError naming the field. ``files``: the directory the
    base may name files in (checked first)."""
    import numpy as np

    from .realtime.experiment import build
    from .realtime.spec import ExperimentSpec

    if not spec.expressions and not spec.stop:
        return
    import scenarios

    base = spec.base(files)
    exp = build(ExperimentSpec(scenario=base if files is None else scenarios.confine(base, files), rate=spec.rate_hz))
    T = 1.0 / spec.rate_hz
    rows = np.array([exp.tick(k, k * T, T if k else 0.0, (0.0, k * T, 0, 0)).copy() for k in range(20)])
    spec.check_signals(realtime_signals(rows, exp.layout))


def run_one_realtime(base: dict[str, Any], overrides: dict[str, Any], metrics: tuple[str, ...],
                     expressions: dict[str, str] | None = None, stop_rules: tuple[str, ...] = (),
                     rate: float = 1000.0, sessions: Any = None, cancel: threading.Event | None = None,
                     out: str | Path | None = None) -> dict[str, Any]:
    """One realtime run on the simulated device, through the worker (a :class:`Session`; in a
    server, through its :class:`SessionManager`, waiting while the device is in use). Its
    metrics: the realtime summary's numbers (those of ``teletune run --realtime --json``,
    ``loop.*`` flattened) and the ``expressions`` over the recorded telemetry. A stop rule is
    checked on every block of rows the recorder reads and stops the run where it first holds
    (the metrics are those of the rows up to that sample)."""
    import tempfile

    import scenarios

    from .realtime.spec import ExperimentSpec

    try:
        sc = scenarios.with_overrides(scenarios.parse(base), overrides)
        spec = ExperimentSpec(scenario=sc, device="sim", rate=rate, duration=sc.duration)
    except Exception as exc:
        return {"status": "failed", "reason": f"{type(exc).__name__}: {exc}", "metrics": {}}
    if out is not None:
        return _realtime_run_in(Path(out), spec, metrics, expressions, stop_rules, cancel, sessions)
    # the run's raw rows are only read for its metrics here: its folder goes with the run (a
    # batch's failed or e-stopped runs used to leave them in the temporary directory for good)
    folder = Path(tempfile.mkdtemp(prefix="teletune-batch-rt-"))
    try:
        return _realtime_run_in(folder, spec, metrics, expressions, stop_rules, cancel, sessions)
    finally:
        shutil.rmtree(folder, ignore_errors=True)


def _realtime_run_in(folder: Path, spec: Any, metrics: Any, expressions: Any, stop_rules: Any, cancel: Any,
                     sessions: Any) -> dict[str, Any]:
    import time

    import numpy as np

    from scenarios.signals import first_stop, metric

    from .realtime.session import DeviceBusy, Session, realtime_metrics

    while True:
        try:
            if sessions is not None:
                session = sessions.start(spec, folder, csv=False)
            else:
                session = Session(spec, folder, csv=False)
                session.start()
            break
        except DeviceBusy:  # a realtime experiment holds the simulator: the batch waits its turn
            if cancel is not None and cancel.wait(0.5):
                return {"status": "failed", "reason": "cancelled before it started", "metrics": {}}
            time.sleep(0.5 if cancel is None else 0.0)
    layout = session.layout
    hit: dict[str, Any] = {}

    def check(block: np.ndarray) -> None:
        if hit or not stop_rules or not len(block):
            return
        env = realtime_signals(block, layout)
        for rule in stop_rules:
            k = first_stop(rule, env)
            if k is not None:
                hit.update(rule=rule, t=float(env["t"][k]))
                session.stop()
                return

    session.on_rows.append(check)
    while session.running:
        session.pump()
        if cancel is not None and cancel.is_set():
            session.stop()
        time.sleep(0.05)
    summary = session.finish(csv_name=None)
    if sessions is not None:
        sessions.forget(session.name)
    rows = np.fromfile(folder / "telemetry.f64").reshape(-1, layout.width)
    if hit:
        rows = rows[rows[:, layout.index("t")] <= hit["t"] + 1e-12]
        summary.update(realtime_metrics(rows, layout, session.info.kind if session.info else "arm"))
    flat = {k: v for k, v in summary.items() if isinstance(v, int | float | type(None)) and not isinstance(v, bool)}
    flat.update({f"loop.{k}": v for k, v in (summary.get("loop") or {}).items()
                 if isinstance(v, int | float) and not isinstance(v, bool)})
    values = {k: flat.get(k) for k in metrics} if metrics else flat
    try:
        if expressions and len(rows):
            env = realtime_signals(rows, layout)
            values.update({name: metric(expr, env) for name, expr in expressions.items()})
    except Exception as exc:
        return {"status": "failed", "reason": f"{type(exc).__name__}: {exc}", "metrics": values}
    values = {k: None if isinstance(v, float) and not math.isfinite(v) else v for k, v in values.items()}
    if session.failed or summary.get("faults"):
        reason = summary.get("error") or f"{summary.get('stop_reason')}; faults: {summary.get('faults')}"
        return {"status": "failed", "reason": reason, "metrics": values}
    if cancel is not None and cancel.is_set():
        return {"status": "failed", "reason": "cancelled while running", "metrics": values}
    if not hit and summary.get("stop_reason") != "duration":  # stopped from outside: the e-stop
        return {"status": "failed", "reason": f"stopped at t = {summary.get('sim_time_s')} s before its end "
                f"(stop_reason {summary.get('stop_reason')!r}: the e-stop or a stop request)", "metrics": values}
    if hit:
        return {"status": "stopped", "reason": f"stop rule {hit['rule']!r} held at t = {hit['t']:.6g} s",
                "metrics": values}
    return {"status": "finished", "reason": None, "metrics": values}


def run_batch(spec: BatchSpec, workers: int | None = None, progress: Callable[[int, int], None] | None = None,
              on_row: Callable[[dict[str, Any]], None] | None = None, skip: set[int] | frozenset[int] = frozenset(),
              stop: threading.Event | None = None, backend: str = "local", address: str | None = None,
              keep: bool = True, sessions: Any = None, files: Any = None) -> list[dict[str, Any]]:
    """Every run of ``spec`` but those in ``skip``; the rows in run order: ``index``, the run's
    parameters by path, ``status``, ``reason``, the metrics. ``stop`` set: no further run
    starts, the runs under way are ended and the rows so far are returned. The runs are not
    validated again here: callers expand the batch with :meth:`~scenarios.batch.BatchSpec.runs`
    first (a bad run then fails alone, with its reason). ``keep=False``: the rows only go to
    ``on_row`` (e.g. the store) and none is kept here, so memory stays flat however many runs
    there are (at most a few runs per worker are in flight at once).

    ``backend``: ``"local"``, a pool of ``workers`` spawned processes (default: the CPU count),
    or ``"dask"``, the same runs as tasks on the Dask distributed scheduler at ``address``
    (e.g. ``tcp://127.0.0.1:8786``; its workers need teletune installed). Each run is a pure
    function of the spec and its index, so both give the same table.

    A realtime batch (``spec.mode == "realtime"``) runs one run at a time through the
    realtime worker on the simulated device (``sessions``: the server's
    :class:`~server.realtime.session.SessionManager`, so it waits while another realtime experiment
    holds the simulator); ``backend`` and ``workers`` do not apply.

    ``files``: the directory the batch may name files in (a server's data directory; the runs
    were checked by ``spec.runs(files)``): the processes then get the base and every run with
    those files' checked, absolute paths, while the rows show the values as given."""
    if backend not in ("local", "dask"):
        raise ValueError(f"backend = {backend!r}: choose 'local' or 'dask'")
    if backend == "dask" and not address:
        raise ValueError("backend = 'dask' needs address = the scheduler's, e.g. tcp://127.0.0.1:8786")
    import scenarios

    runs = spec.expand()
    base_sc = spec.base(files)
    base = (base_sc if files is None else scenarios.confine(base_sc, files)).model_dump(mode="json")
    work = runs if files is None else [scenarios.resolve_overrides(base_sc, r, files) for r in runs]
    rows: list[dict[str, Any] | None] = [None] * (len(runs) if keep else 0)
    todo = [i for i in range(len(runs)) if i not in skip]
    state = {"done": len(runs) - len(todo)}
    args = (spec.metrics, dict(spec.expressions), spec.stop)

    def finish(i: int, get: Callable[[], dict[str, Any]]) -> None:
        try:
            res = get()
        except Exception as exc:  # the worker process died, or the task was lost
            res = {"status": "failed", "reason": f"worker: {type(exc).__name__}: {exc}", "metrics": {}}
        row = {"index": i, **runs[i], "status": res["status"], "reason": res["reason"], **res["metrics"]}
        if keep:
            rows[i] = row
        state["done"] += 1
        if on_row is not None:
            on_row(row)
        if progress is not None:
            progress(state["done"], len(runs))

    if spec.mode == "realtime":
        for i in todo:
            if stop is not None and stop.is_set():
                break
            res = run_one_realtime(base, work[i], *args, rate=spec.rate_hz, sessions=sessions, cancel=stop)
            if stop is not None and stop.is_set() and str(res["reason"]).startswith("cancelled"):
                break  # ended by the stop, not a result: a resumed batch runs it again
            finish(i, functools.partial(dict, res))
    elif backend == "dask":
        _run_dask(address, base, work, todo, args, finish, stop)  # type: ignore[arg-type]
    else:
        _run_local(workers, base, work, todo, args, finish, stop)
    return [r for r in rows if r is not None]


#: runs in flight per worker: enough to keep every worker busy, few enough that memory stays flat
IN_FLIGHT = 4


def _run_local(workers: int | None, base: dict[str, Any], runs: list[dict[str, Any]], todo: list[int],
               args: tuple[Any, ...], finish: Callable[..., None], stop: threading.Event | None) -> None:
    import os

    from .realtime import lifeline

    # the pool's processes end with this one, however it dies (server.realtime.lifeline)
    ex = ProcessPoolExecutor(max_workers=workers, mp_context=mp.get_context("spawn"), initializer=lifeline.watch,
                             initargs=(lifeline.reader(),))
    window = IN_FLIGHT * (workers or os.cpu_count() or 1)
    queue = iter(todo)
    try:
        futures: dict[Any, int] = {}

        def top_up() -> None:
            while len(futures) < window and (i := next(queue, None)) is not None:
                futures[ex.submit(run_one, base, runs[i], *args)] = i

        top_up()
        while futures:
            if stop is not None and stop.is_set():
                break
            finished, _ = wait(set(futures), timeout=0.2, return_when=FIRST_COMPLETED)
            for fut in sorted(finished, key=lambda f: futures[f]):
                finish(futures.pop(fut), fut.result)
            top_up()
    finally:
        procs = list(getattr(ex, "_processes", {}).values())  # to end the runs under way on a stop
        ex.shutdown(wait=False, cancel_futures=True)
        if stop is not None and stop.is_set():
            for pr in procs:
                pr.terminate()


def _run_dask(address: str, base: dict[str, Any], runs: list[dict[str, Any]], todo: list[int],
              args: tuple[Any, ...], finish: Callable[..., None], stop: threading.Event | None) -> None:
    from distributed import Client, as_completed

    with Client(address, timeout=30, set_as_default=False) as client:
        window = IN_FLIGHT * max(1, len(client.scheduler_info().get("workers", {})))
        queue = iter(todo)
        futures: dict[Any, int] = {}
        tag = id(runs)

        def submit() -> Any:
            i = next(queue, None)
            if i is None:
                return None
            fut = client.submit(run_one, base, runs[i], *args, key=f"teletune-run-{tag}-{i}", pure=False)
            futures[fut] = i
            return fut

        first = [f for f in (submit() for _ in range(window)) if f is not None]
        it = as_completed(first, loop=client.loop)
        try:
            for fut in it:
                if stop is not None and stop.is_set():
                    break
                finish(futures.pop(fut), fut.result)
                nxt = submit()
                if nxt is not None:
                    it.add(nxt)
        finally:
            client.cancel([f for f in futures if not f.done()])


def columns(spec: BatchSpec, rows: list[dict[str, Any]]) -> tuple[list[str], list[str]]:
    """(the swept parameters, the metrics) of a batch's results table."""
    params: list[str] = []
    for r in spec.expand():
        params += [k for k in r if k not in params]
    fixed = {"index", "status", "reason", "finished_at", *params}
    metrics = [*spec.metrics, *spec.expressions]
    for r in rows:
        metrics += [k for k in r if k not in fixed and k not in metrics]
    return params, metrics


def figures(spec: BatchSpec, rows: list[dict[str, Any]], folder: Path) -> list[Path]:
    """The batch's summary figures (:func:`server.store.figure.batch_pngs`), one PNG per metric."""
    from .store.figure import batch_pngs

    params, metrics = columns(spec, rows)
    return batch_pngs(rows, params, metrics, folder, spec.name, spec.sweep.type)


def write_results(rows: list[dict[str, Any]], folder: Path) -> list[Path]:
    """results.json, results.csv and results.parquet (lists as JSON text in CSV and Parquet)."""
    import pyarrow as pa
    import pyarrow.csv as pacsv
    import pyarrow.parquet as pq

    folder.mkdir(parents=True, exist_ok=True)
    paths = [folder / "results.json", folder / "results.csv", folder / "results.parquet"]
    paths[0].write_text(json.dumps(rows, indent=1))
    cols: list[str] = []
    for r in rows:
        cols += [k for k in r if k not in cols]
    flat = {c: [json.dumps(r.get(c)) if isinstance(r.get(c), list) else r.get(c) for r in rows] for c in cols}
    table = pa.table({c: pa.array(v) for c, v in flat.items()})
    pacsv.write_csv(table, paths[1])
    pq.write_table(table, paths[2])
    return paths


__all__ = ["columns", "figures", "probe_realtime", "realtime_signals", "run_batch",
           "run_one", "run_one_realtime", "write_results"]
