"""Robot bodies: kinematics, dynamics, regressors and limits. Imports nothing above it.

Use :func:`get_robot` to build a robot by name, :func:`available_robots` to list the names.
"""

from __future__ import annotations

import functools
from collections.abc import Callable
from typing import Any

from . import (
    _cache,  # noqa: F401  (first: sets the compiled code's cache directory)
    arms,
)
from ._cache import CACHE_DIR
from ._kernels import H_CS, atan2_, cross3, dot3
from .base import JointLimitError, Limits, Robot, RobotError, ShapeError, UnknownRobotError
from .omni import Omni, Omni2D
from .planar_nlink import PlanarNLink
from .planar_rrr import PlanarRRR
from .urdf import UrdfRobot, builtin_urdf

_BUILTIN: dict[str, Callable[..., Robot]] = {
    "omni": Omni,
    "omni_2d": Omni2D,
    "planar_rrr": PlanarRRR,
    "planar_nlink": PlanarNLink,
    "planar_rrr_urdf": lambda **kw: UrdfRobot(builtin_urdf("planar_rrr.urdf"), frame="tip", axes="xy", name="planar_rrr_urdf", up="y", **kw),
    "omni_urdf": lambda **kw: UrdfRobot(builtin_urdf("omni.urdf"), frame="tip", axes="xyz", name="omni_urdf", up="y", **kw),
    # the arms labs own, from the example-robot-data package (robots.arms; pip install 'teletune[arms]')
    **{name: functools.partial(arms.load, name) for name in arms.ARMS},
}


def available_robots() -> list[str]:
    """Names accepted by :func:`get_robot` (plus ``urdf:PATH`` for any URDF file)."""
    return [*list(_BUILTIN), "urdf:PATH"]


def describe_all(urdf: str = "any URDF file through pinocchio (urdf:PATH)") -> list[dict[str, Any]]:
    """Every robot's :meth:`Robot.describe` row, for listings (``teletune robots``, ``GET
    /api/robots``); ``urdf:PATH`` (described as ``urdf``), and a shipped arm whose package is not installed, get their
    name and a description only (the latter naming the command that installs it)."""
    rows: list[dict[str, Any]] = []
    for name in available_robots():
        if name == "urdf:PATH":
            rows.append({"name": name, "description": urdf})
            continue
        try:
            rows.append(get_robot(name).describe())
        except RobotError as exc:
            if name not in arms.ARMS:
                raise
            rows.append({"name": name, "description": f"{arms.ARMS[name].description}: {exc}"})
    return rows


def get_robot(name: str, **options: Any) -> Robot:
    """Build a robot by name.

    ``name`` is a built-in name or ``urdf:PATH`` (options ``frame``, ``axes``). Options are
    passed to the robot's constructor (e.g. ``n=7`` for ``planar_nlink``). Unknown names raise
    :class:`UnknownRobotError` listing the available ones.
    """
    if name.startswith("urdf:"):
        return UrdfRobot(name[5:], **options)
    try:
        factory = _BUILTIN[name]
    except KeyError:
        raise UnknownRobotError(name, available_robots()) from None
    return factory(**options)


__all__ = [
    "CACHE_DIR",
    "H_CS",
    "JointLimitError",
    "Limits",
    "Omni",
    "Omni2D",
    "PlanarNLink",
    "PlanarRRR",
    "Robot",
    "RobotError",
    "ShapeError",
    "UnknownRobotError",
    "UrdfRobot",
    "atan2_",
    "available_robots",
    "builtin_urdf",
    "cross3",
    "describe_all",
    "dot3",
    "get_robot",
]
