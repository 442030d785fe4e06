"""The viser dashboard, in parts: :mod:`.service` (the :class:`Dashboard`: the viser server, the
clients, the frame loop, the feeds), :mod:`.client` (one browser's panel and scene),
:mod:`.parts` (what needs no viser: the telemetry window, the command throttle, replay, the
plots, the live stability checks) and :mod:`.views` (the display geometry). It reads the
Lab's public methods and the telemetry; it computes no control."""

from .service import (
    COMMAND_PERIOD_S,
    WINDOW_S,
    ClientView,
    Dashboard,
    Feed,
    Replay,
    Scene,
    Throttle,
    client_name,
    conditions,
    plot_specs,
)

__all__ = ["COMMAND_PERIOD_S", "WINDOW_S", "ClientView", "Dashboard", "Feed", "Replay", "Scene", "Throttle",
           "client_name", "conditions", "plot_specs"]
