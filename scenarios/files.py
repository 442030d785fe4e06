"""Which files a scenario names, and the gate that confines them to one directory.

A scenario can make whoever builds it open files: a URDF robot (``robot = "urdf:PATH"``, a
teleoperation scenario's ``master`` and ``slave``), a CSV trajectory, a recorded operator. The
fields that do are marked in :mod:`scenarios.models` with :class:`FileRef` (in their type's
metadata), and :func:`named_files` finds them by walking the model, so a field added later
with the mark is covered without a change here.

:func:`confine` is the server's gate for a scenario that comes from outside (a REST body, a
stored scenario, an override, a batch's base or run): before anything opens a file, every named
file must be a relative path that, with symlinks followed, stays inside the directory; it
returns the scenario with those paths made absolute (so a process building it later, whatever
its working directory, opens exactly the file that was checked). The command line is local and
names any file it likes (no gate).
"""

from __future__ import annotations

import dataclasses
import os
from pathlib import Path
from typing import Any

import pydantic


@dataclasses.dataclass(frozen=True)
class FileRef:
    """Type metadata: the field's value names a file (after ``prefix``: a robot ``urdf:PATH``;
    other values of such a field, e.g. a built-in robot's name, name none)."""

    prefix: str = ""


class FileRefused(ValueError):
    """A named file the gate does not allow: the field, the value and what is allowed."""

    def __init__(self, field: str, value: str, why: str, root: Path):
        self.field, self.value, self.why = field, value, why
        super().__init__(f"{field} = {value!r}: {why}; a scenario sent to the server may name only the built-in "
                         f"robots and files inside the data directory ({root}), by a path relative to it")


def _refs(info: Any) -> FileRef | None:
    for m in getattr(info, "metadata", ()):
        if isinstance(m, FileRef):
            return m
    return None


def named_files(model: pydantic.BaseModel, where: str = "") -> list[tuple[str, str, str]]:
    """Every file ``model`` names: (field path, the field's value, the file path in it), found
    from the :class:`FileRef` marks of its fields, nested models, tuples and dicts included."""
    out: list[tuple[str, str, str]] = []
    for name, info in type(model).model_fields.items():
        value = getattr(model, name)
        loc = f"{where}{name}"
        ref = _refs(info)
        if ref is not None and isinstance(value, str) and value.startswith(ref.prefix):
            out.append((loc, value, value[len(ref.prefix):]))
        out += _walk(value, loc)
    return out


def _walk(value: Any, loc: str) -> list[tuple[str, str, str]]:
    if isinstance(value, pydantic.BaseModel):
        return named_files(value, loc + ".")
    if isinstance(value, tuple | list):
        return [x for i, v in enumerate(value) for x in _walk(v, f"{loc}.{i}")]
    if isinstance(value, dict):
        return [x for k, v in value.items() for x in _walk(v, f"{loc}.{k}")]
    return []


def check_path(field: str, value: str, path: str, root: str | os.PathLike[str]) -> Path:
    """The real path of ``path`` (symlinks followed) if it is a relative path inside ``root``
    that leaves it at no step; raises :class:`FileRefused` naming the field otherwise. Never
    opens the file."""
    base = Path(root).resolve()
    if not path:
        raise FileRefused(field, value, "an empty path", base)
    if path.startswith("~"):
        raise FileRefused(field, value, "a home-directory path ('~')", base)
    p = Path(path)
    if p.is_absolute():
        raise FileRefused(field, value, "an absolute path", base)
    if ".." in p.parts:
        raise FileRefused(field, value, "a path with '..'", base)
    real = Path(os.path.realpath(base / p))
    if not real.is_relative_to(base):
        raise FileRefused(field, value, "it leads out of the data directory (through a symlink)", base)
    return real


def confine(sc: Any, root: str | os.PathLike[str]) -> Any:
    """``sc`` with every file it names checked by :func:`check_path` against ``root`` and made
    that absolute real path (the first refused one raises :class:`FileRefused`)."""
    found = named_files(sc)
    if not found:
        return sc
    data = sc.model_dump(mode="json")
    for loc, value, path in found:
        real = check_path(loc, value, path, root)
        _set(data, loc, value[: len(value) - len(path)] + str(real))
    return type(sc).model_validate(data)


def _set(data: Any, loc: str, value: str) -> None:
    keys = loc.split(".")
    node = data
    for k in keys[:-1]:
        node = node[int(k)] if isinstance(node, list) else node[k]
    if isinstance(node, list):
        node[int(keys[-1])] = value
    else:
        node[keys[-1]] = value
