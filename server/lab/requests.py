"""What a client sends the service: a new experiment, an operator target."""

from __future__ import annotations

from typing import Annotated, Any, Literal

import pydantic
from pydantic import ConfigDict, Field

from ..realtime.spec import DeviceName

EXPERIMENT_ID = r"^[0-9a-f]{12}$"
#: the client of a command that names none (the X-Teletune-Client header)
ANONYMOUS = "anonymous"

Finite = Annotated[float, Field(allow_inf_nan=False)]


class ExperimentRequest(pydantic.BaseModel):
    """``POST /api/experiments``: what to run and how."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    scenario: str | dict[str, Any] = Field(description="a scenario id (built-in or stored) or a full scenario model")
    overrides: dict[str, Any] = Field(default_factory=dict, description='{"gains.Kr": 5, ...}: the --set logic')
    mode: Literal["simulate", "realtime"] = "simulate"
    duration_s: Annotated[float, Field(gt=0, le=7 * 86400, allow_inf_nan=False)] | None = Field(
        None, description="[s]; default: the scenario's (realtime: until stopped when the scenario has none)")
    device: DeviceName = Field("sim", description="'sim', 'omni', 'omni:NAME', or 'omni:MASTER,SLAVE' (teleoperation)")
    rate_hz: Annotated[float, Field(gt=0, le=20000, allow_inf_nan=False)] | None = Field(
        None, description="[Hz]; realtime: the loop rate (default 1000); simulate: the sampled law's rate")


class OperatorRequest(pydantic.BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)
    target: tuple[Finite, ...] = Field(min_length=1, description="a teleoperation: the coupling's set point [m], the master's task frame; a single arm: the task's target (m coordinates: a position [m], and for a pose task the rotation vector [rad] relative to the home orientation), reached along a smooth move")


__all__ = ["ANONYMOUS", "EXPERIMENT_ID", "ExperimentRequest", "Finite", "OperatorRequest"]
