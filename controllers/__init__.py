"""Control laws as pure computations (see ``controllers.base``). Imports robots/ only."""

from .base import GainError, GainSchema, GainSpec, Law, LawOutput
from .joint_pd import JointPD, ZeroTorque

LAWS: dict[str, type[Law]] = {cls.name: cls for cls in (JointPD, ZeroTorque)}

__all__ = ["LAWS", "GainError", "GainSchema", "GainSpec", "JointPD", "Law", "LawOutput", "ZeroTorque"]
