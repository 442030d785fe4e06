"""The master-slave communication channel: constant delay, jitter and packet loss, seeded.

The thesis's Chapters 7-8 assume no delay (the controller sits next to both arms) and name
delay as future work (Chapter 9). Here each site sends its state every sample; a packet sent
at t arrives at t + delay + jitter * u (u uniform in [0, 1), drawn per packet) unless it is
lost (probability ``loss``). The receiver uses the newest packet that has arrived (by send
time: a packet overtaken by a newer one is discarded) and holds it until a newer one arrives.
The same seed gives the same delays and losses.

``Channel()`` (all zero) is the ideal channel: ``receive`` returns what was sent at the same
instant.
"""

from __future__ import annotations

import collections
import dataclasses
from typing import Any

import numpy as np


class ChannelError(ValueError):
    """Bad channel settings: names the field, the value and what is allowed."""


@dataclasses.dataclass
class ChannelStats:
    sent: int = 0
    lost: int = 0
    delivered: int = 0
    discarded: int = 0  # overtaken by a newer packet
    max_age_s: float = 0.0


class Channel:
    """One direction of the channel. delay, jitter [s] >= 0; loss in [0, 1)."""

    def __init__(self, delay: float = 0.0, jitter: float = 0.0, loss: float = 0.0, seed: int = 0):
        for name, v, hi in (("delay", delay, 10.0), ("jitter", jitter, 10.0), ("loss", loss, 1.0)):
            if isinstance(v, bool) or not isinstance(v, int | float) or not np.isfinite(v) or v < 0 or v >= hi:
                raise ChannelError(f"channel {name} = {v!r}: allowed a finite number in [0, {hi:g})")
        self.delay, self.jitter, self.loss = float(delay), float(jitter), float(loss)
        self.rng = np.random.default_rng(seed)
        self.queue: collections.deque[tuple[float, float, Any]] = collections.deque()
        self.held: tuple[float, Any] | None = None  # (send time, payload)
        self.stats = ChannelStats()

    @property
    def ideal(self) -> bool:
        return self.delay == 0.0 and self.jitter == 0.0 and self.loss == 0.0

    def send(self, t: float, payload: Any) -> None:
        """Send ``payload`` at time t [s] (times must not decrease)."""
        self.stats.sent += 1
        # always draw both numbers, so the loss pattern does not depend on the jitter setting
        u_loss, u_jit = self.rng.random(), self.rng.random()
        if u_loss < self.loss:
            self.stats.lost += 1
            return
        self.queue.append((t + self.delay + self.jitter * u_jit, t, payload))

    def receive(self, t: float) -> tuple[Any, float]:
        """The newest payload arrived by time t and its age t - t_sent [s]; (None, inf) before
        the first arrival."""
        keep: collections.deque[tuple[float, float, Any]] = collections.deque()
        while self.queue:
            arrive, sent, payload = self.queue.popleft()
            if arrive <= t + 1e-12:
                if self.held is None or sent > self.held[0]:
                    self.held = (sent, payload)
                    self.stats.delivered += 1
                else:
                    self.stats.discarded += 1
            else:
                keep.append((arrive, sent, payload))
        self.queue = keep
        if self.held is None:
            return None, float("inf")
        age = t - self.held[0]
        self.stats.max_age_s = max(self.stats.max_age_s, age)
        return self.held[1], age

    def describe(self) -> dict[str, Any]:
        return {"delay_s": self.delay, "jitter_s": self.jitter, "loss": self.loss, **dataclasses.asdict(self.stats)}
