"""Shared-memory telemetry: a lock-free single-writer ring buffer of fixed-width records.

The realtime worker writes one record (float64 columns, named at creation) per executed tick;
any number of readers in other processes read it without ever blocking the writer:

* the writer fills slot ``count % capacity`` and then publishes ``count + 1``;
* a reader copies the slots between its position and ``count``, then re-reads ``count``: any
  slot the writer may have overwritten during the copy is dropped and counted as lost, so a
  reader never returns a torn record;
* a reader that falls more than ``capacity`` records behind skips the oldest ones and is told
  how many (``lost``).

Layout of the shared block: a header of 9 int64 [magic, version, width, capacity, count,
closed, sent, heartbeat, stop] followed by capacity x width float64. ``sent`` counts the commands the
parent has queued for the worker (:meth:`Ring.note_sent`): the worker's compiled loop
compares it with the commands it has taken to know, without a system call, when to return
to Python for them. ``heartbeat`` is the parent's last heartbeat, CLOCK_MONOTONIC in ns
(:meth:`Ring.beat`): the loop reads it every tick, so heartbeats never go through the
command queue. ``stop`` is the parent's stop request, CLOCK_MONOTONIC in ns when it was made
(:meth:`Ring.request_stop`, 0: none): the loop reads it at every wake, before the tick, so a
stop and the emergency stop reach the arm within a tick whatever the command queue holds or
how long the ticks take. The column names travel separately (the worker's start message, a
:class:`Layout`), so the block itself has no variable-length parts.

:class:`Layout` (:mod:`server.store.layout`) names the columns: every column is read and written by name
(``layout.slice("q")``, ``layout.index("fault")``, ``layout.offsets("q", "tau")`` for the
compiled kernels). The first columns of every experiment are :data:`HEADER_COLUMNS`.
"""

from __future__ import annotations

import dataclasses
import time
from multiprocessing import shared_memory

import numpy as np

from ..store.layout import Layout  # noqa: F401  (the ring's columns: imported from here too)

MAGIC = 0x7E1E7E1E
HEADER = 9
COUNT, CLOSED, SENT, HEARTBEAT, STOP = 4, 5, 6, 7, 8  # header slots
VERSION = 2  # the header's layout (2: with the stop slot)

#: the loop's own columns, first in every experiment's record: time [s], deadline index,
#: wake time [s], wake lateness [us], wake-to-torque time [us], missed ticks so far, missed just
#: before, fault bits, paused, position hold, the previous tick's whole time [us]
HEADER_COLUMNS: tuple[tuple[str, int], ...] = (
    ("t", 1), ("tick", 1), ("wall", 1), ("late_us", 1), ("compute_us", 1), ("missed", 1), ("miss_run", 1),
    ("fault", 1), ("paused", 1), ("hold", 1), ("busy_us", 1),
)
HEADER_NAMES = tuple(name for name, _ in HEADER_COLUMNS)
#: the columns the clock decides (left out when records of two runs are compared)
TIMING_NAMES = ("wall", "late_us", "compute_us", "missed", "miss_run", "busy_us")


class TelemetryError(RuntimeError):
    pass


class Ring:
    """The shared block; ``create`` it in the parent (owner), ``attach`` to it elsewhere."""

    def __init__(self, shm: shared_memory.SharedMemory, owner: bool):
        self.shm, self.owner = shm, owner
        self.header = np.ndarray((HEADER,), dtype=np.int64, buffer=shm.buf)
        if self.header[0] != MAGIC:
            raise TelemetryError(f"shared block {shm.name!r} is not a telemetry ring")
        if self.header[1] != VERSION:
            raise TelemetryError(f"shared block {shm.name!r} is a telemetry ring of version {self.header[1]}, "
                                 f"this code reads version {VERSION}")
        self.width, self.capacity = int(self.header[2]), int(self.header[3])
        self.data = np.ndarray((self.capacity, self.width), dtype=np.float64, buffer=shm.buf, offset=HEADER * 8)

    @classmethod
    def create(cls, width: int, capacity: int = 1 << 16) -> Ring:
        if width < 1 or capacity < 2:
            raise ValueError(f"telemetry ring needs width >= 1 and capacity >= 2, got {width}, {capacity}")
        shm = shared_memory.SharedMemory(create=True, size=8 * (HEADER + width * capacity))
        h = np.ndarray((HEADER,), dtype=np.int64, buffer=shm.buf)
        h[:] = [MAGIC, VERSION, width, capacity, 0, 0, 0, 0, 0]
        return cls(shm, owner=True)

    @classmethod
    def attach(cls, name: str) -> Ring:
        # The worker is spawned by the owner and shares its resource tracker, where the
        # block is registered once (a set); the owner's unlink removes it. track=False
        # (Python >= 3.13) keeps other attaching processes from registering it at all.
        try:
            shm = shared_memory.SharedMemory(name=name, track=False)  # type: ignore[call-arg]
        except TypeError:
            shm = shared_memory.SharedMemory(name=name)
        return cls(shm, owner=False)

    @property
    def name(self) -> str:
        return self.shm.name

    @property
    def count(self) -> int:
        return int(self.header[COUNT])

    @property
    def closed(self) -> bool:
        return bool(self.header[CLOSED])

    def note_sent(self) -> None:
        """One more command queued for the worker (called by its single sender, under a lock)."""
        self.header[SENT] += 1

    @property
    def sent(self) -> int:
        return int(self.header[SENT])

    def beat(self) -> None:
        """The operator's heartbeat: now, on CLOCK_MONOTONIC [ns], for the loop to read."""
        self.header[HEARTBEAT] = time.monotonic_ns()

    def request_stop(self) -> None:
        """Ask the loop to stop (zero torque, the run ends ``stopped``) at its next wake: now, on
        CLOCK_MONOTONIC [ns]. It bypasses the command queue, so nothing queued delays it.
        The first request's time is kept."""
        if self.header[STOP] == 0:
            self.header[STOP] = time.monotonic_ns()

    @property
    def stop_requested_ns(self) -> int:
        """When the stop was requested [ns, CLOCK_MONOTONIC], 0: not requested."""
        return int(self.header[STOP])

    def last_beat(self, t0_ns: int) -> float | None:
        """The last heartbeat [s] since ``t0_ns`` (the loop's clock origin), or None."""
        hb = int(self.header[HEARTBEAT])
        return None if hb == 0 else (hb - t0_ns) * 1e-9

    def close(self) -> None:
        """Detach (and, for the owner, free) the block. Arrays obtained before stay valid
        only if they were copied (readers always copy)."""
        self.header = None  # type: ignore[assignment]
        self.data = None  # type: ignore[assignment]
        try:
            self.shm.close()
        except BufferError:
            pass
        if self.owner:
            try:
                self.shm.unlink()
            except FileNotFoundError:
                pass


class Writer:
    """The loop's side: ``write(record)`` costs one row copy and one integer store."""

    def __init__(self, ring: Ring):
        self.ring = ring
        self._data, self._header, self._cap = ring.data, ring.header, ring.capacity
        self._count = ring.count

    def write(self, record: np.ndarray) -> None:
        self._data[self._count % self._cap] = record
        self._count += 1
        self._header[COUNT] = self._count  # publish after the data

    def sync(self) -> None:
        """Take up the count after records were written by the compiled loop (server.realtime._fast_loop)."""
        self._count = int(self._header[COUNT])

    def finish(self) -> None:
        self._header[CLOSED] = 1


@dataclasses.dataclass
class Batch:
    rows: np.ndarray  # (k, width), copied
    first: int  # index (since the start) of rows[0]
    lost: int  # records skipped since the previous read (overwritten before they were read)


class Reader:
    """A reader with its own position; ``read()`` returns the new records since the last call."""

    def __init__(self, ring: Ring, start: int | None = None):
        self.ring = ring
        self.pos = ring.count if start is None else start
        self.lost_total = 0

    def read(self, max_rows: int | None = None) -> Batch:
        ring = self.ring
        cap = ring.capacity
        end = ring.count
        lost = 0
        if end - self.pos > cap - 1:
            lost += end - (cap - 1) - self.pos
            self.pos = end - (cap - 1)
        if max_rows is not None:
            end = min(end, self.pos + max_rows)
        idx = np.arange(self.pos, end) % cap
        rows = ring.data[idx].copy() if len(idx) else np.zeros((0, ring.width))
        after = ring.count
        # slots the writer reached during the copy, and the one it may be filling now
        # (record ``after``, slot after % cap), may be torn: drop them
        overwritten = after + 1 - cap - self.pos
        first = self.pos
        if overwritten > 0:
            k = min(overwritten, len(rows))
            rows = rows[k:]
            lost += k
            first += k
        self.pos = end
        self.lost_total += lost
        return Batch(rows, first, lost)

    def latest(self) -> np.ndarray | None:
        """The newest complete record, or None (does not move the position)."""
        c = self.ring.count
        if c == 0:
            return None
        row = self.ring.data[(c - 1) % self.ring.capacity].copy()
        if self.ring.count - c >= self.ring.capacity - 1:
            return None
        return row
