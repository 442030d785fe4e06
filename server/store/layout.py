"""The named columns of a telemetry record and of a recording: :class:`Layout`. It lives with
the store (the recordings are written and read by it); the realtime ring
(:mod:`server.realtime.telemetry`) names its columns with it too."""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from typing import Any

import numpy as np


class Layout:
    """Named columns of fixed widths: ``(name, width)`` pairs, in order.

    ``names()`` gives one label per column (``q.0``, ``q.1``, ... for a block of width > 1);
    ``slice(name)``, ``index(name)`` (a width-1 column) and ``offsets(*names)`` address them.
    """

    def __init__(self, columns: Iterable[tuple[str, int] | Sequence[Any]]):
        self.columns: tuple[tuple[str, int], ...] = tuple((str(n), int(w)) for n, w in columns)
        self._slices: dict[str, slice] = {}
        i = 0
        for name, w in self.columns:
            if name in self._slices:
                raise ValueError(f"telemetry column {name!r} appears twice")
            self._slices[name], i = slice(i, i + w), i + w
        self.width = i

    def __eq__(self, other: object) -> bool:
        return isinstance(other, Layout) and other.columns == self.columns

    def __hash__(self) -> int:
        return hash(self.columns)

    def __contains__(self, name: str) -> bool:
        return name in self._slices

    def __repr__(self) -> str:
        return f"Layout({list(self.columns)})"

    def names(self) -> list[str]:
        out = []
        for name, w in self.columns:
            out += [name] if w == 1 else [f"{name}.{j}" for j in range(w)]
        return out

    def size(self, name: str) -> int:
        sl = self.slice(name)
        return sl.stop - sl.start

    def slice(self, name: str) -> slice:
        try:
            return self._slices[name]
        except KeyError:
            raise KeyError(f"no telemetry column {name!r}; columns: {', '.join(self._slices)}") from None

    def index(self, name: str) -> int:
        sl = self.slice(name)
        if sl.stop - sl.start != 1:
            raise ValueError(f"telemetry column {name!r} has width {sl.stop - sl.start}: use slice()")
        return sl.start

    def offsets(self, *names: str) -> np.ndarray:
        """The first column of each name, as int64 (for the compiled kernels)."""
        return np.array([self.slice(n).start for n in names], dtype=np.int64)

    def block(self, rows: np.ndarray, name: str) -> np.ndarray:
        """The columns of ``name`` in recorded ``rows`` (k, width): shape (k, its width)."""
        return rows[..., self.slice(name)]


__all__ = ["Layout"]
