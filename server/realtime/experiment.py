"""Building an experiment for the realtime worker from its spec.

:func:`build` turns an :class:`server.realtime.spec.ExperimentSpec` (the validated scenario model, the
device, the rate, the duration) and the server's :class:`server.realtime.spec.WorkerConfig` into an
:class:`server.realtime.arm_experiment.ArmExperiment` (a single-arm law and its trajectory) or a
:class:`server.realtime.teleop_experiment.TeleopExperiment` (Chapters 7-8). :func:`probe` builds one on
simulated devices for the parent's checks.
"""

from __future__ import annotations

from typing import Any

import scenarios
from scenarios import ArmSetup, TeleopSetup

from .arm_experiment import ArmExperiment
from .experiment_base import FAULT_BITS, ExperimentBase
from .spec import MISS_RUN_LIMIT, ExperimentSpec, WorkerConfig
from .teleop_experiment import TeleopExperiment


def build(spec: ExperimentSpec, config: WorkerConfig | None = None) -> ExperimentBase:
    """Build the experiment of ``spec`` (its scenario model, the device) with the server's
    ``config`` (a law wrapper, the libHD path)."""
    config = config or WorkerConfig()
    built = scenarios.build(spec.scenario)
    if config.law_wrapper:
        built = wrap_law(built, config.law_wrapper)
    if isinstance(built, TeleopSetup):
        return TeleopExperiment(spec, built, config)
    return ArmExperiment(spec, built, config)


def probe(spec: ExperimentSpec, config: WorkerConfig | None = None) -> dict[str, Any]:
    """Width, columns, law and kind of ``spec``'s experiment, built on simulated devices (no
    hardware is opened): the parent's check before it starts a worker."""
    exp = build(spec.model_copy(update={"device": "sim"}), config)
    out = {"width": exp.width, "columns": exp.names(), "layout": exp.layout, "law": exp.law, "kind": exp.kind}
    exp.close()
    return out


def wrap_law(built: ArmSetup | TeleopSetup, target: str) -> ArmSetup | TeleopSetup:
    """The setup with its law replaced by ``FUNCTION(law)`` of ``MODULE:FUNCTION``."""
    import importlib

    mod, _, fn = target.partition(":")
    if not mod or not fn:
        raise ValueError(f"law_wrapper = {target!r}: expected MODULE:FUNCTION")
    return built.with_law(getattr(importlib.import_module(mod), fn)(built.law))


__all__ = ["FAULT_BITS", "MISS_RUN_LIMIT", "ArmExperiment", "ExperimentBase", "ExperimentSpec", "TeleopExperiment",
           "WorkerConfig", "build", "probe", "wrap_law"]

