"""Which exceptions are bad input: the domain errors of every layer, each naming the field,
the value and what is allowed. The service (:mod:`server.lab`) answers exactly these as a
client's error (422); the worker reports a command refused with one of them as refused, and
any other exception of a command as a fault of the server. Every other exception is a bug:
the REST API answers 500 and logs its traceback, so a bug never looks like bad input."""

from __future__ import annotations

import functools


@functools.cache
def input_errors() -> tuple[type[BaseException], ...]:
    """The classes (imported on first use: the robots' and laws' modules are not light)."""
    import pydantic

    from controllers import GainError, LawError, SubtaskError, UnknownLawError
    from controllers.trajectories import TrajectoryError
    from robots import RobotError
    from scenarios.errors import ScenarioError
    from scenarios.files import FileRefused
    from scenarios.signals import ExpressionError
    from sim.channel import ChannelError
    from sim.environment import WallError
    from sim.errors import SetupError
    from sim.operator import OperatorError

    from ..store.recording import RecordingError
    from .messages import CommandError
    from .spec import SpecError

    return (RobotError, GainError, LawError, SubtaskError, UnknownLawError, TrajectoryError, ScenarioError,
            FileRefused, ExpressionError, ChannelError, WallError, SetupError, OperatorError, SpecError,
            RecordingError, CommandError, pydantic.ValidationError)


def is_input_error(exc: BaseException) -> bool:
    """Whether ``exc`` is bad input (one of :func:`input_errors`), not a bug."""
    return isinstance(exc, input_errors())


__all__ = ["input_errors", "is_input_error"]
