"""The base of a client view's parts: the state they share is :class:`ClientView`'s."""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from .parts import Replay, Scene


class ViewBase:
    """The state that the parts of :class:`server.dashboard.client.ClientView`
    (:class:`~.controls.Controls`, :class:`~.replaying.Replaying`, :class:`~.drawing.Drawing`)
    share, set up by ``ClientView.__init__``; the types of what more than one part sets."""

    eid: str | None
    scene: Scene | None
    replay: Replay | None
    _replay_scene: Scene | None
    read_only: bool
    #: (t [s], q [rad], x) of the sample drawn last
    shown: tuple[float, list[float], list[float]] | None
    last_target: list[float] | None
    last_applied_tick: int | None
    last_applied_s: float | None
    last_received_s: float | None
    _operator_moved_at: float

    if TYPE_CHECKING:  # the rest of the view's state, for the type checker (typed in ClientView)

        def __getattr__(self, name: str) -> Any: ...


__all__ = ["ViewBase"]
