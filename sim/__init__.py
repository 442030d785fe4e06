"""The closed-loop simulator: plant and law integrated together (see ``sim.simulator``).

The names below load their module on first use (PEP 562): ``import sim.environment`` (the wall
models a scenario validates against) loads no robot model and no kernel.
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from .errors import SetupError
    from .integrators import ORDER, TABLEAUX, integrate, rk_step
    from .plant import HardStops, Plant
    from .result import SimResult
    from .simulator import SimOptions, SimulationError, simulate, steps_for

_HOME = {
    "ORDER": "integrators", "TABLEAUX": "integrators", "integrate": "integrators", "rk_step": "integrators",
    "HardStops": "plant", "Plant": "plant", "SimResult": "result",
    "SetupError": "errors", "SimOptions": "simulator", "SimulationError": "simulator", "simulate": "simulator", "steps_for": "simulator",
}


def __getattr__(name: str) -> Any:
    if name in _HOME:
        value = globals()[name] = getattr(importlib.import_module(f".{_HOME[name]}", __name__), name)
        return value
    raise AttributeError(f"module 'sim' has no attribute {name!r}")


__all__ = [
    "ORDER", "TABLEAUX", "HardStops", "Plant", "SetupError", "SimOptions", "SimResult", "SimulationError",
    "integrate", "rk_step", "simulate", "steps_for",
]
