"""Batch routes: submit a batch of runs, follow it, cancel it, its figures and results. The
engines that run it live in :mod:`server.batches`; these routes only call its manager
(:mod:`server.lab.batches`)."""

from __future__ import annotations

from typing import Any

from fastapi import APIRouter, Query
from fastapi.responses import JSONResponse, Response

from scenarios import ScenarioError
from scenarios.batch import BatchSpec

from .. import store as _store
from ..lab import BadRequest, Conflict, NotFound
from . import models as m
from .common import ERRORS, LabDep, Limit, Offset, binary, links

router = APIRouter(responses=ERRORS)
#: a results row: index, the swept parameters, status, reason, the metrics, finished_at
_RESULTS = {"type": "array", "items": {"type": "object"}}


def _batch(fn: Any, *args: Any) -> Any:
    from ..lab.batches import NotRunning

    try:
        return fn(*args)
    except _store.NotFound as exc:
        raise NotFound(str(exc)) from None
    except NotRunning as exc:
        raise Conflict(str(exc)) from None


@router.post("/api/batches", status_code=201, responses=links("bid", ["get_batch", "cancel_batch", "batch_figure",
                                                                       "batch_results"]),
             response_model=m.Batch, response_model_exclude_unset=True)
def create_batch(spec: BatchSpec, lab: LabDep) -> dict[str, Any]:
    """Validate every run of the batch (a bad one is refused, naming the run, the path and
    the value; nothing is stored), store it and start it on the local process pool."""
    try:
        return lab.batches.submit(spec)
    except ScenarioError as exc:
        raise BadRequest(str(exc)) from None


@router.get("/api/batches", response_model=m.BatchPage, response_model_exclude_unset=True)
def list_batches(lab: LabDep, limit: Limit = 50, offset: Offset = 0) -> dict[str, Any]:
    """A page of batches, newest first (without their results)."""
    rows, total = lab.store.batches(limit, offset)
    return {"items": [lab.batches.describe(r.id, results=False) for r in rows], "total": total,
            "limit": limit, "offset": offset}


@router.get("/api/batches/{bid}", operation_id="get_batch", response_model=m.Batch, response_model_exclude_unset=True)
def get_batch(bid: str, lab: LabDep) -> dict[str, Any]:
    """Status, done/total, failed, ETA and the results so far."""
    return _batch(lab.batches.describe, bid)  # type: ignore[no-any-return]


@router.post("/api/batches/{bid}/cancel", operation_id="cancel_batch", response_model=m.Batch,
             response_model_exclude_unset=True)
def cancel_batch(bid: str, lab: LabDep) -> dict[str, Any]:
    """Cancel a running batch: the runs under way end, those finished are kept."""
    return _batch(lab.batches.cancel, bid)  # type: ignore[no-any-return]


@router.get("/api/batches/{bid}/figures/{metric}.png", response_class=Response, operation_id="batch_figure",
            responses=binary("image/png"))
def batch_figure(bid: str, metric: str, lab: LabDep) -> Response:
    """A summary figure of one metric over the runs so far: against the swept parameter, a
    heat map for a 2-D grid, a histogram for random samples (redrawn until the batch ends)."""
    from ..batches import figures

    row = _batch(lab.store.batch, bid)
    rows = [r.row() for r in lab.store.runs(bid)]
    folder = lab.data_dir / "batches" / bid / "figures"
    png = folder / f"{metric}.png"
    if row.status == "running" or not png.exists():
        drawn = figures(BatchSpec.model_validate(row.spec), rows, folder)
        if png not in drawn:
            raise NotFound(f"batch {bid} has no figure of {metric!r}; it has: "
                           f"{', '.join(p.stem for p in drawn) or 'none yet'}")
    return Response(png.read_bytes(), media_type="image/png")


@router.get("/api/batches/{bid}/results", response_class=Response, operation_id="batch_results",
            responses=binary("application/json", "text/csv", "application/vnd.apache.parquet", json=_RESULTS))
def batch_results(bid: str, lab: LabDep, format: str = Query("json", description="csv, parquet or json")) -> Response:
    """One row per run finished so far: its parameters, status, reason and metrics."""
    if format not in ("csv", "parquet", "json"):
        raise BadRequest(f"format = {format!r}: allowed: csv, parquet, json")
    rows = _batch(lambda: [r.row() for r in lab.store.runs(lab.store.batch(bid).id)])
    if format == "json":
        return JSONResponse(rows)
    import tempfile
    from pathlib import Path

    from ..batches import write_results

    with tempfile.TemporaryDirectory() as tmp:
        paths = write_results(rows, Path(tmp))
        body = (paths[1] if format == "csv" else paths[2]).read_bytes()
    media = "text/csv" if format == "csv" else "application/vnd.apache.parquet"
    return Response(body, media_type=media, headers={"Content-Disposition": f'attachment; filename="{bid}.{format}"'})
