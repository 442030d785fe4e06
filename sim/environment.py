"""Virtual walls in a robot's task space: the spring-damper (8.25) on penetration, J^T f on the
joints (8.26).

A wall is a half-space (a point on its surface and an outward normal, pointing into free space)
or an axis-aligned box (centre and half-extents; the outside is free space). With penetration
depth p >= 0 along the outward normal n and penetration rate p_dot:

.. math:: f = (K_s p + K_d \\dot p)\\, n \\;(8.25),\\qquad \\tau = J^T f \\;(8.26)

The force acts only in contact and never pulls: K_s p + K_d p_dot is clipped at zero, so the
damper cannot hold the end-effector in the wall as it leaves.

Switching a wall on while the end-effector is inside it gives no force step: the wall arms only
once the end-effector has been outside it, so contact starts after an approach from free space.
Walls can be added, moved, resized and removed between calls (:class:`Environment`).

Passivity of a sampled wall (Colgate and Schenkel): a virtual spring K and damper B rendered at
period T are passive when the device's physical damping b satisfies b > K T / 2 + |B|.
:meth:`Wall.passivity` reports it.
"""

from __future__ import annotations

import dataclasses
from typing import TYPE_CHECKING, Annotated, Any, Literal

import numpy as np
import pydantic
from pydantic import FiniteFloat

from controllers.lazy import lazy_import

if TYPE_CHECKING:
    from robots import Robot

    from . import plant_kernels as _plant
else:
    _plant = lazy_import("sim.plant_kernels")  # the compiled plant: loaded when a wall is first packed

Array = np.ndarray


class WallError(ValueError):
    """A bad wall: names the field, the value and what is allowed."""


def _vec(name: str, v: Any, m: int) -> Array:
    a = np.asarray(v, float)
    if a.shape != (m,) or not np.all(np.isfinite(a)):
        raise WallError(f"{name} must be {m} finite numbers, got {v!r}")
    return a


@dataclasses.dataclass
class Wall:
    """Base of the walls. stiffness K_s [N/m], damping K_d [N s/m] (scalars, >= 0)."""

    stiffness: float = 100.0
    damping: float = 1.0
    enabled: bool = True
    armed: bool = dataclasses.field(default=False, init=False)

    def __post_init__(self) -> None:
        for name in ("stiffness", "damping"):
            v = getattr(self, name)
            if not isinstance(v, int | float) or not np.isfinite(v) or v < 0:
                raise WallError(f"wall {name} must be a finite number >= 0, got {v!r}")

    def penetration(self, x: Array) -> tuple[float, Array]:
        """Depth p >= 0 [m] and the outward unit normal at the nearest surface point."""
        raise NotImplementedError

    def force(self, x: Array, xd: Array) -> Array:
        """Task-space force on the end-effector [N], shape (m,) (8.25)."""
        p, n = self.penetration(x)
        if p <= 0.0:
            self.armed = True  # free space reached: contact may start from here
            return np.zeros_like(x)
        if not (self.enabled and self.armed):
            return np.zeros_like(x)
        p_dot = -float(xd @ n)  # moving against the normal deepens the penetration
        mag = max(self.stiffness * p + self.damping * p_dot, 0.0)  # never pulls
        return mag * n

    def row(self) -> Array:
        """This wall as one row of the compiled elements (``sim.plant_kernels.ELEM_COLS``)."""
        r = np.zeros(_plant.ELEM_COLS)
        r[1:5] = [float(self.enabled), float(self.armed), self.stiffness, self.damping]
        return r

    def passivity(self, rate_hz: float, device_damping: float) -> dict[str, Any]:
        """Colgate-Schenkel: passive when b > K T / 2 + |B| (b the device's damping [N s/m])."""
        need = self.stiffness / (2.0 * rate_hz) + abs(self.damping)
        return {"passive": bool(device_damping > need), "required_damping": need, "device_damping": device_damping}


@dataclasses.dataclass
class HalfSpace(Wall):
    """Free space is {x : (x - point) . normal >= 0}."""

    point: Any = None
    normal: Any = None

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.point is None or self.normal is None:
            raise WallError("HalfSpace needs point and normal")
        self.point = np.asarray(self.point, float)
        n = np.asarray(self.normal, float)
        if not np.all(np.isfinite(n)) or np.linalg.norm(n) == 0:
            raise WallError(f"normal must be a non-zero finite vector, got {self.normal!r}")
        self.normal = n / np.linalg.norm(n)

    def penetration(self, x: Array) -> tuple[float, Array]:
        return max(-float((x - self.point) @ self.normal), 0.0), self.normal

    def row(self) -> Array:
        r = super().row()
        m = len(self.point)
        r[0] = _plant.HALF_SPACE
        r[5 : 5 + m], r[8 : 8 + m] = self.point, self.normal
        return r


@dataclasses.dataclass
class Box(Wall):
    """A solid axis-aligned box (centre, half-extents [m]); free space is outside it."""

    center: Any = None
    half: Any = None

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.center is None or self.half is None:
            raise WallError("Box needs center and half")
        self.center = np.asarray(self.center, float)
        self.half = np.asarray(self.half, float)
        if self.half.shape != self.center.shape or np.any(self.half <= 0) or not np.all(np.isfinite(self.half)):
            raise WallError(f"half extents must be > 0 and match the centre, got {self.half!r}")

    def penetration(self, x: Array) -> tuple[float, Array]:
        d = x - self.center
        gap = self.half - np.abs(d)  # > 0 on every axis when inside
        if np.any(gap <= 0):
            return 0.0, np.zeros_like(x)
        k = int(np.argmin(gap))  # leave through the nearest face
        n = np.zeros_like(x)
        n[k] = 1.0 if d[k] >= 0 else -1.0
        return float(gap[k]), n

    def row(self) -> Array:
        r = super().row()
        m = len(self.center)
        r[0] = _plant.BOX
        r[5 : 5 + m], r[8 : 8 + m] = self.center, self.half
        return r


# -- the walls as data: scenario files, worker commands and REST bodies -----------------------
_NonNeg = Annotated[float, pydantic.Field(ge=0.0, allow_inf_nan=False)]
_Vec = tuple[FiniteFloat, ...]


class _WallModel(pydantic.BaseModel):
    model_config = pydantic.ConfigDict(extra="forbid", frozen=True, defer_build=True)
    stiffness: _NonNeg = pydantic.Field(100.0, description="K_s of (8.25) [N/m]")
    damping: _NonNeg = pydantic.Field(1.0, description="K_d of (8.25) [N s/m]")
    enabled: bool = True

    def build(self) -> Wall:
        """The wall (validated again by its class: e.g. a zero normal is refused)."""
        raise NotImplementedError


class BoxModel(_WallModel):
    """A box wall: ``center`` and ``half`` extents [m], or ``corner`` and signed ``size`` (the
    extents from the corner), converted to center and half."""

    type: Literal["box"] = "box"
    center: _Vec
    half: _Vec

    @pydantic.model_validator(mode="before")
    @classmethod
    def _from_corner(cls, data: Any) -> Any:
        if isinstance(data, dict) and ("corner" in data or "size" in data):
            data = dict(data)
            try:
                corner, size = np.asarray(data.pop("corner"), float), np.asarray(data.pop("size"), float)
            except (KeyError, TypeError, ValueError):
                raise ValueError("a box from a corner needs corner and size, finite vectors of one length") from None
            if corner.shape != size.shape or corner.ndim != 1:
                raise ValueError(f"corner and size must be vectors of one length, got {corner.tolist()} and {size.tolist()}")
            data["center"], data["half"] = (corner + size / 2).tolist(), (np.abs(size) / 2).tolist()
        return data

    def build(self) -> Wall:
        return Box(stiffness=self.stiffness, damping=self.damping, enabled=self.enabled, center=list(self.center),
                   half=list(self.half))


class HalfSpaceModel(_WallModel):
    """A half-space wall: a ``point`` on its surface and the outward ``normal`` (into free space)."""

    type: Literal["half_space"]
    point: _Vec
    normal: _Vec

    def build(self) -> Wall:
        return HalfSpace(stiffness=self.stiffness, damping=self.damping, enabled=self.enabled, point=list(self.point),
                         normal=list(self.normal))


#: a wall as data: a box (the default type) or a half-space
WallModel = Annotated[
    Annotated[BoxModel, pydantic.Tag("box")] | Annotated[HalfSpaceModel, pydantic.Tag("half_space")],
    pydantic.Discriminator(lambda v: v.get("type", "box") if isinstance(v, dict) else getattr(v, "type", "box")),
]
WALL_ADAPTER: pydantic.TypeAdapter[Any] = pydantic.TypeAdapter(WallModel, config=pydantic.ConfigDict(defer_build=True))


def wall_from(data: Any) -> Wall:
    """The wall a dict (or a wall model) describes; a bad one raises :class:`WallError` naming
    the field and what is allowed."""
    try:
        model = data if isinstance(data, _WallModel) else WALL_ADAPTER.validate_python(data)
    except pydantic.ValidationError as exc:
        raise WallError(_validation_message(exc)) from None
    return model.build()


def _validation_message(exc: pydantic.ValidationError) -> str:
    parts = []
    for e in exc.errors():
        if e["type"] == "union_tag_invalid":
            parts.append(f"wall type = {e['ctx']['tag']!r}; allowed: box, half_space")
            continue
        loc = ".".join(str(p) for p in e["loc"][1:])  # after the union's tag
        parts.append(f"{loc or 'wall'}: {e['msg']} (got {e.get('input')!r})")
    return "; ".join(parts)


#: the wall fields whose change keeps a wall's arming (see :meth:`Environment.update`)
RETUNE_FIELDS = frozenset({"stiffness", "damping"})


class Environment:
    """The walls around one arm; ``joint_torque`` is the tau_ext of the simulator (8.26)."""

    def __init__(self, robot: Robot):
        self.robot = robot
        self.walls: dict[str, Wall] = {}

    def add(self, name: str, wall: Wall) -> None:
        if name in self.walls:
            raise WallError(f"a wall named {name!r} exists; walls: {', '.join(self.walls)}")
        wall.armed = False  # armed once the end-effector is seen outside it
        self.walls[name] = wall

    def update(self, name: str, **fields: Any) -> Wall:
        """Move, resize or retune a wall (e.g. ``point=``, ``half=``, ``stiffness=``).

        Moving, resizing or enabling it disarms it until the end-effector is next outside, so a
        wall moved onto the end-effector gives no force step. Retuning only its stiffness or
        damping keeps its arming: a wall in contact stays in contact and its force changes to
        the new K_s p + K_d p_dot (a step of the size the user asked for)."""
        old = self.walls.get(name)
        if old is None:
            raise WallError(f"no wall named {name!r}; walls: {', '.join(self.walls) or 'none'}")
        kw = {f.name: getattr(old, f.name) for f in dataclasses.fields(old) if f.init}
        unknown = set(fields) - set(kw)
        if unknown:
            raise WallError(f"unknown wall fields {sorted(unknown)}; allowed: {', '.join(kw)}")
        kw.update(fields)
        new = type(old)(**kw)  # validated like a new wall; the old one stays on error
        new.armed = old.armed and set(fields) <= RETUNE_FIELDS
        self.walls[name] = new
        return new

    def remove(self, name: str) -> Wall:
        try:
            return self.walls.pop(name)
        except KeyError:
            raise WallError(f"no wall named {name!r}; walls: {', '.join(self.walls) or 'none'}") from None

    def pack(self) -> Array:
        """The walls as compiled element rows (k, ELEM_COLS), port 0 (environment); with
        :meth:`unpack_armed` the plant's arming is carried back after a step."""
        for w in self.walls.values():
            if len(getattr(w, "point", getattr(w, "center", ()))) != self.robot.m:
                raise WallError(f"a wall has the wrong dimension for {self.robot.name} (m = {self.robot.m})")
        rows = [w.row() for w in self.walls.values()]
        return np.ascontiguousarray(np.array(rows).reshape(len(rows), _plant.ELEM_COLS))

    def unpack_armed(self, W: Array) -> None:
        """Carry the plant's arming (column 2 of the rows :meth:`pack` gave) back to the walls;
        ``W`` must be the rows of the walls as they are now."""
        if W.shape[0] != len(self.walls):
            raise WallError(f"{W.shape[0]} element rows for {len(self.walls)} walls")
        for w, r in zip(self.walls.values(), W, strict=True):
            w.armed = bool(r[2] > 0.5)

    def task_force(self, q: Array, qd: Array) -> Array:
        x = self.robot.fk(q)
        xd = self.robot.jacobian(q) @ qd
        f = np.zeros(self.robot.m)
        for w in self.walls.values():
            f += w.force(x, xd)
        return f

    def joint_torque(self, t: float, q: Array, qd: Array) -> Array:
        """tau = J^T f (8.26) [N m], shape (n,)."""
        return self.robot.jacobian(q).T @ self.task_force(q, qd)
