"""The REST API's response models: what every 2xx answer holds, so the OpenAPI document
(``/openapi.json``) gives a schema for each and clients, the fuzzer and the docs know it.

The routes return what :class:`server.lab.Lab` and :class:`server.lab.batches.BatchManager` give
(plain JSON-ready dicts, which the dashboard uses too); FastAPI checks them against these
models and answers with exactly the keys given (``response_model_exclude_unset``), so a field
the service leaves out is not sent as null. The models forbid unknown keys: a field added to a
service's answer and not here is a server error in the suite (the API tests and the fuzzer),
not a field silently dropped. Field names are the API's, kept stable for scripts.
"""

from __future__ import annotations

from typing import Annotated, Any, Literal

from pydantic import BaseModel, ConfigDict, Field

#: an ISO 8601 date-time as the store writes it (``datetime.isoformat``, UTC offset given)
Timestamp = Annotated[str, Field(json_schema_extra={"format": "date-time"})]


class Out(BaseModel):
    """A response body: every key declared (unknown ones are a server error)."""

    model_config = ConfigDict(extra="forbid")


class ErrorDetail(BaseModel):
    """What went wrong: ``message`` names the field, the value and what is allowed; a 422 of
    the request's shape adds ``errors`` (pydantic's list), some errors add their numbers."""

    model_config = ConfigDict(extra="allow")
    message: str


class ErrorBody(BaseModel):
    """Every error: ``{"detail": {"message": ..., ...}}``."""

    model_config = ConfigDict(extra="forbid")
    detail: ErrorDetail


# -- reference ---------------------------------------------------------------------------------
class Kernels(Out):
    """The background compilation of ``teletune serve --precompile``."""

    running: bool
    done: int = Field(description="units compiled or loaded so far")
    total: int | None = Field(description="units to compile (null until known)")
    last: str | None = Field(description="the unit finished last")
    finished: bool
    error: str | None
    elapsed_s: float | None = Field(None, description="[s] since the compilation started")
    seconds: float | None = Field(None, description="[s] the whole compilation took, once finished")


class Health(Out):
    status: Literal["ok"]
    version: str
    viser_url: str | None = Field(description="the 3D dashboard's URL (null without it)")
    devices: list[str]
    store: str = Field(description="the database's dialect: sqlite or postgresql")
    schema_version: str
    kernels: Kernels | None


class Camera(Out):
    position: list[float]
    look_at: list[float]
    up: list[float]
    fov: float = Field(description="[rad]")


class ClientView(Out):
    """What one browser tab of the 3D dashboard shows."""

    client: str
    experiment: str | None
    mode: Literal["live", "replay"]
    t: float | None = Field(description="[s] the drawn sample's time")
    q: list[float] | None = Field(description="[rad] the drawn joints")
    x: list[float] | None = Field(description="the drawn task coordinates")
    operator_target: list[float] | None
    gains_applied_tick: int | None
    gains_applied_monotonic_s: float | None
    gains_received_monotonic_s: float | None
    read_only: bool
    sliders: list[str]
    camera: Camera
    operator: list[float] | None = Field(description="[m] the operator's handle, in the scene")
    operator_wxyz: list[float] | None = Field(description="the operator's handle's orientation (w, x, y, z)")
    operator_turns: bool = Field(description="whether the handle turns (a pose task's 6-DOF target)")
    walls: dict[str, list[float]]
    meshes: dict[str, int] = Field(description="per arm drawn with its visual meshes, how many mesh nodes")
    mesh_faces: dict[str, int] = Field(description="per arm drawn with its visual meshes, how many faces they have")
    frames: dict[str, list[float]] = Field(
        description="a pose task's drawn frames (task_frame, desired_frame): position [m] and (w, x, y, z)")


class DashboardStats(Out):
    url: str
    clients: int
    frames: int
    views: list[ClientView]
    latency_p50_ms: float | None = Field(description="[ms] telemetry-to-scene latency, median")
    latency_p95_ms: float | None = Field(description="[ms] telemetry-to-scene latency, 95th percentile")


class Robot(Out):
    """A robot model; the ``urdf:PATH`` row has only its name and description."""

    name: str
    description: str
    n: int | None = Field(None, description="joints")
    m: int | None = Field(None, description="task coordinates")
    joints: list[str] | None = None
    task: list[str] | None = None
    phi: dict[str, float] | None = Field(None, description="dynamic parameters (SI units)")
    phi_kin: dict[str, float] | None = Field(None, description="kinematic parameters [m]")
    q_min: list[float] | None = Field(None, description="[rad]")
    q_max: list[float] | None = Field(None, description="[rad]")
    tau_max: list[float] | None = Field(None, description="[N m]")
    compiled: bool | None = Field(None, description="whether its compiled kernels are used")


class Condition(Out):
    equation: str
    text: str


class Controller(Out):
    name: str
    summary: str
    gains: dict[str, Any] = Field(description="the gain schema (JSON Schema of an object)")
    conditions: list[Condition]
    options: dict[str, Any] = Field(description="the law's options (JSON Schema)")
    subtasks: list[int] = Field(description="how many sub-tasks the law takes")


class ScenarioRow(Out):
    id: str
    title: str
    thesis: str
    kind: Literal["arm", "teleop"]
    robot: str
    law: str
    duration: float | None = Field(description="[s]")
    source: Literal["built-in", "stored"]


# -- experiments -------------------------------------------------------------------------------
class Lease(Out):
    holder: str
    expires_in_s: float


class ExperimentSummary(Out):
    """An experiment in a listing."""

    id: str
    scenario_id: str
    kind: Literal["arm", "teleop"]
    mode: Literal["simulate", "realtime"]
    device: str
    rate_hz: float = Field(description="[Hz]")
    duration_s: float | None = Field(description="[s]")
    status: Literal["created", "running", "paused", "finished", "stopped", "failed"]
    reason: str | None
    progress: float = Field(description="0 to 1")
    created_at: Timestamp
    started_at: Timestamp | None
    ended_at: Timestamp | None
    metrics: dict[str, Any]
    faults: list[Any]
    recording: str | None = Field(description="the recording's path on the server")
    recording_bytes: int
    recording_error: str | None


class Experiment(ExperimentSummary):
    """One experiment (``GET /api/experiments/{eid}``)."""

    gains: dict[str, Any]
    loop: dict[str, Any] = Field(description="the realtime loop's statistics")
    overrides: dict[str, Any]
    lease: Lease | None
    links: dict[str, str]


class ExperimentFault(Experiment):
    """The experiment after a fault was reset, and the tick from which the reset applies."""

    applied_tick: int | None


class ExperimentPage(Out):
    items: list[ExperimentSummary]
    total: int
    limit: int
    offset: int


class GainsApplied(Out):
    gains: dict[str, Any] = Field(description="every gain in force")
    applied_tick: int | None = Field(description="the worker's tick from which they apply")
    clock_t0_s: float | None = Field(description="[s] CLOCK_MONOTONIC at tick 0")
    received_s: float = Field(description="[s] CLOCK_MONOTONIC when the request was received")


class Walls(Out):
    walls: dict[str, dict[str, Any]]


class WallsApplied(Walls):
    applied_tick: int | None


class OperatorApplied(Out):
    target: list[float] = Field(description="the coupling's set point [m] or the arm's task target")
    applied_tick: int | None


class LeaseReleased(Out):
    lease: None


class EStop(Out):
    stopped: list[str] = Field(description="the ids of the experiments stopped")


class DataTable(Out):
    """``GET /api/experiments/{eid}/data?format=json``: the signals' columns and one row per
    sample (null where a value is not finite)."""

    columns: list[str]
    rows: list[list[float | None]]


# -- batches -----------------------------------------------------------------------------------
class Batch(Out):
    id: str
    name: str
    status: Literal["created", "running", "finished", "cancelled", "failed"]
    reason: str | None
    spec: dict[str, Any] = Field(description="the batch as submitted (see POST /api/batches)")
    total: int
    created_at: Timestamp
    started_at: Timestamp | None
    ended_at: Timestamp | None
    done: int
    failed: int
    eta_s: float | None = Field(description="[s] the estimate of the time left")
    progress: float = Field(description="0 to 1")
    results: list[dict[str, Any]] | None = Field(None, description="one row per run finished (GET of one batch)")
    links: dict[str, str]
    figures: dict[str, str]


class BatchPage(Out):
    items: list[Batch]
    total: int
    limit: int
    offset: int


__all__ = [
    "Batch",
    "BatchPage",
    "Camera",
    "ClientView",
    "Condition",
    "Controller",
    "DashboardStats",
    "DataTable",
    "EStop",
    "ErrorBody",
    "ErrorDetail",
    "Experiment",
    "ExperimentFault",
    "ExperimentPage",
    "ExperimentSummary",
    "GainsApplied",
    "Health",
    "Kernels",
    "Lease",
    "LeaseReleased",
    "OperatorApplied",
    "Out",
    "Robot",
    "ScenarioRow",
    "Timestamp",
    "Walls",
    "WallsApplied",
]
