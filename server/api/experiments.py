"""Experiment routes: create, list, describe, run (start, pause, resume, stop, the e-stop),
command (gains, walls, operator, the lease, a fault's reset), and read back (data, figure)."""

from __future__ import annotations

import datetime as dt
from typing import Annotated, Any

from fastapi import APIRouter, Body, Query, Request
from fastapi.responses import Response, StreamingResponse

from ..lab import ANONYMOUS, Conflict, ExperimentRequest, LabError, NotFound, OperatorRequest
from ..store import STATUSES, recording
from . import models as m
from .common import (
    ERRORS,
    Client,
    FiniteSeconds,
    IsoDateTime,
    LabDep,
    Limit,
    Offset,
    binary,
    eid_of,
    links,
)

router = APIRouter(responses=ERRORS)
#: the routes that take an experiment's id (the create route's OpenAPI links)
BY_ID = ["get_experiment", "delete_experiment", "start", "pause", "resume", "release", "stop", "reset_fault", "gains",
         "get_walls", "put_walls", "operator", "data", "figure"]


@router.post("/api/experiments", status_code=201, responses=links("eid", BY_ID), response_model=m.Experiment,
             response_model_exclude_unset=True)
def create(req: ExperimentRequest, lab: LabDep) -> dict[str, Any]:
    """Validate and store a new experiment (status ``created``); nothing runs until start."""
    return lab.create(req)


@router.get("/api/experiments", response_model=m.ExperimentPage, response_model_exclude_unset=True)
def list_experiments(lab: LabDep, status: Annotated[list[str] | None, Query(
                         description=f"any of {', '.join(STATUSES)}")] = None,
                     scenario: Annotated[str | None, Query(max_length=128)] = None,
                     since: IsoDateTime | None = None, until: IsoDateTime | None = None,
                     limit: Limit = 50, offset: Offset = 0) -> dict[str, Any]:
    """A page of experiments, newest first, filtered by status, scenario and creation time."""
    for s in status or []:
        if s not in STATUSES:
            raise LabError(f"status = {s!r}: allowed: {', '.join(STATUSES)}")
    since = since.replace(tzinfo=dt.UTC) if since is not None and since.tzinfo is None else since
    until = until.replace(tzinfo=dt.UTC) if until is not None and until.tzinfo is None else until
    return lab.page(status, scenario, since, until, limit, offset)


@router.get("/api/experiments/{eid}", operation_id="get_experiment", response_model=m.Experiment,
            response_model_exclude_unset=True)
async def get_experiment(eid: str, lab: LabDep) -> dict[str, Any]:
    """Status, progress, gains, metrics, the loop's statistics and faults."""
    # a running experiment is described from memory, on the event loop; the others need
    # the store, in the thread pool
    from starlette.concurrency import run_in_threadpool

    d = lab.describe_live(eid_of(eid))
    return d if d is not None else await run_in_threadpool(lab.describe, eid)


@router.delete("/api/experiments/{eid}", status_code=204, operation_id="delete_experiment", response_class=Response)
def delete_experiment(eid: str, lab: LabDep) -> None:
    """Delete an experiment that is not running, with its recording."""
    lab.delete(eid_of(eid))


@router.post("/api/experiments/{eid}/start", operation_id="start", response_model=m.Experiment,
             response_model_exclude_unset=True)
def start(eid: str, lab: LabDep) -> dict[str, Any]:
    return lab.start(eid_of(eid))


@router.post("/api/experiments/{eid}/pause", operation_id="pause", response_model=m.Experiment,
             response_model_exclude_unset=True)
def pause(eid: str, lab: LabDep, client: Client = ANONYMOUS) -> dict[str, Any]:
    return lab.pause(eid_of(eid), client)


@router.post("/api/experiments/{eid}/resume", operation_id="resume", response_model=m.Experiment,
             response_model_exclude_unset=True)
def resume(eid: str, lab: LabDep, client: Client = ANONYMOUS) -> dict[str, Any]:
    return lab.resume(eid_of(eid), client)


@router.post("/api/experiments/{eid}/lease/release", operation_id="release", response_model=m.LeaseReleased,
             response_model_exclude_unset=True)
def release(eid: str, lab: LabDep, client: Client = ANONYMOUS) -> dict[str, Any]:
    return lab.release(eid_of(eid), client)


@router.post("/api/experiments/{eid}/stop", operation_id="stop", response_model=m.Experiment,
             response_model_exclude_unset=True)
def stop(eid: str, lab: LabDep) -> dict[str, Any]:
    return lab.stop(eid_of(eid))


@router.post("/api/experiments/{eid}/reset_fault", operation_id="reset_fault", response_model=m.ExperimentFault,
             response_model_exclude_unset=True)
def reset_fault(eid: str, lab: LabDep, client: Client = ANONYMOUS) -> dict[str, Any]:
    return lab.reset_fault(eid_of(eid), client)


@router.post("/api/estop", response_model=m.EStop, response_model_exclude_unset=True)
def estop(lab: LabDep) -> dict[str, Any]:
    """Stop every realtime experiment at once."""
    return {"stopped": lab.estop()}


@router.patch("/api/experiments/{eid}/gains", operation_id="gains", response_model=m.GainsApplied,
              response_model_exclude_unset=True)
def gains(request: Request, eid: str, lab: LabDep, body: Annotated[dict[str, Any], Body(
        description="gain name -> value (a number, or a list for a vector gain)", examples=[{"ks": 3.5}])],
          client: Client = ANONYMOUS) -> dict[str, Any]:
    """Change gains live: validated against the law's gain schema, applied by the worker
    (bumpless, through its torque rate limit). 200 with the gains in force, the tick from
    which they apply and ``received_s`` (CLOCK_MONOTONIC, the clock of the recording's
    ``wall`` column) for latency measurements."""
    if not body:
        raise LabError("the body names no gain; give e.g. {\"ks\": 3.5}")
    return {**lab.set_gains(eid_of(eid), body, client), "received_s": request.state.received}


@router.get("/api/experiments/{eid}/walls", operation_id="get_walls", response_model=m.Walls,
            response_model_exclude_unset=True)
def get_walls(eid: str, lab: LabDep) -> dict[str, Any]:
    return lab.walls(eid_of(eid))


@router.put("/api/experiments/{eid}/walls", operation_id="put_walls", response_model=m.WallsApplied,
            response_model_exclude_unset=True)
def put_walls(eid: str, lab: LabDep, body: Annotated[dict[str, Any], Body(
        description='{"walls": {NAME: WALL, ...}}: every wall of the environment; one left out is removed')],
              client: Client = ANONYMOUS) -> dict[str, Any]:
    walls = body.get("walls")
    if not isinstance(walls, dict) or set(body) != {"walls"}:
        raise LabError('the body must be {"walls": {NAME: WALL, ...}}')
    return lab.put_walls(eid_of(eid), walls, client)


@router.post("/api/experiments/{eid}/operator", operation_id="operator", response_model=m.OperatorApplied,
             response_model_exclude_unset=True)
def operator(eid: str, req: OperatorRequest, lab: LabDep, client: Client = ANONYMOUS) -> dict[str, Any]:
    """Move the operator's set point: a teleoperation's virtual-coupling target (the master's
    task frame), or a single arm's task target, which the reference then moves to smoothly
    (in 0.5 s or more: at most 0.25 m/s and 0.5 rad/s on average) and holds."""
    return lab.operator(eid_of(eid), req.target, client)


@router.get("/api/experiments/{eid}/data", operation_id="data", response_class=StreamingResponse,
            responses=binary(*recording.MEDIA_TYPES.values(), description="The recording (MCAP) or an export of it",
                             json=m.DataTable.model_json_schema()))
def data(eid: str, lab: LabDep, format: str = "mcap", signals: Annotated[str | None, Query(max_length=4096)] = None,
         t0: FiniteSeconds | None = None, t1: FiniteSeconds | None = None) -> StreamingResponse:
    """The recording, or an export (``format``: mcap, csv, mat, parquet, json) of the
    ``signals`` given (comma-separated; default all) between ``t0`` and ``t1`` [s]."""
    if format not in recording.FORMATS:
        raise LabError(f"format = {format!r}: allowed: {', '.join(recording.FORMATS)}")
    sig = [s for s in (signals or "").split(",") if s] or None
    stream = lab.data(eid_of(eid), format, sig, t0, t1)
    return StreamingResponse(stream, media_type=recording.MEDIA_TYPES[format],
                             headers={"Content-Disposition": f'attachment; filename="{eid}.{format}"'})


@router.get("/api/experiments/{eid}/figure.png", response_class=Response, operation_id="figure",
            responses=binary("image/png"))
def figure(eid: str, lab: LabDep) -> Response:
    """A summary figure of a finished experiment (task or coordination error, torques,
    missed ticks), drawn from its recording once and kept beside it."""
    d = lab.describe(eid_of(eid))
    if d["status"] in ("created", "running", "paused"):
        raise Conflict(f"experiment {eid} is {d['status']}; its figure is drawn once it has ended")
    folder = lab.folder(eid)
    png = folder / "summary.png"
    if not png.exists():
        from ..store.figure import summary_png

        rec = folder / "recording.mcap"
        if not rec.exists() or recording.file_size(rec) == 0:
            raise NotFound(f"experiment {eid} has no recording")
        try:
            summary_png(rec, png.with_suffix(".tmp.png"), f"{d['scenario_id']} ({eid}, {d['status']})")
        except recording.RecordingError as exc:
            raise NotFound(str(exc)) from None
        png.with_suffix(".tmp.png").replace(png)
    return Response(png.read_bytes(), media_type="image/png")
