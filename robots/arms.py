"""The arms labs own, by name: Franka Panda, UFactory xArm7, Universal Robots UR5 and the
LeRobot SO-101, from the ``example-robot-data`` package (the pinocchio team's URDFs and meshes).

Each is a :class:`robots.urdf.UrdfRobot` (pinocchio) with its task frame, its joint and torque
limits from the URDF, its gripper or fingers locked out of the model, and a documented home
pose (:data:`ARMS`). The package is large (a 131 MB wheel, 414 MB installed), so it is an
optional extra: ``pip install 'teletune[arms]'`` (``make test`` installs it; ``make run``
does not, to keep the first run short). Asking for one of these arms without it raises a
:class:`robots.RobotError` that names that command. The URDFs' meshes are found through the
package too (``package://example-robot-data/...``, :func:`package_dirs`), never copied here.
"""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path
from typing import Any

from .base import RobotError

#: the distribution that carries the URDFs, and what installs it
DISTRIBUTION = "example-robot-data"
INSTALL = "pip install 'teletune[arms]'"


@dataclasses.dataclass(frozen=True)
class Arm:
    """One shipped arm: where its URDF lies in the package, the task frame, the joints locked
    out of the model, and the home pose [rad] (n,)."""

    name: str
    description: str
    urdf: str  # relative to the package's robots/ folder
    frame: str
    home: tuple[float, ...]
    lock: tuple[str, ...] = ()
    home_source: str = ""


_Q = math.pi / 4
ARMS: dict[str, Arm] = {
    "panda": Arm(
        "panda", "Franka Emika Panda, 7-DOF (example-robot-data)", "panda_description/urdf/panda.urdf",
        "panda_hand_tcp", (0.0, -_Q, 0.0, -3 * _Q, 0.0, 2 * _Q, _Q),
        lock=("panda_finger_joint1", "panda_finger_joint2"), home_source="the SRDF's 'default' state"),
    "xarm7": Arm(
        "xarm7", "UFactory xArm7, 7-DOF (example-robot-data)", "xarm_description/urdf/xarm7.urdf",
        "link_eef", (0.0, -0.4, 0.0, 0.8, 0.0, 1.2, 0.0),
        home_source="elbow and wrist bent, away from the straight-up singularity of the SRDF's 'home'"),
    "ur5": Arm(
        "ur5", "Universal Robots UR5, 6-DOF (example-robot-data)", "ur_description/urdf/ur5_robot.urdf",
        "tool0", (0.0, -2 * _Q, 2 * _Q, -2 * _Q, -2 * _Q, 0.0),
        home_source="the usual upright-elbow pose (shoulder -90 deg, elbow 90 deg, wrist -90 deg, -90 deg)"),
    "so101": Arm(
        "so101", "LeRobot SO-101, 5-DOF arm and gripper (example-robot-data)", "so_arm_description/urdf/so101.urdf",
        "gripper_frame_link", (0.0, -0.5, 0.5, 0.5, 0.0), lock=("gripper",),
        home_source="shoulder and elbow bent, inside every joint's range"),
}


def robots_dir() -> Path:
    """The package's robots/ folder; :class:`RobotError` naming the install command when the
    package is not installed."""
    from importlib import metadata

    try:
        dist = metadata.distribution(DISTRIBUTION)
    except metadata.PackageNotFoundError:
        raise RobotError(f"the shipped arms ({', '.join(ARMS)}) come from the {DISTRIBUTION} package, which is "
                         f"not installed; install it with: {INSTALL}") from None
    root = Path(str(dist.locate_file("cmeel.prefix/share/example-robot-data/robots")))
    if not root.is_dir():
        raise RobotError(f"{DISTRIBUTION} is installed but has no robots folder at {root}; reinstall it with: "
                         f"{INSTALL}")
    return root


def installed() -> bool:
    """Whether the shipped arms can be loaded (the package is there)."""
    try:
        robots_dir()
    except RobotError:
        return False
    return True


def package_dirs() -> list[str]:
    """Where ``package://example-robot-data/...`` in the URDFs resolves: the folder that holds
    ``example-robot-data/`` (for pinocchio's geometry and the dashboard's meshes)."""
    return [str(robots_dir().parent.parent)]


def urdf_path(name: str) -> Path:
    """The URDF file of shipped arm ``name``."""
    return robots_dir() / ARMS[name].urdf


def load(name: str, **options: Any) -> Any:
    """The shipped arm ``name`` as a :class:`robots.urdf.UrdfRobot` (its task: the position of
    its task frame, ``axes="xyz"``, unless options say otherwise)."""
    from .urdf import UrdfRobot

    arm = ARMS[name]
    kw: dict[str, Any] = {"frame": arm.frame, "axes": "xyz", "name": name, "lock": arm.lock, "home": arm.home}
    kw.update(options)
    robot = UrdfRobot(str(urdf_path(name)), **kw)
    robot.description = arm.description
    return robot


__all__ = ["ARMS", "DISTRIBUTION", "INSTALL", "Arm", "installed", "load", "package_dirs", "robots_dir", "urdf_path"]
