"""Health reports of a core, independent of ROS (the nodes turn them into diagnostic_msgs).

Levels are those of diagnostic_msgs/DiagnosticStatus: OK 0, WARN 1, ERROR 2, STALE 3.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

OK, WARN, ERROR, STALE = 0, 1, 2, 3


@dataclass
class Status:
    """One named health report: level, one-line message, key/values (numbers in SI units)."""

    level: int
    name: str
    message: str
    values: dict[str, Any] = field(default_factory=dict)
