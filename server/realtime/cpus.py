"""The CPUs a realtime worker may pin itself to.

The server moves itself off a running worker's CPU (``server.realtime.handle.WorkerHandle._leave_cpu``),
and a process inherits its parent's CPU set: a second worker started from that server would
see only the server's CPU, and pin itself there, beside the server, leaving its own CPU idle.
So the first process that imports this module notes its CPUs in the environment
(``TELETUNE_CPUS``, inherited by every process it starts), and :func:`server.realtime.rt.realtime_setup`
picks a worker's CPU among those.
"""

from __future__ import annotations

import os

CPUS_ENV = "TELETUNE_CPUS"


def remember_cpus() -> None:
    """Note this process's CPUs in the environment its children inherit, unless an ancestor did."""
    if hasattr(os, "sched_getaffinity") and CPUS_ENV not in os.environ:
        os.environ[CPUS_ENV] = ",".join(str(c) for c in sorted(os.sched_getaffinity(0)))


def usable_cpus() -> list[int]:
    """The CPUs :func:`remember_cpus` noted (this process's own where none were)."""
    noted = os.environ.get(CPUS_ENV, "")
    try:
        cpus = sorted({int(c) for c in noted.split(",") if c.strip()})
    except ValueError:
        cpus = []
    return cpus or sorted(os.sched_getaffinity(0))


remember_cpus()
