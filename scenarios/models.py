"""The scenario models: one study (a thesis study or a user's own) as frozen, validated data.

Two kinds, told apart by ``kind``:

* :class:`ArmScenario` (``kind = "arm"``, the default): one arm, a law of Chapters 3-6 (or joint
  PD), its sub-tasks and trajectory, simulated continuously or sampled;
* :class:`TeleopScenario` (``kind = "teleop"``): Chapters 7-8, a master and a slave under the
  passive-decomposition law, with the operator, walls, observer and channel.

Every model is frozen and rejects unknown keys (the error names their path); every float is
finite. The law's options and the sub-tasks come from the registry in ``controllers`` (one
declaration per law and per sub-task), the walls from ``sim.environment`` (the same models the
worker's wall commands use). What depends on the robot (gain sizes and ranges, joint limits,
the sub-tasks' joints) is checked when the scenario is built (``scenarios.build``);
``scenarios.load`` and ``with_overrides`` build it once to check. All units SI.

A scenario survives a JSON round trip: ``type(s).model_validate_json(s.model_dump_json()) == s``.
"""

from __future__ import annotations

import typing
from typing import Annotated, Any, Literal

import pydantic
from pydantic import Field, FiniteFloat

from controllers import LAWS, SUBTASK_SPECS, PassiveDecompositionLaw
from sim.environment import BoxModel, HalfSpaceModel

from .files import FileRef

CONFIG = pydantic.ConfigDict(extra="forbid", frozen=True, defer_build=True)
Positive = Annotated[float, Field(gt=0.0, allow_inf_nan=False)]
NonNegative = Annotated[float, Field(ge=0.0, allow_inf_nan=False)]
Vector = tuple[FiniteFloat, ...]
#: gains by name: a number, or one per axis (validated against the law's schema when built)
Gains = dict[str, FiniteFloat | tuple[FiniteFloat, ...]]
#: plain values for robot options (e.g. ``n``, ``lengths`` of the N-link arm)
OptionValue = bool | int | FiniteFloat | str | tuple[FiniteFloat, ...]
#: a robot by name: a built-in one, or ``urdf:PATH`` (a file: see scenarios.files)
RobotName = Annotated[str, FileRef("urdf:")]
#: a file's path (see scenarios.files: the server confines it to its data directory)
FilePath = Annotated[str, FileRef()]


class _Model(pydantic.BaseModel):
    model_config = CONFIG


class _ScenarioMethods:
    """``sc.with_overrides({...})`` and ``sc.build()``: the package's functions as methods."""

    def with_overrides(self, sets: Any) -> Any:
        """A validated copy with ``{"gains.Kr": 5}`` or ``["gains.Kr=5"]`` applied (see
        :func:`scenarios.with_overrides`)."""
        from . import with_overrides

        return with_overrides(self, sets)  # type: ignore[arg-type]

    def build(self) -> Any:
        """The typed setup that runs (see :func:`scenarios.build`; the package loads
        :mod:`scenarios.setups`, which builds from these models: this module does not import it)."""
        from . import build

        return build(self)  # type: ignore[arg-type]


def _tagged(models: list[type[pydantic.BaseModel]], key: str = "type", default: str | None = None) -> Any:
    """A union of ``models`` told apart by their ``key`` literal (``default`` when absent)."""
    tags = [typing.get_args(m.model_fields[key].annotation)[0] for m in models]
    members = tuple(Annotated[m, pydantic.Tag(t)] for m, t in zip(models, tags, strict=True))

    def tag(v: Any) -> Any:
        return v.get(key, default) if isinstance(v, dict) else getattr(v, key, default)

    union = members[0]
    for m in members[1:]:
        union = union | m  # type: ignore[assignment]
    return Annotated[union, pydantic.Discriminator(tag)]


def _law_spec(cls: Any) -> type[pydantic.BaseModel]:
    """The law's options model with its ``type`` (the law's registry name)."""
    return pydantic.create_model(  # type: ignore[call-overload, no-any-return]
        f"{cls.__name__}Spec", __base__=cls.Options, type=(Literal[cls.name], ...),  # type: ignore[valid-type, arg-type]
    )


ARM_LAW_SPECS = {name: _law_spec(cls) for name, cls in LAWS.items() if cls is not PassiveDecompositionLaw}
if typing.TYPE_CHECKING:  # the unions below are made at import time, from the registries
    ArmLaw: typing.TypeAlias = Any
    SubtaskModel: typing.TypeAlias = Any
    Trajectory: typing.TypeAlias = Any
    Operator: typing.TypeAlias = Any
    ScenarioWall: typing.TypeAlias = Any
else:
    ArmLaw = _tagged(list(ARM_LAW_SPECS.values()))
    SubtaskModel = _tagged(list(SUBTASK_SPECS.values()))


# -- trajectories ---------------------------------------------------------------------------
class Plane(_Model):
    """A plane of the workspace for a planar trajectory: x_d = origin + X u + Y v, u and v
    orthonormal (controllers.trajectories.in_plane)."""

    origin: tuple[FiniteFloat, FiniteFloat, FiniteFloat]
    u: tuple[FiniteFloat, FiniteFloat, FiniteFloat]
    v: tuple[FiniteFloat, FiniteFloat, FiniteFloat]


class ThesisTrajectory(_Model):
    """One of the thesis's desired trajectories: (3.40), (4.27), (5.39) or (6.11); a planar one
    ((3.40), (4.27)) carried into a ``plane`` of the workspace for an arm in 3D."""

    type: Literal["thesis"]
    equation: Literal["3.40", "4.27", "5.39", "6.11"]
    plane: Plane | None = None


class SinesTrajectory(_Model):
    """x_i = c_i + sum a sin(w t + ph) (1 - exp(-lam t)); terms (axis, a [m], w [rad/s], ph [rad], lam [1/s])."""

    type: Literal["sines"]
    constants: Vector
    terms: tuple[tuple[FiniteFloat, FiniteFloat, FiniteFloat, FiniteFloat, FiniteFloat], ...] = ()


class MinJerkTrajectory(_Model):
    """Minimum-jerk moves through ``waypoints`` [m] at ``times`` [s]."""

    type: Literal["min_jerk"]
    waypoints: tuple[Vector, ...]
    times: Vector


class CsvTrajectory(_Model):
    """A cubic spline of the samples in a CSV file (t, x_1..x_m); ``path`` is resolved against
    the scenario file's folder when the scenario is loaded."""

    type: Literal["csv"]
    path: FilePath


if not typing.TYPE_CHECKING:
    Trajectory = _tagged([ThesisTrajectory, SinesTrajectory, MinJerkTrajectory, CsvTrajectory])


class ArmOptions(_Model):
    """Simulation options (``sim.SimOptions``): torque saturation, hard stops, measurement."""

    saturate: bool = Field(False, description="clip the law's torque at +-tau_max")
    tau_max: FiniteFloat | Vector | None = Field(None, description="torque limits [N m] (default: the robot's)")
    hard_stops: bool = True
    noise_q: NonNegative = Field(0.0, description="std of the angle noise [rad]")
    noise_qd: NonNegative = Field(0.0, description="std of the rate noise [rad/s]")
    quantization: Positive | tuple[Positive, ...] | None = Field(None, description="encoder resolution [rad]")
    seed: int = 0
    record_every: Annotated[int, Field(ge=1)] = 1


class PlantModel(_Model):
    """The simulated arm where it differs from the model the law is given (the simulator and
    the sim device only; a real device is what it is). Empty: the plant is the law's model.

    ``scale`` multiplies the robot's parameters by name: dynamic ones (``p1``..``p7`` of the
    planar RRR arm, ``k1``..``k10`` of the Omni, ...) and link lengths (``l1``, ...), e.g.
    ``{p1 = 1.2}`` for a plant 20 % heavier in p1 than the law believes; a batch sweeps them as
    ``plant.scale.p1``. ``friction`` is the plant's viscous friction F_d = diag(fd)
    [N m s/rad], one per joint, which the law does not know of unless it regresses it."""

    scale: dict[str, Positive] = {}
    friction: tuple[NonNegative, ...] | None = None

    @property
    def nominal(self) -> bool:
        return not self.scale and self.friction is None


class TeleopPlant(_Model):
    """The simulated master and slave where they differ from the law's models (see
    :class:`PlantModel`); a batch sweeps them as ``plant.slave.scale.k1``, ``plant.master.friction``.
    On a real master (device ``omni``) only the slave may change: the device is what it is."""

    master: PlantModel = PlantModel()
    slave: PlantModel = PlantModel()

    @property
    def nominal(self) -> bool:
        return self.master.nominal and self.slave.nominal


class ArmScenario(_ScenarioMethods, _Model):
    """One arm under a law of Chapters 3-6 (or joint PD): see the module docstring."""

    kind: Literal["arm"] = "arm"
    id: str = Field(pattern=r"^[A-Za-z0-9][A-Za-z0-9_.-]*$")
    title: str = ""
    thesis: str = Field("", description="where in the thesis")
    notes: str = Field("", description="the choices where the thesis is silent")
    robot: RobotName
    robot_options: dict[str, OptionValue] = {}
    q0: Vector | None = Field(None, description="initial joints [rad] (default: the middle of the limits)")
    qd0: Vector | None = Field(None, description="initial rates [rad/s] (default: 0)")
    duration: Positive = Field(10.0, description="[s]")
    dt: Positive = Field(1e-3, description="integration step [s]")
    method: Literal["ode3", "rk4"] = "ode3"
    mode: Literal["continuous", "sampled"] = "continuous"
    rate: Positive | None = Field(None, description="the law's rate in sampled mode [Hz]")
    law: ArmLaw
    gains: Gains = {}
    subtasks: tuple[SubtaskModel, ...] = ()
    trajectory: Trajectory
    options: ArmOptions = ArmOptions()
    plant: PlantModel = PlantModel()


# -- teleoperation ---------------------------------------------------------------------------
class TeleopLaw(PassiveDecompositionLaw.Options):  # type: ignore[misc, valid-type]
    """The passive-decomposition law (7.1)-(7.17), (8.19)-(8.20)."""

    type: Literal["ch7-passive-decomposition"] = "ch7-passive-decomposition"


class Mapping(_Model):
    """The master-to-slave task mapping x_s = offset + scale R x_m: the offset that puts both
    start poses into coordination, with a motion ``scale`` and a rotation R, given for planar
    tasks as an angle [deg] and for spatial ones as a matrix (rows), e.g. the Omni's device
    frame (Y up, Z towards the user) turned into a z-up arm's world frame."""

    type: Literal["coordinating"] = "coordinating"
    scale: Positive = 1.0
    rotation_deg: FiniteFloat | None = None
    rotation: tuple[tuple[FiniteFloat, FiniteFloat, FiniteFloat], tuple[FiniteFloat, FiniteFloat, FiniteFloat],
                    tuple[FiniteFloat, FiniteFloat, FiniteFloat]] | None = Field(
        None, description="R for spatial (m = 3) tasks: a rotation matrix, by rows")


class SinesForces(_Model):
    """Joint-torque sinusoids a_i sin(2 pi f t + ph_i) [N m], or the Section 7.4 ``preset``."""

    type: Literal["sines"]
    preset: Literal["section_7_4"] | None = None
    amplitude: Vector = ()
    frequency: FiniteFloat = 1.0
    phase: Vector = ()


class CouplingOperator(_Model):
    """The operator as a virtual coupling (spring-damper) on the master's end-effector, its
    target moving by minimum jerk through ``waypoints`` (``"start"``: the master's start) at
    ``times``."""

    type: Literal["coupling"]
    stiffness: NonNegative = Field(50.0, description="[N/m]")
    damping: NonNegative = Field(1.0, description="[N s/m]")
    waypoints: tuple[Vector | Literal["start"], ...] = ("start",)
    times: Vector | None = None


class RecordedOperator(_Model):
    """Task forces recorded in a CSV (t, f_1..f_m); ``path`` resolved like a CSV trajectory's."""

    type: Literal["recorded"]
    path: FilePath


if not typing.TYPE_CHECKING:
    Operator = _tagged([SinesForces, CouplingOperator, RecordedOperator])


class _PlacedWall(_Model):
    arm: Literal["slave", "master"] = Field("slave", description="which arm's task space")
    frame: Literal["slave", "master"] | None = Field(None, description="coordinates: the arm's own (default) or the "
                                                     "master's, mapped through [mapping]")
    name: str | None = None


class ScenarioBox(BoxModel, _PlacedWall):
    pass


class ScenarioHalfSpace(HalfSpaceModel, _PlacedWall):
    pass


if not typing.TYPE_CHECKING:
    ScenarioWall = _tagged([ScenarioBox, ScenarioHalfSpace], default="box")


class ChannelModel(_Model):
    """Each direction of the channel: constant delay, uniform jitter and packet loss, seeded."""

    delay: NonNegative = Field(0.0, description="[s]")
    jitter: NonNegative = Field(0.0, description="[s]")
    loss: Annotated[float, Field(ge=0.0, lt=1.0)] = Field(0.0, description="probability")
    seed: int = 0


class TeleopOptions(_Model):
    saturate: bool = False
    hard_stops: bool = True


class TeleopScenario(_ScenarioMethods, _Model):
    """Master and slave under the passive-decomposition law: see the module docstring."""

    kind: Literal["teleop"]
    id: str = Field(pattern=r"^[A-Za-z0-9][A-Za-z0-9_.-]*$")
    title: str = ""
    thesis: str = ""
    notes: str = ""
    master: RobotName
    slave: RobotName
    q0_master: Vector | None = None
    q0_slave: Vector | None = None
    duration: Positive = 10.0
    rate: Positive = Field(1000.0, description="the sites' rate [Hz]")
    dt: Positive = Field(1e-3, description="plant step [s]; divides 1/rate")
    method: Literal["ode3", "rk4"] = "rk4"
    law: TeleopLaw = TeleopLaw()
    gains: Gains = {}
    subtasks: tuple[SubtaskModel, ...] = Field((), max_length=1, description="the slave's g of (8.20)")
    mapping: Mapping | None = None
    observer: Gains | None = Field(None, description="K_f, K_l of (8.24); absent: a force sensor on the master")
    operator: Operator | None = None
    slave_forces: SinesForces | None = None
    walls: tuple[ScenarioWall, ...] = ()
    channel: ChannelModel = ChannelModel()
    options: TeleopOptions = TeleopOptions()
    plant: TeleopPlant = TeleopPlant()


Scenario = Annotated[
    Annotated[ArmScenario, pydantic.Tag("arm")] | Annotated[TeleopScenario, pydantic.Tag("teleop")],
    pydantic.Discriminator(lambda v: (v.get("kind", "arm") if isinstance(v, dict) else getattr(v, "kind", "arm"))),
]
SCENARIO: pydantic.TypeAdapter[ArmScenario | TeleopScenario] = pydantic.TypeAdapter(Scenario, config=pydantic.ConfigDict(defer_build=True))
