"""The simulator's input error: a bad option or part of a run (a rate, a mode, a recording
interval, a hard stop, a plant that does not fit the law)."""

from __future__ import annotations


class SetupError(ValueError):
    """A run set up with a value it cannot take: names the option, the value and what is
    allowed. (A run that fails once under way is a :class:`sim.SimulationError`.)"""


__all__ = ["SetupError"]
