"""The sizes of the built-in closed-form robots, known without loading them.

Loading a robot loads its compiled kernels (a second or so). A gain's size depends on the
robot only through these counts (:class:`controllers.GainSpec`: ``n``, ``m``, ``p``, ``pk``),
so a bad gain on one of these robots is answered from this table before anything loads
(:func:`scenarios.with_overrides`). ``tests/test_scenarios.py`` checks the table against the
robots themselves.
"""

from __future__ import annotations

import dataclasses


@dataclasses.dataclass(frozen=True)
class Sizes:
    """What a gain schema asks of a robot: joints n, task size m, dynamic parameters p, and
    the kinematic parameters' names (only their count is used)."""

    name: str
    n: int
    m: int
    p: int
    kin_names: tuple[str, ...]


#: name -> (n, m, p, kinematic parameter count), default options only
_TABLE = {"omni": (3, 3, 10, 2), "omni_2d": (2, 2, 6, 2), "planar_rrr": (3, 2, 7, 3), "planar_nlink": (5, 2, 20, 5)}


def sizes(name: str, options: dict | None = None) -> Sizes | None:
    """The sizes of built-in robot ``name`` with default options; None when they are not known
    without building it (options given, a URDF, an unknown name)."""
    if options or name not in _TABLE:
        return None
    n, m, p, pk = _TABLE[name]
    return Sizes(name, n, m, p, tuple(f"k{i}" for i in range(pk)))


def known() -> list[str]:
    return list(_TABLE)
