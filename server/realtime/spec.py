"""What the realtime worker runs (:class:`ExperimentSpec`) and how the server runs it
(:class:`WorkerConfig`).

An :class:`ExperimentSpec` carries the resolved scenario model, not a file name: the worker
builds exactly what the parent validated. It may be given a built-in scenario id and
``overrides`` (``{"gains.Kr": 5}``); they are resolved when the spec is validated, never in the
worker. A path to a file is not accepted here: a client must not make the server read
files (the command line loads a user's file itself and passes the model).

:class:`WorkerConfig` holds what only the server decides: ``law_wrapper`` imports code and
``libhd`` loads a shared library, so neither is ever part of what a client sends.
"""

from __future__ import annotations

from typing import Annotated, Any

from pydantic import AfterValidator, BaseModel, ConfigDict, Field, model_validator

import scenarios
from scenarios.models import Scenario

MISS_RUN_LIMIT = 20


class SpecError(ValueError):
    """A run the server cannot take as asked (its recording would not fit on the disk...):
    names the field, the value and what is allowed."""


def device_names(device: str) -> list[str | None] | None:
    """The OpenHaptics device names a ``device`` string opens: None for ``sim``; ``[None]`` for
    ``omni`` (the default device); ``["Left"]`` for ``omni:Left``; ``["Left", "Right"]`` for
    ``omni:Left,Right`` (a teleoperation scenario's master and slave on two Omnis)."""
    if device == "sim":
        return None
    if device == "omni":
        return [None]
    return list(device.split(":", 1)[1].split(","))


def _check_device(v: str) -> str:
    import re

    if not re.fullmatch(r"sim|omni(:[A-Za-z0-9 _.-]{1,64}(,[A-Za-z0-9 _.-]{1,64})?)?", v):
        raise ValueError(f"device = {v!r}; allowed: 'sim', 'omni' (the default Omni), 'omni:NAME' (one by its "
                         "OpenHaptics name), 'omni:MASTER,SLAVE' (two Omnis, a teleoperation scenario)")
    names = device_names(v)
    if names is not None and len(names) == 2 and names[0] == names[1]:
        raise ValueError(f"device = {v!r}: the master and the slave must be two devices (two names)")
    return v


#: ``sim``, ``omni``, ``omni:NAME`` or ``omni:MASTER,SLAVE`` (see :func:`device_names`)
DeviceName = Annotated[str, AfterValidator(_check_device)]


def device_units(device: str) -> set[str]:
    """The hardware a ``device`` string holds (two sessions conflict when these intersect)."""
    names = device_names(device)
    return {"sim"} if names is None else {f"omni:{n or 'default'}" for n in names}


class ExperimentSpec(BaseModel):
    """One experiment in the worker (all validated; errors name the field and the value)."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    scenario: Scenario
    device: DeviceName = "sim"
    rate: float = Field(1000.0, gt=0, le=20000, allow_inf_nan=False, description="loop rate [Hz]")
    duration: float | None = Field(None, gt=0, allow_inf_nan=False, description="[s]; None: until stopped")
    heartbeat_timeout: float | None = Field(None, gt=0, allow_inf_nan=False, description="[s]")
    torque_rate: float | None = Field(None, gt=0, allow_inf_nan=False,
                                      description="torque rate limit [N m/s]; default: full range in 20 ms")
    force_limit: bool | None = Field(None, description="the Omni's end-effector force limit (3.3 N peak, 0.88 N "
                                     "continuous); None: on for the real device, off for a simulated Omni")
    realtime: bool = Field(True, description="ask for SCHED_FIFO, a CPU and a small timer slack")
    telemetry_capacity: int = Field(1 << 16, ge=1024, le=1 << 24)
    stop_on_missed: bool | None = Field(None, description="more missed ticks in a row than miss_run_limit: a fault "
                                        "and a safe stop (True), or a reported stall and the run goes on (False); "
                                        "None: stop on the Omni, go on on the simulator")
    miss_run_limit: int = Field(MISS_RUN_LIMIT, ge=1, le=100000,
                                description="more missed ticks in a row than this: fault and safe stop")
    compiled_loop: bool = Field(True, description="run the whole loop compiled where the experiment has a compiled "
                                "tick (False: the Python loop around it; for comparison and debugging)")

    @property
    def stops_on_missed(self) -> bool:
        """Whether a run of missed ticks over the limit stops the run. On the Omni it must: the
        device's torque was held for the whole stall. On the simulator nothing physical is at
        risk (the plant integrates the stall's span with the held torque), so by default the
        stall is reported (a :class:`server.realtime.messages.Stall` event) and the session goes on."""
        return self.device != "sim" if self.stop_on_missed is None else self.stop_on_missed

    @model_validator(mode="before")
    @classmethod
    def _resolve_scenario(cls, data: Any) -> Any:
        """A built-in id becomes its model; ``overrides`` are applied to it and dropped."""
        if not isinstance(data, dict):
            return data
        data = dict(data)
        sc, overrides = data.get("scenario"), data.pop("overrides", None)
        if isinstance(sc, str):
            if sc not in scenarios.available():
                raise ValueError(f"scenario = {sc!r}: not a built-in scenario id; built-in: {', '.join(scenarios.available())}"
                                 " (pass a user's scenario as a model)")
            sc = scenarios.load(sc)
        elif isinstance(sc, dict):
            sc = scenarios.parse(sc)
        if overrides:
            sc = scenarios.with_overrides(sc, overrides)
        data["scenario"] = sc
        plant = getattr(sc, "plant", None)
        on_device = getattr(plant, "master", plant)  # the arm a real device replaces: the arm, or the master
        if data.get("device", "sim") != "sim" and on_device is not None and not on_device.nominal:
            where = "scenario.plant.master" if on_device is not plant else "scenario.plant"
            raise ValueError(f"{where} = {on_device.model_dump()}: a changed plant is for the simulator; "
                             f"device = {data['device']!r} is a real arm (drop it, or use device 'sim')")
        device = data.get("device", "sim")
        names = device_names(device) if isinstance(device, str) and device.startswith("omni") else None
        if names is not None and len(names) == 2:
            _check_two_omnis(sc, device)
        return data


class WorkerConfig(BaseModel):
    """Server-side settings of a worker: never taken from a client."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    law_wrapper: str | None = Field(None, description="MODULE:FUNCTION taking and returning the law (plugins, tests)")
    libhd: str | None = Field(None, description="path of libHD.so (default $TELETUNE_LIBHD, then the system's)")


__all__ = ["MISS_RUN_LIMIT", "ExperimentSpec", "SpecError", "WorkerConfig", "device_names"]


def _check_two_omnis(sc: Any, device: str) -> None:
    """Two real arms: a teleoperation scenario, no changed slave plant, no simulated walls
    around the slave (its environment is the real one)."""
    if getattr(sc, "kind", "arm") != "teleop":
        raise ValueError(f"device = {device!r}: two devices are for a teleoperation scenario (master and slave); "
                         f"{sc.id!r} is one arm")
    master = device.split(":", 1)[1].split(",")[0]
    if not sc.plant.slave.nominal:
        raise ValueError(f"scenario.plant.slave = {sc.plant.slave.model_dump()}: the slave is a real arm on "
                         f"device = {device!r} (drop it, or simulate the slave: device 'omni:{master}')")
    slave_walls = [w.name or f"walls[{i}]" for i, w in enumerate(sc.walls) if w.arm == "slave"]
    if slave_walls:
        raise ValueError(f"scenario.walls ({', '.join(slave_walls)}): walls around the slave act on a simulated slave; "
                         f"on device = {device!r} the slave's environment is the real one (drop them)")
