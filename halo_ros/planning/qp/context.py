"""The state one QP step is built from: the model, the current joints and (optionally) base pose.

Two variable layouts share every task and limit:
- transformation planner: dx = dq (n joints);
- form optimizer (Eq. 24): dx = [dq_x, dq_y, dq_psi, dq_1..dq_n] (base pose in the object frame).
Tasks and limits write joint-only Jacobians through :meth:`FormContext.lift`.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from halo_ros.core.model import Kinematics, RobotModel


@dataclass
class FormContext:
    """Model + current form; ``pose`` = [x (m), y (m), psi (rad)] if the base pose is a variable."""

    model: RobotModel
    q: np.ndarray
    pose: np.ndarray | None = None
    kin: Kinematics = field(init=False)

    def __post_init__(self) -> None:
        self.q = np.asarray(self.q, dtype=float)
        if self.pose is not None:
            self.pose = np.asarray(self.pose, dtype=float)
        self.kin = self.model.kinematics(self.q)

    @property
    def n(self) -> int:
        """Number of joints."""
        return self.model.n

    @property
    def with_pose(self) -> bool:
        """True in the 11-variable layout."""
        return self.pose is not None

    @property
    def nv(self) -> int:
        """Number of QP variables."""
        return self.n + (3 if self.with_pose else 0)

    @property
    def joints(self) -> slice:
        """Slice of the joint increments in dx."""
        return slice(3, 3 + self.n) if self.with_pose else slice(0, self.n)

    @property
    def qt(self) -> np.ndarray:
        """q_tilde = [pose, q] (11-variable layout) or q."""
        return np.concatenate([self.pose, self.q]) if self.with_pose else self.q

    def lift(self, J: np.ndarray) -> np.ndarray:
        """Pad a joint-space Jacobian (m, n) to (m, nv) with zero base-pose columns."""
        J = np.atleast_2d(J)
        if not self.with_pose:
            return J
        return np.hstack([np.zeros((J.shape[0], 3)), J])

    def step(self, dx: np.ndarray) -> FormContext:
        """The context after applying increment dx (Eq. 21 / 29)."""
        dx = np.asarray(dx, dtype=float)
        q = self.q + dx[self.joints]
        pose = None if self.pose is None else self.pose + dx[:3]
        return FormContext(self.model, q, pose)
