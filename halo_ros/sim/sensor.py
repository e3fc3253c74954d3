"""A sampled sensor's delivery: samples leave a fixed latency after their sample time, in order.

:class:`DelayedSamples` is the delivery half of the simulator's sensor models (the mocap of
:mod:`~halo_ros.sim.world`, the IMU of :mod:`~halo_ros.sim.imu`): the model samples at
``next_capture`` (simulated s) and appends each sample (its time ``t``, s) to ``_queue``; the
sample is due ``config.latency`` s after ``t``. Pure: times are arguments.
"""

from __future__ import annotations

from collections import deque
from typing import Any


class DelayedSamples:
    """Delivery of queued samples ``config.latency`` s after their time (module doc). The
    subclass sets ``config`` (with ``latency``, s), ``next_capture`` (s) and ``_queue``."""

    config: Any
    next_capture: float
    _queue: deque

    def due(self, t: float) -> list:
        """Samples whose delivery time (sample time + latency) is at or before ``t``, oldest
        first."""
        out = []
        lat = self.config.latency
        while self._queue and self._queue[0].t + lat <= t + 1e-9:
            out.append(self._queue.popleft())
        return out

    def next_delivery(self) -> float:
        """Simulated time of the next delivery (a queued sample or the next capture), s."""
        if self._queue:
            return self._queue[0].t + self.config.latency
        return self.next_capture + self.config.latency
