"""The joints' names and the one rule set for reading named joint angles.

Every JointState the package reads (``joint_states``, ``target_form``, ``joint_targets``, the
optimised form) goes through :func:`match_joints`: the ROS layer with a message, the bridge core
with the names and positions it was handed.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np


def joint_names(n: int) -> list[str]:
    """``joint1`` .. ``joint<n>``."""
    return [f"joint{i + 1}" for i in range(n)]


def match_joints(names: Sequence[str], positions: Sequence[float],
                 wanted: Sequence[str]) -> tuple[np.ndarray | None, str]:
    """Positions (rad) in ``wanted`` order, or (None, reason).

    Named positions are matched by name (order free, extra joints ignored, each wanted joint
    exactly once, names and positions of equal length); unnamed positions must be exactly
    ``len(wanted)``, in order; every value finite. Ranges are each core's business (each knows
    its tolerance).
    """
    pos = list(positions)
    if not names:
        if len(pos) != len(wanted):
            return None, f"{len(pos)} unnamed positions, expected {len(wanted)}"
        q = np.asarray(pos, dtype=float)
    else:
        if len(names) != len(pos):
            return None, f"{len(names)} names but {len(pos)} positions"
        index: dict[str, int] = {}
        for k, name in enumerate(names):
            if name in index:
                return None, f"joint {name!r} appears twice"
            index[name] = k
        missing = [n for n in wanted if n not in index]
        if missing:
            return None, f"missing joints: {', '.join(missing)}"
        q = np.asarray([pos[index[n]] for n in wanted], dtype=float)
    if not np.all(np.isfinite(q)):
        return None, "non-finite joint angles"
    return q, ""
