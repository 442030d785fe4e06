"""A running experiment's parts in this process, and how its values become JSON."""

from __future__ import annotations

import dataclasses
import threading
from typing import TYPE_CHECKING, Any

import numpy as np

if TYPE_CHECKING:
    from ..offline import OfflineRun
    from ..realtime.session import Session

#: how long the operator lease outlives its holder's last command [s]
LEASE_S = 10.0
#: commands of one experiment that may wait for the worker at once; more get 429 at once
MAX_INFLIGHT = 8


@dataclasses.dataclass
class Live:
    """A running experiment's parts in this process."""

    kind: str
    schema: Any
    gains: dict[str, Any]
    walls: dict[str, dict[str, Any]]
    session: Session | None = None
    offline: OfflineRun | None = None
    paused: bool = False
    stop_asked: bool = False
    #: the stored reason when a stop asked for ends it
    stop_reason: str = "stopped by request"
    lock: threading.Lock = dataclasses.field(default_factory=threading.Lock)
    #: the operator lease: (client id, its expiry on time.monotonic())
    lease: tuple[str, float] | None = None
    inflight: int = 0
    #: the experiment's row as last written by this lab (the only writer of its rows), so a
    #: status GET of a running experiment needs no query
    row: dict[str, Any] | None = None
    progress_written: float = 0.0


def jsonable(v: Any) -> Any:
    """``v`` with NumPy arrays and scalars made JSON's lists and numbers."""
    if isinstance(v, np.ndarray):
        return v.tolist()
    if isinstance(v, dict):
        return {k: jsonable(x) for k, x in v.items()}
    if isinstance(v, list | tuple):
        return [jsonable(x) for x in v]
    if isinstance(v, np.floating | np.integer):
        return v.item()
    return v


def wall_dict(wall: Any) -> dict[str, Any]:
    """A wall of the environment as the API gives it (type, geometry [m], stiffness, damping)."""
    d: dict[str, Any] = {"type": "half_space" if hasattr(wall, "normal") else "box", "stiffness": float(wall.stiffness),
         "damping": float(wall.damping), "enabled": bool(wall.enabled)}
    for k in ("center", "half", "point", "normal"):
        if hasattr(wall, k):
            d[k] = [float(x) for x in np.asarray(getattr(wall, k), float)]
    return d


__all__ = ["LEASE_S", "MAX_INFLIGHT", "Live", "jsonable", "wall_dict"]
