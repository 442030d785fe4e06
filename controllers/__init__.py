"""Control laws as pure computations (see ``controllers.base``). Imports robots/ only.

The registry: ``LAWS`` maps each law's name to its class (gains in ``gain_specs``, options in
``Options``); ``SUBTASKS`` each sub-task's name to its class, ``SUBTASK_SPECS`` to its pydantic
model (``controllers.subtasks.spec_model``).
"""

from .base import GainError, GainSchema, GainSpec, Law, LawError, LawOutput
from .extended_jacobian import ExtendedJacobianLaw
from .joint_pd import JointPD, ZeroTorque
from .null_space import NullSpaceLaw
from .output_feedback import OutputFeedbackLaw
from .passive_decomposition import PassiveDecompositionLaw
from .robust import RobustLaw
from .subtasks import SUBTASK_SPECS, SUBTASKS, Subtask, SubtaskError

LAWS: dict[str, type[Law]] = {
    cls.name: cls
    for cls in (NullSpaceLaw, ExtendedJacobianLaw, RobustLaw, OutputFeedbackLaw, PassiveDecompositionLaw, JointPD, ZeroTorque)
}


class UnknownLawError(KeyError):
    """An unknown law name; lists the known ones."""

    def __init__(self, name: str):
        self.name = name
        super().__init__(name)

    def __str__(self) -> str:
        return f"unknown law {self.name!r}; laws: {', '.join(LAWS)}"


def get_law(name: str) -> type[Law]:
    try:
        return LAWS[name]
    except KeyError:
        raise UnknownLawError(name) from None


__all__ = [
    "LAWS",
    "SUBTASKS",
    "SUBTASK_SPECS",
    "ExtendedJacobianLaw",
    "GainError",
    "GainSchema",
    "GainSpec",
    "JointPD",
    "Law",
    "LawError",
    "LawOutput",
    "NullSpaceLaw",
    "OutputFeedbackLaw",
    "PassiveDecompositionLaw",
    "RobustLaw",
    "Subtask",
    "SubtaskError",
    "UnknownLawError",
    "ZeroTorque",
    "get_law",
]
