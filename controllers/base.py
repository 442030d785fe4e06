"""The control-law interface shared by every law, and the gain schema.

A law is a pure computation (computed apart from acting):

    (t, q, qd, ref, z)  ->  LawOutput(tau, zdot, diag)

* ``t`` time [s]; ``q``, ``qd`` measured joint positions [rad] and rates [rad/s], shape (n,);
* ``ref`` the reference, shape (k, d): row 0 the desired value, row j its j-th time derivative
  (task-space laws: d = m, x_d and derivatives in [m], [m/s], ...; joint-space laws: d = n);
* ``z`` the law's internal state, shape (n_z,) (parameter estimates, integrals, observers);
* ``tau`` joint torque [N m], shape (n,); ``zdot`` dz/dt, shape (n_z,);
* ``diag`` named diagnostics (errors, sub-task values, Lyapunov functions, ...), scalars or
  arrays, recorded by the simulator and streamed as the worker's telemetry.

The same law runs in the continuous simulator (zdot integrated with the plant), in the sampled
simulator and realtime loop (z advanced once per sample), and in tests. Only the loop applies
torques to a device.

Gains: each law declares its gains as a tuple of :class:`GainSpec` (name, unit, range, default,
size). That one declaration drives validation (:meth:`GainSchema.validate`), the pydantic model
used by the REST API (:meth:`GainSchema.model`) and the dashboard's sliders
(:meth:`GainSchema.describe`).

Options: each law declares its other settings (adaptive or not, the null-space variant, the
projector, ...) as a frozen pydantic model, ``Law.Options``, beside its gains.
:meth:`Law.from_options` builds the law from (robot, gains, options, sub-tasks); the registry
``controllers.LAWS`` maps each law's name to its class, and the scenario models are built from
it (``scenarios``).
"""

from __future__ import annotations

import dataclasses
import math
from abc import ABC, abstractmethod
from collections.abc import Mapping, Sequence
from functools import cached_property
from typing import TYPE_CHECKING, Any, ClassVar

import numpy as np
import pydantic
from numpy.typing import NDArray

if TYPE_CHECKING:
    from robots import Robot

Array = NDArray[np.float64]


class LawError(ValueError):
    """A law's options, sub-tasks or robot do not fit it: the message names the option, the
    value and what is allowed (a bad gain is a :class:`GainError`)."""


class GainError(ValueError):
    """A bad gain: names the gain, the value and what is allowed."""

    def __init__(self, law: str, name: str, value: Any, allowed: str):
        self.law, self.name, self.value, self.allowed = law, name, value, allowed
        super().__init__(f"{law}: gain {name!r} = {value!r} is not allowed; {allowed}")


@dataclasses.dataclass(frozen=True)
class GainSpec:
    """One gain of a law.

    size: 1 for a scalar, otherwise the length of the vector (the diagonal of a diagonal gain
    matrix such as alpha = diag(...) or K_r = diag(...)); "n", "m", "p" and "pk" stand for the
    robot's joint count, task size, dynamic and kinematic parameter counts, resolved per robot.
    """

    name: str
    unit: str
    lo: float
    hi: float
    default: float | Sequence[float]
    size: int | str = 1
    description: str = ""
    equation: str = ""
    log_scale: bool = False

    def resolve(self, robot: Robot | None) -> int:
        if isinstance(self.size, int):
            return self.size
        if robot is None:
            raise ValueError(f"gain {self.name} has size {self.size!r}, which needs a robot")
        return {"n": robot.n, "m": robot.m, "p": robot.p, "pk": len(robot.kin_names)}[self.size]


class GainSchema:
    """The gains of one law, resolved for one robot."""

    def __init__(self, law: str, specs: Sequence[GainSpec], robot: Robot | None = None):
        self.law = law
        self.specs = tuple(specs)
        self.by_name = {s.name: s for s in self.specs}
        self.sizes = {s.name: s.resolve(robot) for s in self.specs}

    def names(self) -> list[str]:
        return [s.name for s in self.specs]

    def allowed(self, spec: GainSpec) -> str:
        size = self.sizes[spec.name]
        shape = "a number" if size == 1 else f"a number or a list of {size} numbers"
        return f"allowed: {shape}, each finite in [{spec.lo:g}, {spec.hi:g}] {spec.unit}".rstrip()

    def listing(self) -> str:
        """One line per gain: name, size, range, unit, default (for error messages and CLIs)."""
        rows = []
        for s in self.specs:
            size = self.sizes[s.name]
            sz = "" if size == 1 else f"[{size}]"
            rows.append(f"  {s.name}{sz}: [{s.lo:g}, {s.hi:g}] {s.unit} (default {s.default})".rstrip())
        return "\n".join(rows)

    def defaults(self) -> dict[str, Array | float]:
        return {s.name: self._coerce(s, s.default) for s in self.specs}

    def _coerce(self, spec: GainSpec, value: Any) -> Array | float:
        size = self.sizes[spec.name]
        try:
            arr = np.asarray(value, dtype=float)
        except (TypeError, ValueError):
            raise GainError(self.law, spec.name, value, self.allowed(spec)) from None
        if arr.ndim == 0 and size > 1:
            arr = np.full(size, float(arr))
        if (size == 1 and arr.ndim != 0 and arr.shape != (1,)) or (size > 1 and arr.shape != (size,)):
            raise GainError(self.law, spec.name, value, self.allowed(spec))
        if not np.all(np.isfinite(arr)) or np.any(arr < spec.lo) or np.any(arr > spec.hi):
            raise GainError(self.law, spec.name, value, self.allowed(spec))
        return float(arr.reshape(-1)[0]) if size == 1 else arr.copy()

    def validate(self, values: Mapping[str, Any] | None = None, base: Mapping[str, Any] | None = None) -> dict[str, Any]:
        """Return a full, validated gain dict: ``base`` (default: the defaults) updated by
        ``values``. Unknown names raise :class:`GainError` listing the valid ones; nothing is
        changed on error."""
        out = dict(self.defaults() if base is None else base)
        for name, value in (values or {}).items():
            spec = self.by_name.get(name)
            if spec is None:
                raise GainError(
                    self.law, name, value, "unknown gain; valid gains:\n" + self.listing()
                )
            out[name] = self._coerce(spec, value)
        return out

    @cached_property
    def model(self) -> type[pydantic.BaseModel]:
        """A pydantic model of partial gain updates (every field optional), finite-only."""
        fields: dict[str, Any] = {}
        for s in self.specs:
            size = self.sizes[s.name]
            num = pydantic.confloat(ge=s.lo, le=s.hi, allow_inf_nan=False)
            typ: Any = num if size == 1 else (num | pydantic.conlist(num, min_length=size, max_length=size))
            fields[s.name] = (
                typ | None,
                pydantic.Field(default=None, description=f"{s.description} [{s.unit}] {s.equation}".strip()),
            )
        cls = pydantic.create_model(
            f"{self.law.title().replace('-', '').replace('_', '')}Gains",
            __config__=pydantic.ConfigDict(extra="forbid", defer_build=True),
            **fields,
        )
        return cls

    def describe(self) -> list[dict[str, Any]]:
        """JSON-ready schema: what the REST API publishes and the sliders are built from."""
        out = []
        for s in self.specs:
            d = self._coerce(s, s.default)
            out.append({
                "name": s.name, "unit": s.unit, "min": s.lo, "max": s.hi,
                "default": d.tolist() if isinstance(d, np.ndarray) else d,
                "size": self.sizes[s.name], "description": s.description,
                "equation": s.equation, "log_scale": s.log_scale,
                "step": _nice_step(s.lo, s.hi),
            })
        return out


def _nice_step(lo: float, hi: float) -> float:
    span = hi - lo
    return 10.0 ** math.floor(math.log10(span / 1000.0)) if span > 0 else 1.0


@dataclasses.dataclass(frozen=True)
class LawOutput:
    """What a law returns: torque (n,) [N m], state derivative (n_z,), named diagnostics."""

    tau: Array
    zdot: Array
    diag: Mapping[str, Any] = dataclasses.field(default_factory=dict)


#: the configuration of every option model: frozen, unknown keys rejected (with their path)
OPTIONS_CONFIG = pydantic.ConfigDict(extra="forbid", frozen=True, defer_build=True)


class NoOptions(pydantic.BaseModel):
    """The options of a law that has none."""

    model_config = OPTIONS_CONFIG


class Law(ABC):
    """Base class of the control laws (see module docstring)."""

    #: registry name, e.g. "ch3-null-space"
    name: str = "law"
    #: the law's options (besides gains), a frozen pydantic model; see :meth:`from_options`
    Options: ClassVar[type[pydantic.BaseModel]] = NoOptions
    #: how many sub-tasks the law takes: (least, most)
    subtask_count: ClassVar[tuple[int, int]] = (0, 0)
    #: one line for listings (GET /api/controllers, teletune)
    summary: ClassVar[str] = ""
    #: the law's stability conditions, as the thesis states them: (equation, text) pairs
    #: (published by GET /api/controllers and shown beside the sliders)
    conditions: ClassVar[tuple[tuple[str, str], ...]] = ()
    #: gain declarations
    gain_specs: tuple[GainSpec, ...] = ()
    #: the reference this law needs: "task" (d = m) or "joint" (d = n)
    ref_space: str = "task"
    #: number of reference derivatives needed beyond the value (k = ref_order + 1 rows)
    ref_order: int = 1

    def __init__(self, robot: Robot, gains: Mapping[str, Any] | None = None):
        self.robot = robot
        self.schema = GainSchema(self.name, self.gain_specs, robot)
        self.gains = self.schema.validate(gains)

    @classmethod
    def from_options(cls, robot: Any, gains: Mapping[str, Any] | None, options: pydantic.BaseModel | None = None,
                     subtasks: Sequence[Any] = (), **context: Any) -> Law:
        """The law on ``robot`` with ``gains``, ``options`` (an instance of :attr:`Options`;
        default: its defaults) and ``subtasks``. ``context`` carries what a scenario builds
        around the law (the teleoperation laws take ``mapping``). Errors name what is wrong."""
        opts = cls.Options() if options is None else options
        if not isinstance(opts, cls.Options):
            raise TypeError(f"{cls.name}: options must be {cls.Options.__name__}, got {type(opts).__name__}")
        lo, hi = cls.subtask_count
        if not lo <= len(subtasks) <= hi:
            allowed = "no sub-tasks" if hi == 0 else f"{lo} to {hi} sub-tasks" if lo != hi else f"{lo} sub-task(s)"
            raise LawError(f"law {cls.name!r} takes {allowed}, got {len(subtasks)}")
        return cls._from_options(robot, gains, opts, tuple(subtasks), context)

    @classmethod
    def _from_options(cls, robot: Any, gains: Mapping[str, Any] | None, opts: pydantic.BaseModel,
                      subtasks: tuple[Any, ...], context: dict[str, Any]) -> Law:
        return cls(robot, gains, **opts.model_dump())  # type: ignore[call-arg]

    @classmethod
    def describe(cls, robot: Robot | None = None) -> dict[str, Any]:
        """JSON-ready: name, summary, reference, options schema and (with a robot, which fixes
        the gain sizes) the gain schema."""
        out: dict[str, Any] = {
            "name": cls.name, "summary": cls.summary, "ref_space": cls.ref_space, "ref_order": cls.ref_order,
            "subtasks": list(cls.subtask_count), "options": cls.Options.model_json_schema(),
        }
        if robot is not None:
            out["gains"] = GainSchema(cls.name, cls.gain_specs, robot).describe()
        return out

    # -- the sampled loop's bound (the one home of it: the command line and the dashboard ask) --
    #: the joint damping gains the bound is on, by preference: the first the law has, per rad
    zoh_gains: ClassVar[tuple[str, ...]] = ("Kr", "Kd", "K")
    #: beyond this the held loop is unstable
    zoh_limit: ClassVar[float] = 2.0

    def zoh_gain(self) -> str | None:
        """The gain :meth:`zoh_number` is on: the first of :attr:`zoh_gains` this law has with a
        unit per radian (a joint damping: K_r of Chapters 3-5, K_d of joint PD); None if none."""
        specs = {s.name: s for s in self.gain_specs}
        for name in self.zoh_gains:
            spec = specs.get(name)
            if spec is not None and name in self.gains and "rad" in spec.unit:
                return name
        return None

    def zoh_number(self, q: Array, rate: float, gains: Mapping[str, Any] | None = None) -> float | None:
        """lambda_max(M(q)^-1 K) T [-] at q [rad], T = 1/rate [s], K = diag of the joint damping
        gain (:meth:`zoh_gain`; from ``gains`` where given, e.g. a slider's value, else the
        law's): with a zero-order hold, the r-dynamics M r_dot = -K r + ... are unstable beyond
        :attr:`zoh_limit` (docs/model-notes.md: K_r = 3 on the RRR arm gives about 3.5 at 1
        kHz). None for a law without such a gain."""
        name = self.zoh_gain()
        if name is None:
            return None
        value = (gains or {}).get(name, self.gains[name])
        K = np.diag(np.broadcast_to(np.asarray(value, float), (self.robot.n,)))
        lam = np.linalg.eigvals(np.linalg.solve(self.robot.mass(np.asarray(q, float)), K)).real
        return float(np.max(lam)) / float(rate)

    # -- the pure computation ------------------------------------------------------------------
    @abstractmethod
    def compute(self, t: float, q: Array, qd: Array, ref: Array, z: Array) -> LawOutput:
        """Torque, internal-state derivative and diagnostics (see module docstring)."""

    @property
    def n_z(self) -> int:
        """Size of the internal state."""
        return 0

    def initial_state(self, q0: Array | None = None, qd0: Array | None = None, ref0: Array | None = None) -> Array:
        """z(0), shape (n_z,). Laws whose state starts from the initial measurement (e.g. r(0)
        in (5.14)) use q0, qd0 and the reference at t = 0; the simulator passes them."""
        return np.zeros(self.n_z)

    def state_names(self) -> list[str]:
        return [f"z{i}" for i in range(self.n_z)]

    def with_gains(self, updates: Mapping[str, Any]) -> Law:
        """A copy with some gains changed (validated; the original is untouched)."""
        new = type(self).__new__(type(self))
        new.__dict__.update(self.__dict__)
        new.gains = self.schema.validate(updates, base=self.gains)
        return new

    @property
    def ref_dim(self) -> int:
        return self.robot.m if self.ref_space == "task" else self.robot.n

    def __repr__(self) -> str:
        return f"<{type(self).__name__} {self.name!r} on {self.robot.name!r}>"


#: sixth-order central difference: offsets (in steps) and weights of f'(0) ~ sum w_j f(j h) / h
_FD6_OFFSETS = np.array([-3.0, -2.0, -1.0, 1.0, 2.0, 3.0])
_FD6_WEIGHTS = np.array([-1.0, 9.0, -45.0, 45.0, -9.0, 1.0]) / 60.0


def rate_along(fn: Any, q: Array, qd: Array, ref: Array, step: float = 2e-3, rtol: float = 1e-10,
               halvings: int = 8) -> Array:
    """d/dt of ``fn(q, x_d, xdot_d)`` along the motion: theta moving at thetadot and the
    reference along its derivatives, by sixth-order central differences with step control.

    ``fn`` may depend on theta [rad], x_d and xdot_d (rows 0 and 1 of ``ref``); the path is
    s -> (q + s qd, x_d + s xdot_d, xdot_d + s xddot_d), whose derivative at s = 0 is the total
    time derivative. The first step [s] moves theta by at most ``step`` rad. The step is then
    halved while the estimate changes (truncation error O(h^6): each halving divides it by 64)
    and until the change is below ``rtol`` relative, or stops improving (rounding, which grows
    as 1/h, has taken over). The result is the finest estimate that still improved: its
    truncation error is about the last change / 64, so the default 1e-10 gives about 1e-12
    relative (on smooth functions of order one), in 12 evaluations of ``fn`` where 1e-13 took
    18 on the Panda (the law's torque then changes by 1e-15 relative). Used by the laws' NumPy references for
    r_a-dot of (3.8) and d/dt J-bar^-1 (...) of (4.13), instead of the kernels' complex step.
    """
    q, qd = np.asarray(q, float), np.asarray(qd, float)
    r = np.asarray(ref, float)

    def diff(h: float) -> Array:
        acc = np.zeros(0)
        for s, w in zip(_FD6_OFFSETS * h, _FD6_WEIGHTS, strict=True):
            v = w * np.asarray(fn(q + s * qd, r[0] + s * r[1], r[1] + s * r[2]), float)
            acc = v if acc.size == 0 else acc + v
        return acc / h

    h = step / max(1.0, float(np.abs(qd).max(initial=0.0)))
    best = diff(h)
    change = np.inf
    for _ in range(halvings):
        h *= 0.5
        finer = diff(h)
        c = float(np.abs(finer - best).max(initial=0.0))
        if c >= change:  # no longer improving: rounding dominates
            break
        best, change = finer, c
        if c <= rtol * max(1.0, float(np.abs(finer).max(initial=0.0))):
            break
    return best


def require_non_redundant(law_name: str, robot: Robot) -> None:
    """The laws with a square Jacobian (Chapters 5-6) need n = m."""
    if robot.n != robot.m:
        raise LawError(f"{law_name} is for non-redundant arms (n = m); {robot.name} has n = {robot.n}, m = {robot.m}")
