"""Running a batch (:class:`scenarios.batch.BatchSpec`) offline on a local process pool.

Each run is :func:`scenarios.run.run` of the base scenario with the run's overrides, in a
worker process (spawned: numba and threads do not survive a fork). A run that fails (its
simulation diverges or stops on a non-finite state, or it raises) is recorded as failed with
its reason, and the batch goes on. Rows come back as each run finishes (``on_row``, e.g. to
store them); :func:`write_results` writes the table as CSV, JSON and Parquet.

Not yet here (issue 15): the REST routes and the store, resuming after a restart, Dask
distributed, stop rules, metric expressions over the recorded signals, plant-parameter sweeps
with the law on its nominal model, and the summary figures.
"""

from __future__ import annotations

import json
import math
import multiprocessing as mp
from collections.abc import Callable
from concurrent.futures import ProcessPoolExecutor, as_completed
from pathlib import Path
from typing import Any

from scenarios.batch import BatchSpec


def run_one(base: dict[str, Any], overrides: dict[str, Any], metrics: tuple[str, ...]) -> dict[str, Any]:
    """One run in a worker: status (finished | failed), reason and the metrics."""
    import scenarios
    from scenarios.run import run

    try:
        out = run(scenarios.with_overrides(scenarios.parse(base), overrides))
    except Exception as exc:  # a run that raises is a failed run, not a failed batch
        return {"status": "failed", "reason": f"{type(exc).__name__}: {exc}", "metrics": {}}
    s = out.summary
    keys = metrics or tuple(k for k, v in s.items() if isinstance(v, int | float | type(None)) and not isinstance(v, bool))
    values = {k: s.get(k) for k in keys}
    reason = out.failed
    bad = [k for k, v in values.items() if isinstance(v, float) and not math.isfinite(v)]
    if reason is None and bad:
        reason = f"non-finite metrics: {', '.join(bad)}"
    return {"status": "failed" if reason else "finished", "reason": reason, "metrics": values}


def run_batch(spec: BatchSpec, workers: int | None = None, progress: Callable[[int, int], None] | None = None,
              on_row: Callable[[dict[str, Any]], None] | None = None) -> list[dict[str, Any]]:
    """Every run of ``spec`` on ``workers`` processes (default: the CPU count); the rows in run
    order: ``index``, the run's parameters by path, ``status``, ``reason``, the metrics."""
    runs = spec.runs()
    base = spec.base().model_dump(mode="json")
    rows: list[dict[str, Any] | None] = [None] * len(runs)
    done = 0
    with ProcessPoolExecutor(max_workers=workers, mp_context=mp.get_context("spawn")) as ex:
        futures = {ex.submit(run_one, base, r, spec.metrics): i for i, r in enumerate(runs)}
        for fut in as_completed(futures):
            i = futures[fut]
            try:
                res = fut.result()
            except Exception as exc:  # the worker process died
                res = {"status": "failed", "reason": f"worker: {type(exc).__name__}: {exc}", "metrics": {}}
            row = {"index": i, **runs[i], "status": res["status"], "reason": res["reason"], **res["metrics"]}
            rows[i] = row
            done += 1
            if on_row is not None:
                on_row(row)
            if progress is not None:
                progress(done, len(runs))
    return [r for r in rows if r is not None]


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


__all__ = ["run_batch", "run_one", "write_results"]
