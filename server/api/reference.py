"""Reference routes: health, the 3D dashboard's state, the robots and the laws."""

from __future__ import annotations

from typing import Annotated, Any

from fastapi import APIRouter, Query, Request
from fastapi.responses import HTMLResponse

from ..lab import LabError, NotFound
from . import models as m
from .common import ERRORS, LabDep, clean, version

router = APIRouter(responses=ERRORS)


@router.get("/api/health", response_model=m.Health, response_model_exclude_unset=True)
async def health(request: Request, lab: LabDep) -> dict[str, Any]:
    """``kernels``: the background compilation of ``teletune serve --precompile`` (done and
    total units, the last one, finished, error), or null without it."""
    st = request.app.state
    return {"status": "ok", "version": version(), "viser_url": st.viser_url, "devices": ["sim", "omni"],
            "store": lab.store.engine.dialect.name, "schema_version": lab.store.version,
            "kernels": st.kernels() if st.kernels is not None else None}


@router.get("/api/dashboard", response_model=m.DashboardStats, response_model_exclude_unset=True)
def dashboard_stats(request: Request, since_s: Annotated[float | None, Query(
        allow_inf_nan=False, ge=0, le=1e12, description="only frames sent since this CLOCK_MONOTONIC time [s]")] = None
                    ) -> dict[str, Any]:
    """The 3D dashboard's URL, connected clients (what each shows) and the telemetry-to-scene
    latency of its frames."""
    dashboard = request.app.state.dashboard
    if dashboard is None:
        raise NotFound("this server runs without the 3D dashboard (started with --no-dashboard)")
    return clean(dict(dashboard.stats(since_s)))  # type: ignore[no-any-return]


@router.get("/", include_in_schema=False)
def landing() -> HTMLResponse:
    from importlib import resources

    return HTMLResponse((resources.files("web") / "index.html").read_text(encoding="utf-8"))


@router.get("/api/robots", response_model=list[m.Robot], response_model_exclude_unset=True)
def robots() -> list[dict[str, Any]]:
    """Every robot model: joints, task, parameters and limits; ``urdf:PATH`` for a URDF file."""
    from robots import describe_all

    # over REST: a file the server may open, inside its data directory
    return describe_all(urdf="a URDF file in the server's data directory, through pinocchio")


@router.get("/api/controllers", response_model=list[m.Controller], response_model_exclude_unset=True)
def controllers(robot: str | None = None) -> list[dict[str, Any]]:
    """Every law: its gains (JSON Schema; sizes resolved for ``robot`` when given), its
    stability conditions and its options."""
    from controllers import LAWS
    from robots import RobotError, available_robots, get_robot

    bot = None
    if robot is not None:
        if robot not in available_robots() or robot.startswith("urdf:"):
            raise LabError(f"robot = {robot!r}: allowed: {', '.join(r for r in available_robots() if r != 'urdf:PATH')}")
        try:
            bot = get_robot(robot)
        except RobotError as exc:
            raise LabError(str(exc)) from None
    out = []
    for name, cls in LAWS.items():
        props = {}
        for s in cls.gain_specs:
            num = {"type": "number", "minimum": s.lo, "maximum": s.hi}
            size = s.size
            if bot is not None:
                size = s.resolve(bot)  # "n", "m", "p", "pk" of this robot
            props[s.name] = {
                "description": s.description, "x-unit": s.unit, "x-equation": s.equation, "x-size": size,
                "x-log-scale": s.log_scale, "default": list(s.default) if isinstance(s.default, list | tuple) else s.default,
                "anyOf": [num, {"type": "array", "items": num, **({"minItems": size, "maxItems": size}
                                                                   if isinstance(size, int) else {})}],
            }
        out.append({
            "name": name, "summary": cls.summary,
            "gains": {"type": "object", "additionalProperties": False, "properties": props},
            "conditions": [{"equation": eq, "text": text} for eq, text in cls.conditions],
            "options": cls.Options.model_json_schema(),
            "subtasks": list(cls.subtask_count),
        })
    return out
