"""Scenario routes: the built-in and stored scenarios, and adding one."""

from __future__ import annotations

from typing import Annotated, Any

from fastapi import APIRouter, Body

import scenarios

from . import models as m
from .common import ERRORS, LabDep, links

router = APIRouter(responses=ERRORS)


@router.get("/api/scenarios", response_model=list[m.ScenarioRow])
def list_scenarios(lab: LabDep) -> list[dict[str, Any]]:
    """The built-in scenarios, then the stored ones."""
    rows = [row(scenarios.load(sid), "built-in") for sid in scenarios.available()]
    for sid in lab.store.scenario_ids():
        body = lab.store.get_scenario(sid)
        try:
            rows.append(row(scenarios.parse(body or {}), "stored"))
        except scenarios.ScenarioError:
            continue
    return rows


@router.get("/api/scenarios/{sid}", operation_id="get_scenario", response_model=scenarios.Scenario)
def get_scenario(sid: str, lab: LabDep) -> dict[str, Any]:
    """The full scenario model (built-in or stored)."""
    return lab.scenario(sid).model_dump(mode="json")


@router.post("/api/scenarios", status_code=201, responses=links("sid", ["get_scenario"]),
             response_model=scenarios.Scenario)
def post_scenario(lab: LabDep, body: Annotated[dict[str, Any], Body(
        description="a scenario model (as GET /api/scenarios/{sid} gives); its id must be new")]) -> dict[str, Any]:
    """Validate and store a scenario (422 naming the field, the value and what is allowed)."""
    return lab.add_scenario(body).model_dump(mode="json")


def row(sc: Any, source: str) -> dict[str, Any]:
    """A scenario's row in the listing."""
    robot = sc.robot if sc.kind == "arm" else f"{sc.master}->{sc.slave}"
    law = sc.law.type if hasattr(sc.law, "type") else str(sc.law)
    return {"id": sc.id, "title": sc.title, "thesis": sc.thesis, "kind": sc.kind, "robot": robot, "law": law,
            "duration": sc.duration, "source": source}
