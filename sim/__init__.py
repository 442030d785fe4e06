"""The closed-loop simulator: plant and law integrated together (see ``sim.simulator``)."""

from .integrators import ORDER, TABLEAUX, integrate, rk_step
from .plant import HardStops, Plant
from .result import SimResult
from .simulator import SimOptions, SimulationError, simulate, steps_for

__all__ = [
    "ORDER", "TABLEAUX", "HardStops", "Plant", "SimOptions", "SimResult", "SimulationError",
    "integrate", "rk_step", "simulate", "steps_for",
]
