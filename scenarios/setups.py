"""Building a scenario model into what runs: :class:`ArmSetup` or :class:`TeleopSetup`.

:func:`build` checks everything that depends on the robots (gain names, sizes and ranges
against the law's schema, joint limits, the sub-tasks' joints, the trajectory's size) and
raises :class:`ScenarioError` naming the key, the value and what is allowed (a
:class:`controllers.GainError` for a gain, a :class:`robots.RobotError` for a robot).
"""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from controllers import LAWS, GainError, Law, PassiveDecompositionLaw, SubtaskError
from controllers.force_observer import ForceObserver
from controllers.trajectories import (
    Sines,
    Trajectory,
    TrajectoryError,
    from_csv,
    in_plane,
    min_jerk,
    thesis_3_40,
    thesis_4_27,
    thesis_5_39,
    thesis_6_11,
)
from robots import Robot, RobotError, get_robot
from robots.pair import PairRobot
from sim import HardStops, SimOptions
from sim.channel import Channel, ChannelError
from sim.environment import Environment, WallError
from sim.operator import (
    OperatorError,
    RecordedForce,
    SinusoidalForces,
    TaskMapping,
    VirtualCoupling,
)
from sim.teleop import Teleop

from .errors import ScenarioError

if TYPE_CHECKING:  # the models are told apart by their tags here (loading them costs nothing at run time)
    from . import models as M

Array = np.ndarray


THESIS_TRAJECTORIES = {"3.40": thesis_3_40, "4.27": thesis_4_27, "5.39": thesis_5_39, "6.11": thesis_6_11}


@dataclasses.dataclass(frozen=True)
class ArmSetup:
    """A built single-arm scenario: the robot (the law's model), the law, the trajectory, the
    initial state [rad], [rad/s], the simulator's settings (``sim_kwargs()`` for
    ``sim.simulate``) and the plant, the arm simulated (the robot unless ``plant`` changes it)."""

    scenario: M.ArmScenario
    robot: Robot
    law: Law
    trajectory: Trajectory
    q0: Array
    qd0: Array
    options: SimOptions
    #: the simulated arm: ``robot`` (the law's model) unless the scenario's ``plant`` changes it
    plant: Robot

    kind = "arm"

    @property
    def duration(self) -> float:
        return self.scenario.duration

    def sim_kwargs(self) -> dict[str, Any]:
        """duration, dt, mode, rate, reference and options, as ``sim.simulate`` takes them."""
        sc = self.scenario
        return {"duration": sc.duration, "dt": sc.dt, "mode": sc.mode, "rate": sc.rate,
                "reference": self.trajectory, "options": self.options}

    def with_law(self, law: Law) -> ArmSetup:
        return dataclasses.replace(self, law=law)


@dataclasses.dataclass(frozen=True)
class TeleopSetup:
    """A built teleoperation scenario: the :class:`sim.teleop.Teleop` (pair, law, operator,
    walls, observer, channel) and the pair's initial joints q0 = (theta_1, theta_2) [rad], stacked."""

    scenario: M.TeleopScenario
    teleop: Teleop
    q0: Array

    kind = "teleop"

    @property
    def duration(self) -> float:
        return self.scenario.duration

    @property
    def law(self) -> Law:
        return self.teleop.law

    @property
    def robot(self) -> PairRobot:
        return self.teleop.pair

    @property
    def plant(self) -> PairRobot:
        """The arms simulated: the law's pair unless the scenario's ``plant`` changes them."""
        return self.teleop.arms

    def with_law(self, law: Any) -> TeleopSetup:
        return dataclasses.replace(self, teleop=dataclasses.replace(self.teleop, law=law))


def build(sc: M.ArmScenario | M.TeleopScenario) -> ArmSetup | TeleopSetup:
    """The setup of a scenario model, every robot-dependent part checked."""
    try:
        if sc.kind == "teleop":
            return _build_teleop(sc)
        return _build_arm(sc)
    except (GainError, ScenarioError):
        raise
    except (SubtaskError, TrajectoryError, WallError, OperatorError, ChannelError) as exc:
        raise ScenarioError(f"{sc.id}: {exc}") from None


def _law(cls_name: str, robot: Any, spec: Any, gains: dict[str, Any], subtasks: tuple[Any, ...], **context: Any) -> Law:
    cls = LAWS[cls_name]
    opts = cls.Options(**spec.model_dump(exclude={"type"}))
    try:
        return cls.from_options(robot, gains, opts, [s.build() for s in subtasks], **context)
    except GainError:
        raise
    except (TypeError, ValueError) as exc:
        raise ScenarioError(f"law ({cls_name}): {exc}") from None


def _build_arm(sc: M.ArmScenario) -> ArmSetup:
    robot = get_robot(sc.robot, **sc.robot_options)
    law = _law(sc.law.type, robot, sc.law, sc.gains, sc.subtasks)
    # a joint-space law (joint PD) follows a path of the n joints, a task-space law one of the m
    # task coordinates
    dim, what = (robot.n, "n") if law.ref_space == "joint" else (robot.m, "m")
    traj = _trajectory(sc.trajectory, dim)
    if traj.m != dim:
        raise ScenarioError(f"the trajectory has {traj.m} coordinates, {robot.name} has {what} = {dim}"
                            + (f" joints (law {sc.law.type} follows the joints)" if what == "n" else ""))
    o = sc.options
    try:
        opts = SimOptions(method=sc.method, saturate=o.saturate, tau_max=o.tau_max, stops=HardStops(enabled=o.hard_stops),
                          noise_q=o.noise_q, noise_qd=o.noise_qd, quantization=o.quantization, seed=o.seed,
                          record_every=o.record_every)
    except (TypeError, ValueError) as exc:
        raise ScenarioError(f"options: {exc}") from None
    q0 = robot.check_within_limits(robot.home if sc.q0 is None else sc.q0)
    qd0 = robot.check_q(np.zeros(robot.n) if sc.qd0 is None else sc.qd0, "qd0")
    return ArmSetup(sc, robot, law, traj, q0, qd0, opts, _plant(robot, sc.plant))


def _plant(robot: Robot, spec: M.PlantModel, where: str = "plant") -> Robot:
    """The simulated arm: ``robot`` with the parameters of ``spec.scale`` multiplied and the
    viscous friction ``spec.friction``; the law keeps ``robot`` (its nominal model). ``where``:
    the field's path in errors (``plant``, ``plant.slave``)."""
    if spec.nominal:
        return robot
    dyn, kin = robot.phi_dyn.copy(), robot.phi_kin.copy()
    for name, f in spec.scale.items():
        if name in robot.phi_dyn_names:
            dyn[robot.phi_dyn_names.index(name)] *= f
        elif name in robot.kin_names:
            kin[robot.kin_names.index(name)] *= f
        else:
            raise ScenarioError(f"{where}.scale.{name}: {robot.name} has no parameter {name!r}; its parameters: "
                                f"{', '.join(robot.phi_dyn_names + robot.kin_names)}")
    changes: dict[str, Any] = {}
    if spec.scale:
        changes.update(phi_dyn=dyn, phi_kin=kin)
    if spec.friction is not None:
        if len(spec.friction) != robot.n:
            raise ScenarioError(f"{where}.friction: give {robot.n} coefficients (one per joint of {robot.name}), "
                                f"got {len(spec.friction)}")
        changes["fd"] = np.asarray(spec.friction, float)
    try:
        return robot.replace(**changes)
    except (RobotError, ValueError, TypeError) as exc:
        raise ScenarioError(f"{where}: {exc}") from None


def _trajectory(spec: Any, m: int) -> Trajectory:
    """The desired trajectory of ``spec`` for a task of m coordinates."""
    if spec.type == "thesis":
        traj = THESIS_TRAJECTORIES[spec.equation]()
        if spec.plane is None:
            return traj
        p = spec.plane
        try:
            return in_plane(traj, p.origin, p.u, p.v, 6 if m == 6 else 3)
        except TrajectoryError as exc:
            raise ScenarioError(f"trajectory.plane: {exc}") from None
    if spec.type == "sines":
        return Sines(list(spec.constants), [list(t) for t in spec.terms])
    if spec.type == "min_jerk":
        return min_jerk([list(w) for w in spec.waypoints], list(spec.times))
    return from_csv(Path(spec.path))


def _build_teleop(sc: M.TeleopScenario) -> TeleopSetup:
    master, slave = get_robot(sc.master), get_robot(sc.slave)
    pair = PairRobot(master, slave)
    q1 = master.check_within_limits(master.home if sc.q0_master is None else sc.q0_master)
    q2 = slave.check_within_limits(slave.home if sc.q0_slave is None else sc.q0_slave)
    xm0, xs0 = master.fk(q1), slave.fk(q2)
    mapping = _mapping(sc.mapping, xm0, xs0, master.m)
    law = _law(sc.law.type, pair, sc.law, sc.gains, sc.subtasks, mapping=mapping)
    assert isinstance(law, PassiveDecompositionLaw)
    plant = None if sc.plant.nominal else PairRobot(_plant(master, sc.plant.master, "plant.master"),
                                                    _plant(slave, sc.plant.slave, "plant.slave"))
    setup = Teleop(pair, law, rate=sc.rate, dt=sc.dt, method=sc.method, saturate=sc.options.saturate,
                   stops=HardStops(enabled=sc.options.hard_stops), plant=plant)
    _operator(setup, sc.operator, xm0)
    if sc.slave_forces is not None:
        setup.slave_forces = _sines(sc.slave_forces, "slave_forces")
    _walls(setup, sc.walls, mapping)
    if sc.observer is not None:
        setup.observer = ForceObserver(master, sc.observer)
    ch = sc.channel
    setup.to_slave = Channel(delay=ch.delay, jitter=ch.jitter, loss=ch.loss, seed=ch.seed)
    setup.to_master = Channel(delay=ch.delay, jitter=ch.jitter, loss=ch.loss, seed=ch.seed + 1)
    return TeleopSetup(sc, setup, np.concatenate([q1, q2]))


def _mapping(spec: M.Mapping | None, xm0: Array, xs0: Array, m: int) -> TaskMapping | None:
    if spec is None:
        return None
    R = None
    if spec.rotation_deg is not None and spec.rotation is not None:
        raise ScenarioError("mapping: give rotation_deg (planar tasks) or rotation (spatial tasks), not both")
    if spec.rotation_deg is not None:
        if m != 2:
            raise ScenarioError("mapping.rotation_deg is for planar (m = 2) tasks")
        a = np.radians(spec.rotation_deg)
        R = np.array([[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]])
    if spec.rotation is not None:
        if m != 3:
            raise ScenarioError(f"mapping.rotation is for spatial (m = 3) tasks; these tasks have m = {m} "
                                "(planar tasks: rotation_deg)")
        R = np.array(spec.rotation, float)
        if np.abs(R.T @ R - np.eye(3)).max() > 1e-9 or np.linalg.det(R) < 0:
            raise ScenarioError(f"mapping.rotation = {spec.rotation}: allowed: a rotation matrix (orthonormal rows "
                                "to 1e-9, determinant +1)")
    try:
        return TaskMapping.coordinating(xm0, xs0, R, spec.scale)
    except (OperatorError, TypeError, ValueError) as exc:
        raise ScenarioError(f"mapping: {exc}") from None


def _sines(spec: M.SinesForces, where: str) -> SinusoidalForces:
    if spec.preset == "section_7_4":
        return SinusoidalForces.section_7_4_master() if where == "operator" else SinusoidalForces.section_7_4_slave()
    return SinusoidalForces(list(spec.amplitude), spec.frequency, list(spec.phase))


def _operator(setup: Teleop, spec: Any, xm0: Array) -> None:
    if spec is None:
        return
    master = setup.pair.master
    if spec.type == "sines":
        setup.operator = _sines(spec, "operator")
    elif spec.type == "coupling":
        pts = [xm0 if p == "start" else np.asarray(p, float) for p in spec.waypoints]
        times = [0.0] * len(pts) if spec.times is None else list(spec.times)
        setup.coupling = VirtualCoupling(master, pts[0], spec.stiffness, spec.damping)
        if len(pts) > 1:
            setup.coupling_target = TargetPath(min_jerk(pts, times))
    else:
        setup.operator = RecordedForce(master, Path(spec.path))


class TargetPath:
    """t -> the position row of a trajectory (the coupling's moving target); ``traj`` is kept
    so that compiled code can evaluate it."""

    def __init__(self, traj: Trajectory):
        self.traj = traj

    def __call__(self, t: float) -> Array:
        return self.traj(t)[0]


def _walls(setup: Teleop, walls: tuple[Any, ...], mapping: TaskMapping | None) -> None:
    envs = {"slave": Environment(setup.pair.slave), "master": Environment(setup.pair.master)}
    for i, w in enumerate(walls):
        frame = w.frame or w.arm
        if frame != w.arm and not (frame == "master" and w.arm == "slave"):
            raise ScenarioError(f"walls[{i}].frame = {frame!r}; allowed: {w.arm} or master")
        wall = w.build()
        if frame == "master" and w.arm == "slave":  # given in the master's frame: mapped into the slave's
            mp = mapping or TaskMapping(np.zeros(setup.pair.master.m))
            if w.type == "box":
                if not np.allclose(mp.R, np.eye(len(mp.offset))):
                    raise ScenarioError(f"walls[{i}]: a box given in the master's frame needs a mapping without rotation")
                wall = dataclasses.replace(wall, center=mp.to_slave(np.asarray(w.center)), half=mp.scale * np.asarray(w.half))
            else:
                wall = dataclasses.replace(wall, point=mp.to_slave(np.asarray(w.point)), normal=mp.R @ np.asarray(w.normal))
        envs[w.arm].add(w.name or f"wall{i}", wall)
    if envs["slave"].walls:
        setup.environment = envs["slave"]
    if envs["master"].walls:
        setup.fixtures = envs["master"]
