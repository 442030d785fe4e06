"""Scenarios: typed study models, built into robot + law + setup. Imports robots, controllers, sim.

* ``available()``: the built-in scenario ids (TOML files in ``scenarios/builtin/``);
* ``load(ID_OR_PATH)``: a built-in scenario by id, or any TOML file of the same form, as a
  frozen :class:`ArmScenario` or :class:`TeleopScenario` (see :mod:`scenarios.models` for every
  key); ``parse(data)`` does the same for a dict (a REST body);
* ``with_overrides(sc, {"gains.Kr": 5, ...})`` or ``with_overrides(sc, ["gains.Kr=5", ...])``
  (the command line's ``--set``; values are TOML literals): a new, validated scenario;
* ``build(sc)``: the :class:`ArmSetup` or :class:`TeleopSetup` that runs.

A scenario from outside (the server's clients) may name files only inside one directory:
``parse(data, files=ROOT)`` and ``with_overrides(sc, sets, files=ROOT)`` check every file the
result names (:mod:`scenarios.files`: relative, no ``..``, no ``~``, no symlink out) before
anything opens one, and return it with those paths made absolute.

Every error is a :class:`ScenarioError` (or a :class:`controllers.GainError` for a gain, a
:class:`robots.RobotError` for a robot) naming the key, the value and what is allowed; nothing
is changed by a failed override.
"""

from __future__ import annotations

import copy
import tomllib
from collections.abc import Iterable, Mapping
from importlib import resources
from pathlib import Path
from typing import TYPE_CHECKING, Any

import pydantic

from .errors import ScenarioError
from .files import FileRefused, confine, named_files
from .models import SCENARIO, ArmScenario, TeleopScenario

if TYPE_CHECKING:
    from .setups import ArmSetup, TargetPath, TeleopSetup, build

#: loaded from scenarios.setups on first use: building a scenario loads its robots and kernels;
#: loading, parsing and validating one does not (the command line's errors answer at once)
_FROM_SETUPS = {"ArmSetup", "TargetPath", "TeleopSetup", "build"}


def __getattr__(name: str) -> Any:
    if name in _FROM_SETUPS:
        from . import setups

        value = globals()[name] = getattr(setups, name)  # once: later lookups find it here
        return value
    raise AttributeError(f"module 'scenarios' has no attribute {name!r}")


Scenario = ArmScenario | TeleopScenario

#: every tag a discriminated union puts into an error's location (left out of the messages)
_TAGS = {"arm", "teleop"}


def _folder() -> Path:
    return Path(str(resources.files("scenarios") / "builtin"))


def available() -> list[str]:
    """The ids of the built-in scenarios."""
    return sorted(p.stem for p in _folder().glob("*.toml"))


def _resolve_paths(data: dict[str, Any], folder: Path) -> dict[str, Any]:
    """CSV paths (a csv trajectory, a recorded operator) made absolute against ``folder``."""
    for key in ("trajectory", "operator"):
        part = data.get(key)
        if isinstance(part, dict) and isinstance(part.get("path"), str) and not Path(part["path"]).is_absolute():
            data[key] = {**part, "path": str((folder / part["path"]).resolve())}
    return data


def load(id_or_path: str | Path) -> Scenario:
    """A built-in scenario by id, or a TOML file by path."""
    path = Path(id_or_path)
    if not path.suffix:
        path = _folder() / f"{id_or_path}.toml"
        if not path.exists():
            raise ScenarioError(f"unknown scenario {str(id_or_path)!r}; built-in scenarios: {', '.join(available())}")
    try:
        data = tomllib.loads(path.read_text())
    except OSError as exc:
        raise ScenarioError(f"cannot read scenario {path}: {exc}") from None
    except tomllib.TOMLDecodeError as exc:
        raise ScenarioError(f"{path}: not valid TOML: {exc}") from None
    data.setdefault("id", path.stem)
    return parse(_resolve_paths(data, path.parent), where=str(path))


def parse(data: Mapping[str, Any], where: str = "scenario", files: str | Path | None = None) -> Scenario:
    """The scenario model of ``data`` (a dict as in a TOML file or a REST body). ``files``: the
    only directory it may name files in (:func:`scenarios.files.confine`); their paths come back
    absolute. A refused file raises :class:`ScenarioError` (a :class:`FileRefused`)."""
    try:
        sc = SCENARIO.validate_python(dict(data))
    except pydantic.ValidationError as exc:
        raise ScenarioError(f"{where}: {describe_errors(exc, data)}") from None
    return sc if files is None else _confine(sc, files)


def _confine(sc: Scenario, files: str | Path) -> Scenario:
    try:
        return confine(sc, files)  # type: ignore[no-any-return]
    except FileRefused as exc:
        raise ScenarioFileRefused(str(exc), exc.field, exc.value) from None


class ScenarioFileRefused(ScenarioError):
    """A scenario names a file outside the allowed directory: ``field``, ``value`` and the message."""

    def __init__(self, message: str, field: str, value: str):
        super().__init__(message)
        self.field, self.value = field, value


def describe_errors(exc: pydantic.ValidationError, data: Mapping[str, Any] | None = None) -> str:
    """One line per error: the key's path, what is wrong, the value given; unknown top-level
    keys list the valid ones."""
    kind = (data or {}).get("kind", "arm") if isinstance(data, Mapping) else "arm"
    model = TeleopScenario if kind == "teleop" else ArmScenario
    tags = _TAGS | _union_tags()
    by_path: dict[str, list[Any]] = {}
    for e in exc.errors():
        # leave out the unions' tags and the branch names of "a number or a list" unions
        loc = [p for p in e["loc"] if not (isinstance(p, str) and (p in tags or p in _BRANCHES or "[" in p))]
        by_path.setdefault(".".join(str(p) for p in loc) or "scenario", []).append(e)
    lines = []
    for path, errs in by_path.items():
        e = errs[0]
        if e["type"] == "extra_forbidden":
            valid = f"; valid keys: {', '.join(model.model_fields)}" if "." not in path else ""
            lines.append(f"unknown key {path!r}{valid}")
        elif e["type"] == "missing":
            lines.append(f"{path}: missing (required)")
        elif e["type"] == "union_tag_invalid":
            key = "kind" if path == "scenario" else f"{path}.type"
            lines.append(f"{key} = {e['ctx']['tag']!r}; allowed: {e['ctx']['expected_tags']}")
        else:  # several when every branch of a union refused the value
            allowed = " or ".join(_allowed(x["msg"]) for x in errs)
            lines.append(f"{path} = {e.get('input')!r}; allowed: {allowed}")
    return "; ".join(lines)


def _allowed(msg: str) -> str:
    """pydantic's "Input should be greater than 0" as "greater than 0"."""
    for prefix in ("Input should be ", "Value error, "):
        if msg.startswith(prefix):
            return msg[len(prefix):]
    return msg


_BRANCHES = {"float", "int", "bool", "str", "none"}


def _union_tags() -> set[str]:
    from controllers import LAWS, SUBTASKS

    return set(LAWS) | set(SUBTASKS) | {"thesis", "sines", "min_jerk", "csv", "coupling", "recorded", "box", "half_space"}


def with_overrides(sc: Scenario, sets: Mapping[str, Any] | Iterable[str], files: str | Path | None = None) -> Scenario:
    """A copy of ``sc`` with overrides applied: ``{"gains.Kr": 5}``, or ``["gains.Kr=5"]`` whose
    values are TOML literals (a bare word is a string). Validated and built once; nothing
    changes on error. ``files``: as for :func:`parse`, checked on the result before it is built
    (so before anything opens a file it names)."""
    out = _merged(sc, sets)
    if files is not None:
        out = _confine(out, files)
    _check_gains_early(out)
    from .setups import build

    build(out)  # validate everything that depends on the robots now
    return out


def _check_gains_early(sc: Scenario) -> None:
    """The gains of an arm scenario on a built-in robot checked against its law's schema with
    the robot's sizes from a table (:mod:`scenarios.robot_sizes`), before the robot and its
    kernels load: the same :class:`controllers.GainError` the build would raise, at once.
    Anything else (another robot, a teleoperation scenario) waits for the build."""
    schema = _early_schema(sc) if sc.gains else None
    if schema is not None:
        schema.validate(sc.gains)


def _early_schema(sc: Scenario) -> Any:
    """The gain schema of an arm scenario's law on a robot of :mod:`scenarios.robot_sizes`
    (None otherwise), without building either."""
    if not isinstance(sc, ArmScenario):
        return None
    from controllers import LAWS, GainSchema

    from .robot_sizes import sizes

    robot = sizes(sc.robot, sc.robot_options)
    cls = LAWS.get(sc.law.type)
    return None if robot is None or cls is None else GainSchema(cls.name, cls.gain_specs, robot)  # type: ignore[arg-type]


def resolve_overrides(sc: Scenario, sets: Mapping[str, Any], files: str | Path) -> dict[str, Any]:
    """``sets`` with every override that names a file (or holds a part that does, e.g. a whole
    ``trajectory``) replaced by its checked, absolute form (:func:`parse`'s ``files``): what a
    process that builds ``with_overrides(sc, sets)`` later, anywhere, needs. Not built here."""
    done = _confine(_merged(sc, sets), files)
    locs = [loc for loc, _, _ in named_files(done)]
    dump = done.model_dump(mode="json")
    out = dict(sets)
    for key in sets:
        if any(loc == key or loc.startswith(key + ".") for loc in locs):
            node: Any = dump
            for k in key.split("."):
                node = node[int(k)] if isinstance(node, list) else node[k]
            out[key] = node
    return out


def _merged(sc: Scenario, sets: Mapping[str, Any] | Iterable[str]) -> Scenario:
    """``sc`` with ``sets`` applied and validated as a model (not built)."""
    items = list(sets.items()) if isinstance(sets, Mapping) else [_parse_set(s) for s in sets]
    data = sc.model_dump(mode="json", exclude_defaults=False)
    top = type(sc).model_fields
    for path, value in items:
        keys = path.strip().split(".")
        if keys[0] not in top:
            raise ScenarioError(f"--set {path}: unknown key {keys[0]!r}; valid keys: {', '.join(top)}"
                                f"\nvalid gains (gains.NAME):\n{_gain_listing(sc)}")
        node: Any = data
        for k in keys[:-1]:
            if isinstance(node, list):  # walls.0.stiffness: an index into an array of tables
                if not k.isdigit() or int(k) >= len(node):
                    raise ScenarioError(f"--set {path}: {k!r} is not an index of the {len(node)} entries")
                node = node[int(k)]
            else:
                if node.get(k) is None:
                    node[k] = {}
                node = node[k]
            if not isinstance(node, dict | list):
                raise ScenarioError(f"--set {path}: {k!r} is not a table")
        if isinstance(node, list):
            raise ScenarioError(f"--set {path}: give a key inside one entry, e.g. {path}.0.KEY")
        node[keys[-1]] = copy.deepcopy(value)
    return parse(data, where=f"{sc.id} with {', '.join(p for p, _ in items)}")


def _parse_set(item: str) -> tuple[str, Any]:
    if "=" not in item:
        raise ScenarioError(f"--set {item!r}: expected path=value, e.g. gains.Kr=5")
    path, raw = item.split("=", 1)
    try:
        return path, tomllib.loads(f"v = {raw.strip()}")["v"]
    except tomllib.TOMLDecodeError:
        return path, raw.strip()  # a bare string, e.g. law.null_space=3.17


def _gain_listing(sc: Scenario) -> str:
    schema = _early_schema(sc)
    if schema is not None:
        return schema.listing()
    from .setups import build

    try:
        return build(sc).law.schema.listing()
    except Exception:  # the scenario itself does not build: nothing to list
        return "  (unavailable: the scenario does not build)"


__all__ = [
    "SCENARIO", "ArmScenario", "ArmSetup", "FileRefused", "Scenario", "ScenarioError", "ScenarioFileRefused",
    "TargetPath", "TeleopScenario", "TeleopSetup", "available", "build", "confine", "describe_errors", "load",
    "named_files", "parse", "resolve_overrides", "with_overrides",
]
