"""Ages of timestamped samples, the one rule every core's freshness check uses.

Time is an argument (``now`` in s, on whatever clock drives the core). A sample stamped after
``now`` means the clock went back (a restarted simulation, a replayed ``/clock``): it is not
fresh, so a failsafe or a watchdog still fires.
"""

from __future__ import annotations

import math


def sample_age(now: float, t: float | None) -> float:
    """``now - t`` in s; inf when there is no sample (``t`` None) or the clock went back."""
    if t is None:
        return math.inf
    a = now - t
    return a if a >= 0.0 else math.inf
