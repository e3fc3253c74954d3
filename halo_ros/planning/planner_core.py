"""The transformation planner as a clocked core: inputs and time in, joint targets and health out.

:class:`PlannerCore` wraps one :class:`~halo_ros.planning.planner.TransformationPlanner` with
the state the ``transformation_planner`` node drives: the measured form and its age, the target
checks, a target accepted before the first measurement, the stale hold and the published-stream
guard. It never reads a clock: every method takes ``now`` (s, any monotonic time base: the node
clock, simulated time or a test's float).

States (``PlannerStep.state``):

- ``waiting``: no form yet (no joint_states, or the only ones are stale); nothing is published.
  A target accepted now is kept and started with the first fresh joint_states.
- ``idle``: holding the commanded form, no target.
- ``moving`` / ``blocked``: stepping towards the target / a step was refused, holding.
- ``reached``: within ``reach_tolerance``; ``stalled``: ``stall_steps`` steps without
  ``stall_progress`` of improvement (not reached), holding.
- ``fault``: a servo does not follow: some joint's measured angle was off its commanded angle
  for ``servo_fault_time`` s by more than ``servo_fault_error`` while that angle moves (the
  commanded form moves at most ``speed_fraction`` x ``servo_speed``, so a healthy servo stays
  within its lag of it) or ``servo_hold_error`` while it stands still (the last published step
  left it where it was: a healthy servo settles onto it): the
  transformation stops, the planner holds the measured form (projected to a closed ring) from
  then on and refuses every target (latched until the planner restarts); the step reports it
  once (``PlannerStep.fault``, "servo_fault: ...").
- ``stale``: the newest joint_states is older than ``joint_state_timeout`` (``now - t >
  timeout``; exactly at the timeout it is still fresh): the plan is frozen and the same form is
  republished every step. A clock that goes back past the newest joint_states (a restarted
  simulated clock) counts as stale too, until fresh joint_states arrive.

A refused target (bad joint vector, outside the range shrunk by q_s, not closed, colliding or
near-singular) cancels any plan in progress: the planner holds its commanded form. The commanded
form starts at the first measured form and then integrates from its own output (Eq. 21), so
consecutive outputs never differ by more than servo_speed / rate_hz; a jump larger than that is
refused (never seen: the planner checks every step) and the last output is held.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from halo_ros.core.clock import sample_age
from halo_ros.core.flight_core import FlightParams
from halo_ros.core.interface_spec import SERVO_FAULT
from halo_ros.core.model import RobotModel
from halo_ros.core.params import specs
from halo_ros.core.status import ERROR, OK, WARN, Status
from halo_ros.planning.planner import (
    ClosureError,
    PlannerParams,
    StepResult,
    TransformationPlanner,
    form_metrics,
    project_to_closed,
)

#: np.max / np.all (with axis=None): the same ufunc reductions without their Python wrappers
#: (~2 us each on a few joints)
_amax = np.maximum.reduce
_all = np.logical_and.reduce

#: rad: joint_states beyond the joint range by more than this are refused: the flight
#: controller's default ``joint_tolerance`` (a form started from one published inf targets)
MEASURED_RANGE_MARGIN = specs(FlightParams)["joint_tolerance"].default
#: Diagnostic message of each state.
STATE_MESSAGES = {
    "waiting": "waiting for joint_states", "idle": "holding (no target)",
    "moving": "moving to the target", "reached": "target reached",
    "stalled": "stopped short of the target (not reached)",
    "blocked": "step rejected, holding", "stale": "joint_states stale, holding",
    "fault": "servo fault: holding the measured form",
}
#: States reported as WARN.
WARN_STATES = ("waiting", "stalled", "blocked", "stale")


@dataclass(frozen=True)
class Event:
    """A one-time log line: level (halo_ros.core.status OK / WARN / ERROR) and text."""

    level: int
    text: str


@dataclass
class PlannerStep:
    """What one :meth:`PlannerCore.step` gives the node."""

    joint_targets: np.ndarray | None  # (n,) rad to publish now; None = nothing (waiting)
    state: str  # see the module docstring
    changed: bool  # the state differs from the previous step's (publish diagnostics now)
    events: list[Event] = field(default_factory=list)  # since the last step / take_events
    result: StepResult | None = None  # the planner cycle run this step (None: held / waiting)
    fault: str = ""  # a fault found this step: "servo_fault: <detected>: <done>"


class PlannerCore:
    """Waiting / stale / pending / moving / reached / stalled around the QP planner."""

    def __init__(self, model: RobotModel, params: PlannerParams | None = None) -> None:
        self.model = model
        self.params = params or PlannerParams()
        self.planner = TransformationPlanner(model, self.params)
        self.measured: np.ndarray | None = None
        self.measured_time = -math.inf
        self.pending: np.ndarray | None = None  # accepted before the first joint_states
        self.last_published: np.ndarray | None = None
        self.last_result: StepResult | None = None
        self.state = "waiting"
        self.started = math.nan  # time the current target was adopted
        self.targets_accepted = 0
        self.targets_refused = 0
        self.jumps_refused = 0
        self.joint_states_refused = 0  # not n finite angles, or far outside the joint range
        self.target_status = Status(OK, "target", "no target yet")
        self._events: list[Event] = []
        self.fault = ""  # latched servo fault ("" = none)
        self._lag_since: float | None = None
        self._moved: np.ndarray | None = None  # (n,) bool: moved by the last published step
        self._fault_new = ""

    # ------------------------------------------------------------------ parameters
    def set_params(self, params: PlannerParams) -> None:
        """Apply changed run-time parameters (joint_state_timeout, tracking_warn).

        The QP is built once: a change of any other field is refused with ValueError.
        """
        fixed = [n for n in params.__dataclass_fields__
                 if n not in ("joint_state_timeout", "tracking_warn", "servo_fault_error",
                              "servo_fault_time", "servo_hold_error")
                 and getattr(params, n) != getattr(self.params, n)]
        if fixed:
            raise ValueError(f"fixed at start: {', '.join(fixed)}")
        self.params = params

    # ---------------------------------------------------------------------- inputs
    def joint_states(self, now: float, q: np.ndarray) -> None:
        """A measured form (n finite angles, rad, joint order) received at ``now`` s; refused
        (counted, an event) otherwise, or with an angle beyond the joint range by more than
        :data:`MEASURED_RANGE_MARGIN`."""
        q = np.asarray(q, dtype=float)
        if q.shape != (self.model.n,) or not all(map(math.isfinite, q.tolist())):
            self.joint_states_refused += 1
            self._event(WARN, f"ignoring joint_states: need {self.model.n} finite angles")
            return
        r = self.model.params
        lo, hi = r.joint_min - MEASURED_RANGE_MARGIN, r.joint_max + MEASURED_RANGE_MARGIN
        bad = [i + 1 for i, x in enumerate(q.tolist()) if not lo <= x <= hi]
        if bad:
            self.joint_states_refused += 1
            self._event(WARN, f"ignoring joint_states: joint(s) {bad} outside the joint range "
                              f"[{r.joint_min:.3f}, {r.joint_max:.3f}] by more than "
                              f"{MEASURED_RANGE_MARGIN} rad")
            return
        self.measured = q.copy()
        self.measured_time = float(now)

    def target(self, now: float, q: Sequence[float] | np.ndarray | None,
               reason: str = "") -> list[str]:
        """Offer a target form at ``now``; returns the refusal reasons (empty = accepted).

        ``q`` None with ``reason`` = the message could not be read (the node's parse error).
        A refusal cancels any plan in progress (the commanded form is held).
        """
        reasons = [reason or "no joint angles"] if q is None else self.planner.check_target(q)
        if self.fault and q is not None:
            reasons = [f"servo fault latched ({self.fault}): the form is held"]
        if reasons:
            return self._refuse(reasons)
        q = np.asarray(q, dtype=float)
        if self.planner.q is None:  # no form yet: start with the first fresh joint_states
            self.pending = q.copy()
            self._accept("accepted, waiting for joint_states")
            return []
        return self._start(now, q)

    def take_events(self) -> list[Event]:
        """The events since the last call (or step), oldest first; clears them."""
        out, self._events = self._events, []
        return out

    # ----------------------------------------------------------------------- cycle
    def stale(self, now: float) -> bool:
        """True when the newest joint_states is older than joint_state_timeout (or absent), or
        stamped after ``now`` (the clock went back, e.g. a simulated clock restarted)."""
        return sample_age(now, self.measured_time) > self.params.joint_state_timeout

    def _closed(self, q: np.ndarray) -> np.ndarray:
        """The nearest closed ring to the measured form (a few mrad of sensor offset open the
        measured ring by a mm or more; the bridge refuses open forms), inside the joint range."""
        try:
            closed = project_to_closed(self.planner.model, q)
        except ClosureError:
            return np.asarray(q, dtype=float)
        lo, hi = self.planner.model.params.joint_min, self.planner.model.params.joint_max
        return closed if np.all((closed >= lo) & (closed <= hi)) else np.asarray(q, dtype=float)

    def step(self, now: float) -> PlannerStep:
        """One cycle at ``now`` (called every 1 / rate_hz s)."""
        previous = self.state
        result = None
        if self.planner.q is None:
            if self.measured is None or self.stale(now):
                return self._finish(now, "waiting", previous, None, None)
            self.planner.reset(self._closed(self.measured))
            if self.pending is not None:
                q, self.pending = self.pending, None
                self._start(now, q)
        if self.fault:
            return self._finish(now, "fault", previous, self._held(), None)
        if self.stale(now):
            state = "stale"
        else:
            if self._servo_fault(now):
                return self._finish(now, "fault", previous, self._held(), None)
            result = self.last_result = self.planner.step()
            state = result.state
        return self._finish(now, state, previous, self._guard(self.planner.q), result)

    def _held(self) -> np.ndarray:
        assert self.last_published is not None
        return self.last_published.copy()

    def _servo_fault(self, now: float) -> bool:
        """The servo tracking check (module doc); True when it latches the fault now."""
        last, meas = self.last_published, self.measured
        if last is None or meas is None:
            return False
        p = self.params
        # per joint on Python floats (cheaper than numpy for a few joints): |meas - last|, its
        # bound (moving or holding), the first joint with the largest error over its bound
        err = [abs(m - x) for m, x in zip(meas.tolist(), last.tolist(), strict=True)]
        moving = [True] * len(err) if self._moved is None else self._moved.tolist()
        fe, he = p.servo_fault_error, p.servo_hold_error
        bound = [fe if mv else he for mv in moving]
        over = [e if e > b else -1.0 for e, b in zip(err, bound, strict=True)]
        j = max(range(len(over)), key=over.__getitem__)  # np.argmax: the first largest
        if not over[j] > 0.0:
            self._lag_since = None
            return False
        if self._lag_since is None:
            self._lag_since = now
        if now - self._lag_since < self.params.servo_fault_time:
            return False
        held = self._closed(meas)
        self.planner.reset(held)
        self.last_published = np.array(held, dtype=float)
        self.pending = None
        name = "servo_fault_error" if moving[j] else "servo_hold_error (standing still)"
        self.fault = (f"joint {j + 1} lags its commanded angle by {err[j]:.3f} rad > "
                      f"{name} {bound[j]:g} for {now - self._lag_since:.2f} s")
        self._fault_new = (f"{SERVO_FAULT}: {self.fault} (stuck or lagging servo): "
                           f"transformation stopped, holding the measured form")
        self._event(ERROR, self._fault_new)
        return True

    # --------------------------------------------------------------------- reports
    def diagnostics(self, now: float) -> list[Status]:
        """``plan`` (state and form figures) and ``target`` (last accepted / refused)."""
        p = self.planner
        values: dict[str, Any] = {"state": self.state, "reached": p.state == "reached"}
        if p.q is not None:
            m = form_metrics(self.model, p.q, p.pairs)
            values.update({
                "joint_error_rad": p.joint_error if p.target is not None else 0.0,
                "closure_position_m": m.closure_position,
                "closure_heading_rad": m.closure_heading,
                "min_circle_distance_m": m.min_distance,
                "closest_pair": f"{m.min_pair[0]}-{m.min_pair[1]}",
                "manipulability": m.manipulability,
                "steps": p.steps,
            })
        if self.last_result is not None:
            values["qp_ms"] = self.last_result.qp_time * 1e3
        if self.measured is not None and p.q is not None:
            values["tracking_error_rad"] = float(_amax(np.abs(self.measured - p.q), axis=None))
        values["joint_states_age_s"] = now - self.measured_time
        values["jumps_refused"] = self.jumps_refused
        values["joint_states_refused"] = self.joint_states_refused
        level = ERROR if self.state == "fault" else WARN if self.state in WARN_STATES else OK
        message = STATE_MESSAGES[self.state]
        values["servo_fault"] = self.fault or "none"
        if self.state == "waiting" and self.pending is not None:
            message = "target accepted, waiting for joint_states"
        if values.get("tracking_error_rad", 0.0) > self.params.tracking_warn:
            level, message = WARN, message + "; servos not following the targets"
        t = self.target_status
        t_values = dict(t.values, accepted=self.targets_accepted, refused=self.targets_refused)
        return [Status(level, "plan", message, values), Status(t.level, t.name, t.message,
                                                               t_values)]

    # --------------------------------------------------------------------- helpers
    def _event(self, level: int, text: str) -> None:
        self._events.append(Event(level, text))

    def _start(self, now: float, q: np.ndarray) -> list[str]:
        reasons = self.planner.set_target(q)
        if reasons:
            return self._refuse(reasons)
        self.started = float(now)
        bound = self.planner.step_bound(self.planner.q, self.planner.target)
        self._accept(f"accepted: joint error {self.planner.joint_error:.4f} rad, "
                     f"<= {bound} steps expected")
        return []

    def _accept(self, message: str) -> None:
        self.targets_accepted += 1
        self._event(OK, f"target {message}")
        self.target_status = Status(OK, "target", message)

    def _refuse(self, reasons: list[str]) -> list[str]:
        text = "; ".join(reasons)
        self.targets_refused += 1
        self.pending = None
        if self.planner.q is not None:  # cancel any plan in progress: hold the form
            self.planner.reset(self.planner.q)
            if self.state in ("moving", "blocked"):
                self.state = "idle"
        self._event(ERROR, f"target refused: {text}")
        self.target_status = Status(ERROR, "target", f"target refused: {text}",
                                    {"reasons": len(reasons)})
        return list(reasons)

    def _guard(self, q: np.ndarray) -> np.ndarray:
        """``q`` unless it jumps more than the servo allows from the last output (then hold)."""
        last = self.last_published
        if last is not None:
            jump = float(_amax(np.abs(q - last), axis=None))
            if jump > self.planner.step_max * (1.0 + 1e-9):
                self.jumps_refused += 1
                self._event(ERROR, f"refusing to publish a {jump:.4f} rad jump; holding")
                self.planner.reset(last)
                q = last
        q = np.array(q, dtype=float)
        self._moved = None if last is None else q != last
        self.last_published = q
        return self.last_published.copy()

    def _finish(self, now: float, state: str, previous: str, q: np.ndarray | None,
                result: StepResult | None) -> PlannerStep:
        self.state = state
        changed = state != previous
        if changed:
            self._state_event(now, state, previous, result)
        fault, self._fault_new = self._fault_new, ""
        return PlannerStep(q, state, changed, self.take_events(), result, fault)

    def _state_event(self, now: float, state: str, previous: str,
                     result: StepResult | None) -> None:
        p = self.planner
        err = p.joint_error
        if state == "reached":
            self._event(OK, f"reached the target: joint error {err:.2e} rad after {p.steps} "
                            f"steps ({now - self.started:.2f} s)")
        elif state == "stalled":
            self._event(WARN, f"stopped short of the target: joint error {err:.4f} rad after "
                              f"{p.steps} steps; holding (not reached)")
        elif state == "blocked":
            notes = result.notes if result is not None else []
            self._event(WARN, f"step rejected, holding: {'; '.join(notes)}")
        elif state == "stale":
            self._event(WARN, f"joint_states stale (> {self.params.joint_state_timeout:g} s): "
                              f"holding the form")
        elif previous == "stale":
            self._event(OK, "joint_states back: resuming")
