"""Model update per call: FK + CoG + inertia + Q + pseudo-inverse + w."""

from __future__ import annotations

import numpy as np

from halo_ros.benchmarks.common import Row, row_us, time_calls
from halo_ros.core.config import load_config
from halo_ros.core.model import RobotModel


def run(quick: bool) -> list[Row]:
    """Time :meth:`RobotModel.update` on random forms near the octagon."""
    model = RobotModel(load_config().robot)
    rng = np.random.default_rng(0)
    forms = model.regular_polygon() + rng.uniform(-0.3, 0.3, (64, model.n))
    i = [0]

    def step() -> None:
        model.update(forms[i[0] % 64])
        i[0] += 1

    n = 2000 if quick else 20000
    rows = [row_us("model update (FK+CoG+I+Q+Q#+w)", time_calls(step, n))]
    rows.append(row_us("manipulability gradient dw/dq",
                       time_calls(lambda: model.manipulability_gradient(forms[0]), n // 4)))
    return rows
