"""The server's experiments: the service the REST API (:mod:`server.api`) and the dashboard
(:mod:`server.dashboard`) call, with the same public methods. It validates, stores and forwards
typed commands; it never computes control.

- :mod:`.service`: :class:`Lab`, the life cycle of experiments (create, start, pause, stop,
  the e-stop, delete), their descriptions and data, the monitor thread;
- :mod:`.commands`: the live commands (gains, walls, operator, a fault's reset) and the
  operator lease;
- :mod:`.live`: a running experiment's parts in this process;
- :mod:`.requests`: what a client sends; :mod:`.errors`: the typed errors, each with its
  HTTP status (:class:`BadRequest` 422, :class:`NotFound` 404, :class:`Conflict` 409,
  :class:`Busy` 429, :class:`Unavailable` 503).

- :mod:`.batches`: :class:`~.batches.BatchManager`, the batches (``Lab.batches``), run by the
  engines of :mod:`server.batches`.
"""

from ..store import FINAL
from .errors import BadRequest, Busy, Conflict, LabError, NotFound, Unavailable
from .live import LEASE_S, MAX_INFLIGHT, Live
from .requests import ANONYMOUS, EXPERIMENT_ID, ExperimentRequest, OperatorRequest
from .service import Lab

__all__ = [
    "ANONYMOUS",
    "EXPERIMENT_ID",
    "FINAL",
    "LEASE_S",
    "MAX_INFLIGHT",
    "BadRequest",
    "Busy",
    "Conflict",
    "ExperimentRequest",
    "Lab",
    "LabError",
    "Live",
    "NotFound",
    "OperatorRequest",
    "Unavailable",
]
