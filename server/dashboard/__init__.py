"""The viser dashboard, in parts: :mod:`.service` (the :class:`Dashboard`: the viser server, the
clients, the frame loop, the feeds), :mod:`.client` (one browser's panel and scene),
:mod:`.parts` (what needs no viser: the telemetry window, the command throttle, replay, the
plots, the live stability checks) and :mod:`.views` (the display geometry). It reads the
Lab's public methods and the telemetry; it computes no control."""

from . import service as _service
from .service import *  # noqa: F403

__all__ = _service.__all__
