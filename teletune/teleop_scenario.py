"""Teleoperation scenarios (``kind = "teleop"``): Chapters 7-8 as TOML.

Keys (all SI; the master's task frame for everything the operator does):

* ``master``, ``slave`` (robot names), ``q0_master``, ``q0_slave``, ``duration``, ``rate`` [Hz],
  ``dt`` [s] (plant step; divides 1/rate), ``method`` (ode3|rk4);
* ``[law]``: ``type = "passive-decomposition"``, ``projector`` (thesis|dynamic),
  ``gravity_compensation``; ``[gains]``: Kv, Kp, K_null; ``[[subtasks]]``: the slave's
  sub-task g of (8.20) (one; default joint equalisation of joints 1, 2 for a redundant slave);
* ``[mapping]``: ``type = "coordinating"`` (the offset that puts both start poses into
  coordination), ``scale``, ``rotation_deg`` (planar tasks); absent: the identity;
* ``[observer]``: ``Kf``, ``Kl`` of (8.24) (absent: a force sensor on the master);
* ``[operator]``: ``type`` = ``sines`` (``amplitude``, ``frequency``, ``phase``; or
  ``preset = "section_7_4"``), ``coupling`` (``stiffness``, ``damping``, ``waypoints`` in the
  master's task frame, ``"start"`` for its start position, and ``times``: a minimum-jerk path of
  the coupling's target) or ``recorded`` (``path`` to a CSV of t, f_1..f_m);
* ``[slave_forces]``: ``type = "sines"`` as above (Section 7.4's environment torques);
* ``[[walls]]``: ``arm`` (slave|master), ``type`` (box|half_space), ``stiffness``, ``damping``,
  and ``center``/``half`` or ``point``/``normal``, or for a box ``corner`` and ``size`` (signed
  extents from the corner); ``frame = "master"`` gives a slave wall in master coordinates,
  mapped through ``[mapping]``;
* ``[channel]``: ``delay`` [s], ``jitter`` [s], ``loss`` (probability), ``seed``;
* ``[options]``: ``saturate``, ``hard_stops``.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from controllers import GainError
from controllers.force_observer import ForceObserver
from controllers.passive_decomposition import PassiveDecompositionLaw
from controllers.trajectories import min_jerk
from robots import get_robot
from robots.pair import PairRobot
from sim import HardStops
from sim.channel import Channel, ChannelError
from sim.environment import Box, Environment, HalfSpace, WallError
from sim.operator import (
    OperatorError,
    RecordedForce,
    SinusoidalForces,
    TaskMapping,
    VirtualCoupling,
)
from sim.teleop import Teleop

TELEOP_KEYS = {
    "id", "title", "thesis", "notes", "kind", "master", "slave", "q0_master", "q0_slave", "duration",
    "rate", "dt", "method", "law", "gains", "subtasks", "mapping", "observer", "operator", "slave_forces",
    "walls", "channel", "options",
}


class TargetPath:
    """t -> the position row of a trajectory (the coupling's moving target); ``traj`` is kept
    so that compiled code can evaluate it."""

    def __init__(self, traj: Any):
        self.traj = traj

    def __call__(self, t: float) -> np.ndarray:
        return self.traj(t)[0]


def build_teleop(data: dict[str, Any], source: str, error: type[ValueError]) -> dict[str, Any]:
    """The :class:`sim.teleop.Teleop`, q0 and duration of a teleop scenario, all validated."""
    unknown = set(data) - TELEOP_KEYS
    if unknown:
        raise error(f"{source}: unknown keys {sorted(unknown)}; valid keys: {', '.join(sorted(TELEOP_KEYS))}")
    try:
        master = get_robot(str(data.get("master")))
        slave = get_robot(str(data.get("slave")))
        pair = PairRobot(master, slave)
        q1 = master.check_within_limits(data.get("q0_master", master.home))
        q2 = slave.check_within_limits(data.get("q0_slave", slave.home))
        mapping = _mapping(data.get("mapping"), master.fk(q1), slave.fk(q2), master.m, error)
        law = _law(data, pair, mapping, error)
        setup = Teleop(
            pair, law,
            rate=_pos(data, "rate", 1000.0, error), dt=_pos(data, "dt", 1e-3, error),
            method=str(data.get("method", "rk4")),
            saturate=bool(data.get("options", {}).get("saturate", False)),
            stops=HardStops(enabled=bool(data.get("options", {}).get("hard_stops", True))),
        )
        _operator(setup, data, master.fk(q1), source, error)
        if "slave_forces" in data:
            setup.slave_forces = _sines(data["slave_forces"], "slave_forces", error)
        _walls(setup, data.get("walls", []), mapping, error)
        if "observer" in data:
            setup.observer = ForceObserver(master, data["observer"])
        ch = dict(data.get("channel", {}))
        bad = set(ch) - {"delay", "jitter", "loss", "seed"}
        if bad:
            raise error(f"channel: unknown keys {sorted(bad)}; valid: delay, jitter, loss, seed")
        seed = int(ch.pop("seed", 0))
        setup.to_slave = Channel(**ch, seed=seed)
        setup.to_master = Channel(**ch, seed=seed + 1)
    except GainError:
        raise
    except (WallError, OperatorError, ChannelError) as exc:
        raise error(str(exc)) from None
    return {"kind": "teleop", "setup": setup, "q0": np.concatenate([q1, q2]),
            "duration": _pos(data, "duration", 10.0, error), "law": law, "robot": pair}


def _pos(d: dict[str, Any], key: str, default: float, error: type[ValueError]) -> float:
    v = d.get(key, default)
    if isinstance(v, bool) or not isinstance(v, int | float) or not np.isfinite(v) or v <= 0:
        raise error(f"{key} = {v!r}: allowed a finite number > 0")
    return float(v)


def _mapping(spec: Any, xm0: np.ndarray, xs0: np.ndarray, m: int, error: type[ValueError]) -> TaskMapping | None:
    if spec is None:
        return None
    spec = dict(spec)
    typ = spec.pop("type", "coordinating")
    if typ != "coordinating":
        raise error(f"mapping.type = {typ!r}; allowed: coordinating")
    R = None
    if "rotation_deg" in spec:
        if m != 2:
            raise error("mapping.rotation_deg is for planar (m = 2) tasks")
        a = np.radians(float(spec.pop("rotation_deg")))
        R = np.array([[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]])
    scale = spec.pop("scale", 1.0)
    if spec:
        raise error(f"mapping: unknown keys {sorted(spec)}; valid: type, scale, rotation_deg")
    try:
        return TaskMapping.coordinating(xm0, xs0, R, float(scale))
    except (OperatorError, TypeError, ValueError) as exc:
        raise error(f"mapping: {exc}") from None


def _law(data: dict[str, Any], pair: PairRobot, mapping: Any, error: type[ValueError]) -> PassiveDecompositionLaw:
    from teletune.scenario import SUBTASK_TYPES

    spec = dict(data.get("law", {}))
    typ = spec.pop("type", "passive-decomposition")
    if typ != "passive-decomposition":
        raise error(f"law.type = {typ!r}; allowed for teleop: passive-decomposition")
    subs = data.get("subtasks", [])
    if len(subs) > 1:
        raise error("a teleop scenario takes at most one sub-task (the g of (8.20))")
    subtask = None
    for st in subs:
        st = dict(st)
        kind = st.pop("type", None)
        if kind not in SUBTASK_TYPES:
            raise error(f"subtasks[0].type = {kind!r}; allowed: {', '.join(SUBTASK_TYPES)}")
        subtask = SUBTASK_TYPES[kind](**st)
    try:
        return PassiveDecompositionLaw(pair, data.get("gains", {}), subtask=subtask, mapping=mapping, **spec)
    except TypeError as exc:
        raise error(f"law: {exc}") from None


def _sines(spec: dict[str, Any], where: str, error: type[ValueError]) -> SinusoidalForces:
    spec = dict(spec)
    if spec.pop("type", "sines") != "sines":
        raise error(f"{where}.type: allowed sines")
    preset = spec.pop("preset", None)
    if preset is not None:
        if preset != "section_7_4":
            raise error(f"{where}.preset = {preset!r}; allowed: section_7_4")
        return SinusoidalForces.section_7_4_master() if where == "operator" else SinusoidalForces.section_7_4_slave()
    return SinusoidalForces(spec.get("amplitude", []), spec.get("frequency", 1.0), spec.get("phase", []))


def _operator(setup: Teleop, data: dict[str, Any], xm0: np.ndarray, source: str, error: type[ValueError]) -> None:
    spec = data.get("operator")
    if spec is None:
        return
    spec = dict(spec)
    typ = spec.get("type")
    master = setup.pair.master
    if typ == "sines":
        setup.operator = _sines(spec, "operator", error)
    elif typ == "coupling":
        pts = [xm0 if (isinstance(p, str) and p == "start") else np.asarray(p, float) for p in spec.get("waypoints", ["start"])]
        times = spec.get("times", [0.0] * len(pts))
        setup.coupling = VirtualCoupling(master, pts[0], spec.get("stiffness", 50.0), spec.get("damping", 1.0))
        if len(pts) > 1:
            setup.coupling_target = TargetPath(min_jerk(pts, times))
    elif typ == "recorded":
        path = Path(str(spec.get("path", "")))
        if not path.is_absolute():
            path = Path(source).parent / path
        setup.operator = RecordedForce(master, path)
    else:
        raise error(f"operator.type = {typ!r}; allowed: sines, coupling, recorded")


def _walls(setup: Teleop, walls: list[dict[str, Any]], mapping: TaskMapping | None, error: type[ValueError]) -> None:
    envs = {"slave": Environment(setup.pair.slave), "master": Environment(setup.pair.master)}
    for i, w in enumerate(walls):
        w = dict(w)
        arm = w.pop("arm", "slave")
        if arm not in envs:
            raise error(f"walls[{i}].arm = {arm!r}; allowed: slave, master")
        frame = w.pop("frame", arm)
        name = str(w.pop("name", f"wall{i}"))
        typ = w.pop("type", "box")
        mp = TaskMapping(np.zeros(setup.pair.master.m))  # identity
        if frame == "master" and arm == "slave":
            mp = mapping or mp
            if typ == "box" and not np.allclose(mp.R, np.eye(len(mp.offset))):
                raise error(f"walls[{i}]: a box given in the master's frame needs a mapping without rotation")
        elif frame != arm:
            raise error(f"walls[{i}].frame = {frame!r}; allowed: {arm} or master")
        try:
            if typ == "box":
                if "corner" in w:
                    corner, size = np.asarray(w.pop("corner"), float), np.asarray(w.pop("size"), float)
                    w["center"], w["half"] = corner + size / 2, np.abs(size) / 2
                w["center"] = mp.to_slave(np.asarray(w["center"], float))
                w["half"] = mp.scale * np.asarray(w["half"], float)
                envs[arm].add(name, Box(**w))
            elif typ == "half_space":
                w["point"] = mp.to_slave(np.asarray(w["point"], float))
                w["normal"] = mp.R @ np.asarray(w["normal"], float)
                envs[arm].add(name, HalfSpace(**w))
            else:
                raise error(f"walls[{i}].type = {typ!r}; allowed: box, half_space")
        except (TypeError, KeyError) as exc:
            raise error(f"walls[{i}]: {exc}") from None
    if envs["slave"].walls:
        setup.environment = envs["slave"]
    if envs["master"].walls:
        setup.fixtures = envs["master"]
