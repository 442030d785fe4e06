"""Scenarios: one thesis study (or a user's own) as a plain TOML file.

Built-in scenarios live in ``teletune/scenarios/*.toml``; ``load(ID_OR_PATH)`` also reads any
TOML file of the same form. Keys (all SI):

* ``id``, ``title``, ``thesis`` (where in the thesis), ``notes`` (choices where the thesis is
  silent), ``robot``, ``q0``, ``qd0``, ``duration`` [s], ``dt`` [s], ``method`` (ode3|rk4),
  ``mode`` (continuous|sampled), ``rate`` [Hz, sampled];
* ``[law]``: ``type`` and the law's options (``adaptive``, ``null_space``, ``torque``,
  ``phi_hat0``); ``[gains]``: the law's gains (validated by its schema);
* ``[[subtasks]]``: ``type`` = joint_target | laser_tracer | joint_equalisation | joint_limits
  and its fields; ``[trajectory]``: ``type`` = thesis (``equation``) | sines | min_jerk | csv;
* ``[options]``: ``saturate``, ``tau_max``, ``hard_stops``, ``noise_q``, ``noise_qd``,
  ``quantization``, ``seed``, ``record_every``.

``--set path=value`` overrides any of these (``gains.Kr=5``, ``law.adaptive=false``,
``duration=10``); values are TOML literals (``[1, 2, 3]``, ``true``, ``0.5``).
"""

from __future__ import annotations

import copy
import dataclasses
import tomllib
from importlib import resources
from pathlib import Path
from typing import Any

import numpy as np

from controllers import GainError, Law
from controllers.extended_jacobian import ExtendedJacobianLaw
from controllers.null_space import CompiledTaskLaw, NullSpaceLaw
from controllers.output_feedback import OutputFeedbackLaw
from controllers.robust import RobustLaw
from controllers.subtasks import (
    JointEqualisation,
    JointLimitAvoidance,
    JointTarget,
    LaserTracer,
    Manipulability,
    Subtask,
)
from controllers.trajectories import (
    Sines,
    Trajectory,
    from_csv,
    min_jerk,
    thesis_3_40,
    thesis_4_27,
    thesis_5_39,
    thesis_6_11,
)
from robots import Robot, get_robot
from sim import HardStops, SimOptions


class ScenarioError(ValueError):
    """A bad scenario file or override: names the key, the value and what is allowed."""


TOP_KEYS = {
    "id", "title", "thesis", "notes", "robot", "robot_options", "q0", "qd0", "duration", "dt",
    "method", "mode", "rate", "law", "gains", "subtasks", "trajectory", "options", "kind",
}
LAW_TYPES: dict[str, Any] = {
    "ch3-null-space": NullSpaceLaw, "ch4-extended-jacobian": ExtendedJacobianLaw,
    "ch5-robust": RobustLaw, "ch6-output-feedback": OutputFeedbackLaw,
}
SUBTASK_TYPES: dict[str, type[Subtask]] = {
    "joint_target": JointTarget, "laser_tracer": LaserTracer,
    "joint_equalisation": JointEqualisation, "joint_limits": JointLimitAvoidance,
    "manipulability": Manipulability,
}
THESIS_TRAJECTORIES = {"3.40": thesis_3_40, "4.27": thesis_4_27, "5.39": thesis_5_39, "6.11": thesis_6_11}
OPTION_KEYS = {"saturate", "tau_max", "hard_stops", "noise_q", "noise_qd", "quantization", "seed", "record_every"}


def _folder() -> Path:
    return Path(str(resources.files("teletune") / "scenarios"))


def builtin_ids() -> list[str]:
    return sorted(p.stem for p in _folder().glob("*.toml"))


@dataclasses.dataclass
class Scenario:
    """A parsed scenario (the TOML as a dict) and what it builds."""

    data: dict[str, Any]
    source: str

    @property
    def id(self) -> str:
        return str(self.data.get("id", Path(self.source).stem))

    # -- overrides -------------------------------------------------------------------------
    def with_overrides(self, sets: list[str]) -> Scenario:
        """A copy with ``path=value`` overrides applied (nothing changes on error)."""
        data = copy.deepcopy(self.data)
        for item in sets:
            if "=" not in item:
                raise ScenarioError(f"--set {item!r}: expected path=value, e.g. gains.Kr=5")
            path, raw = item.split("=", 1)
            keys = path.strip().split(".")
            try:
                value = tomllib.loads(f"v = {raw.strip()}")["v"]
            except tomllib.TOMLDecodeError:
                value = raw.strip()  # a bare string, e.g. law.null_space=3.17
            if keys[0] not in self._top_keys():
                raise ScenarioError(
                    f"--set {path}: unknown key {keys[0]!r}; valid keys: {', '.join(sorted(self._top_keys()))}"
                    f"\nvalid gains (gains.NAME):\n{self._gain_listing()}"
                )
            node: Any = data
            for k in keys[:-1]:
                if isinstance(node, list):  # walls.0.stiffness: an index into an array of tables
                    if not k.isdigit() or int(k) >= len(node):
                        raise ScenarioError(f"--set {path}: {k!r} is not an index of the {len(node)} entries")
                    node = node[int(k)]
                else:
                    node = node.setdefault(k, {})
                if not isinstance(node, dict | list):
                    raise ScenarioError(f"--set {path}: {k!r} is not a table")
            if isinstance(node, list):
                raise ScenarioError(f"--set {path}: give a key inside one entry, e.g. {path}.0.KEY")
            node[keys[-1]] = value
        out = Scenario(data, self.source)
        out.build()  # validate everything now
        return out

    def _top_keys(self) -> set[str]:
        if self.kind == "teleop":
            from teletune.teleop_scenario import TELEOP_KEYS

            return TELEOP_KEYS
        return TOP_KEYS

    def _gain_listing(self) -> str:
        try:
            return self.build()["law"].schema.listing()
        except Exception:  # the file itself is broken: nothing to list
            return "  (unavailable: the scenario does not build)"

    # -- building --------------------------------------------------------------------------
    @property
    def kind(self) -> str:
        return str(self.data.get("kind", "single"))

    def build(self) -> dict[str, Any]:
        """Robot, law, trajectory and simulate() arguments, all validated; for ``kind =
        "teleop"`` the :class:`sim.teleop.Teleop` (see ``teletune.teleop_scenario``)."""
        d = self.data
        if self.kind == "teleop":
            from teletune.teleop_scenario import build_teleop

            return build_teleop(d, self.source, ScenarioError)
        if self.kind != "single":
            raise ScenarioError(f"{self.source}: kind = {self.kind!r}; allowed: single, teleop")
        unknown = set(d) - TOP_KEYS
        if unknown:
            raise ScenarioError(f"{self.source}: unknown keys {sorted(unknown)}; valid keys: {', '.join(sorted(TOP_KEYS))}")
        robot = self._robot()
        law = self._law(robot)
        traj = self._trajectory(robot)
        opts = self._options()
        mode = d.get("mode", "continuous")
        kw: dict[str, Any] = {
            "duration": _num(d, "duration", 10.0), "dt": _num(d, "dt", 1e-3), "mode": mode,
            "rate": d.get("rate"), "reference": traj, "options": opts,
        }
        q0 = robot.check_within_limits(d.get("q0", robot.home))
        qd0 = robot.check_q(d.get("qd0", np.zeros(robot.n)), "qd0")
        return {"robot": robot, "law": law, "trajectory": traj, "q0": q0, "qd0": qd0, "kwargs": kw}

    def _robot(self) -> Robot:
        name = self.data.get("robot")
        if not isinstance(name, str):
            raise ScenarioError(f"{self.source}: 'robot' must be a robot name")
        return get_robot(name, **self.data.get("robot_options", {}))

    def _law(self, robot: Robot) -> Law:
        spec = dict(self.data.get("law", {}))
        typ = spec.pop("type", None)
        if typ not in LAW_TYPES:
            raise ScenarioError(f"law.type = {typ!r}; allowed: {', '.join(LAW_TYPES)}")
        subtasks = []
        for i, st in enumerate(self.data.get("subtasks", [])):
            st = dict(st)
            kind = st.pop("type", None)
            if kind not in SUBTASK_TYPES:
                raise ScenarioError(f"subtasks[{i}].type = {kind!r}; allowed: {', '.join(SUBTASK_TYPES)}")
            try:
                subtasks.append(SUBTASK_TYPES[kind](**st))
            except TypeError as exc:
                fields = [f.name for f in dataclasses.fields(SUBTASK_TYPES[kind])]
                raise ScenarioError(f"subtasks[{i}] ({kind}): {exc}; fields: {', '.join(fields)}") from None
        gains = self.data.get("gains", {})
        cls = LAW_TYPES[typ]
        if not issubclass(cls, CompiledTaskLaw) and subtasks:
            raise ScenarioError(f"law {typ!r} takes no sub-tasks; remove [[subtasks]]")
        try:
            if issubclass(cls, CompiledTaskLaw):
                return cls(robot, gains, subtasks, **spec)
            return cls(robot, gains, **spec)
        except GainError:
            raise
        except TypeError as exc:
            raise ScenarioError(f"law ({typ}): {exc}") from None

    def _trajectory(self, robot: Robot) -> Trajectory:
        spec = dict(self.data.get("trajectory", {}))
        typ = spec.pop("type", None)
        traj: Trajectory
        if typ == "thesis":
            eq = str(spec.get("equation"))
            if eq not in THESIS_TRAJECTORIES:
                raise ScenarioError(f"trajectory.equation = {eq!r}; allowed: {', '.join(THESIS_TRAJECTORIES)}")
            traj = THESIS_TRAJECTORIES[eq]()
        elif typ == "sines":
            traj = Sines(spec.get("constants", []), spec.get("terms", []))
        elif typ == "min_jerk":
            traj = min_jerk(spec.get("waypoints", []), spec.get("times", []))
        elif typ == "csv":
            path = Path(spec.get("path", ""))
            if not path.is_absolute():
                path = Path(self.source).parent / path
            traj = from_csv(path)
        else:
            raise ScenarioError(f"trajectory.type = {typ!r}; allowed: thesis, sines, min_jerk, csv")
        if traj.m != robot.m:
            raise ScenarioError(f"the trajectory has {traj.m} coordinates, {robot.name} has m = {robot.m}")
        return traj

    def _options(self) -> SimOptions:
        o = dict(self.data.get("options", {}))
        unknown = set(o) - OPTION_KEYS
        if unknown:
            raise ScenarioError(f"options: unknown keys {sorted(unknown)}; valid: {', '.join(sorted(OPTION_KEYS))}")
        stops = HardStops(enabled=bool(o.pop("hard_stops", True)))
        try:
            return SimOptions(method=self.data.get("method", "ode3"), stops=stops, **o)
        except (TypeError, ValueError) as exc:
            raise ScenarioError(f"options: {exc}") from None


def _num(d: dict[str, Any], key: str, default: float) -> float:
    v = d.get(key, default)
    if isinstance(v, bool) or not isinstance(v, int | float) or not np.isfinite(v) or v <= 0:
        raise ScenarioError(f"{key} = {v!r}: allowed a finite number > 0")
    return float(v)


def load(id_or_path: str) -> Scenario:
    """A built-in scenario by id, or a TOML file by path."""
    path = Path(id_or_path)
    if not path.suffix:
        path = _folder() / f"{id_or_path}.toml"
        if not path.exists():
            raise ScenarioError(f"unknown scenario {id_or_path!r}; built-in scenarios: {', '.join(builtin_ids())}")
    try:
        data = tomllib.loads(path.read_text())
    except OSError as exc:
        raise ScenarioError(f"cannot read scenario {path}: {exc}") from None
    except tomllib.TOMLDecodeError as exc:
        raise ScenarioError(f"{path}: not valid TOML: {exc}") from None
    return Scenario(data, str(path))
