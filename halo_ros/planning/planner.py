"""Transformation planner core (paper Sec. III, Eq. 10-21): closed-ring forms from here to a target.

Pure numpy + OSQP (no rclpy). One :class:`TransformationPlanner` step per control cycle (20 Hz):

1. QP (Eq. 20) over dq: reference (Eq. 10, dq_ref = q_target - q clipped to the step box),
   SR-inverse closure (Eq. 11-12, W1), damping (W2), under the velocity dampers of the joint range
   (Eq. 13-15, dq+/- = servo speed / rate * speed_fraction), self-collision (Eq. 16-17) and
   manipulability (Eq. 19). Warm-started OSQP, values updated in place (fixed sparsity).
2. Retraction: a few min-norm Gauss-Newton steps put q + dq back on the closed-ring manifold
   (closure to 1e-9 m / rad; they move the joints by ~1e-4 rad since the QP already closes to
   first order).
3. Acceptance: the new form must be inside the joint range, every checked circle pair >= d_s,
   w >= w_s, and no joint may move more than servo speed / rate. Otherwise the step is halved
   (twice), else the planner holds its form.

The plan integrates from its own commanded form (q_{k+1} = q_k + dq, Eq. 21), so every output is
exactly the QP's closed form and consecutive outputs never differ by more than the servo allows.
Also here: :func:`validate_form` (why a form is not acceptable), :func:`form_metrics`,
:func:`project_to_closed` (nearest closed ring) and :func:`key_forms` (the config's sequence).
Angles rad, lengths m, base-link (body) frame.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from halo_ros.core.config import Config, ConfigError
from halo_ros.core.model import RobotModel
from halo_ros.core.params import build, param
from halo_ros.planning.qp.context import FormContext
from halo_ros.planning.qp.core import QPSolver
from halo_ros.planning.qp.limits import (
    JointLimit,
    ManipulabilityLimit,
    SelfCollisionLimit,
    circle_distances,
)
from halo_ros.planning.qp.tasks import ClosureTask, DampingTask, ReferenceTask

#: np.max / np.min / np.all / np.any over the whole array: the same ufunc reductions without
#: their Python wrappers (~2 us each on a few joints)
_amax = np.maximum.reduce
_amin = np.minimum.reduce
_all = np.logical_and.reduce
_any = np.logical_or.reduce

NODE = "transformation_planner"


class ClosureError(ValueError):
    """A form could not be projected onto the closed ring."""


# --------------------------------------------------------------------------- form checks
@dataclass(frozen=True)
class FormMetrics:
    """Validity figures of one form."""

    closure_position: float  # m, |end-effector position| (0 when the ring is closed)
    closure_heading: float  # rad, |sum(q) - 2 pi|
    min_distance: float  # m, smallest surface distance of the checked circle pairs
    min_pair: tuple[int, int]  # 1-based links of that pair
    manipulability: float  # w (Eq. 18)
    joint_margin: float  # rad, smallest distance to a range end (negative = outside)


def form_metrics(model: RobotModel, q: np.ndarray,
                 pairs: Sequence[tuple[int, int]] | None = None) -> FormMetrics:
    """Closure error, closest circle pair, w and joint-range margin of form ``q``."""
    q = np.asarray(q, dtype=float)
    pairs = list(model.collision_pairs() if pairs is None else pairs)
    r = model.closure_residual(q)
    d, _ = circle_distances(model, q, pairs)
    k = int(np.argmin(d)) if len(d) else 0
    margin = float(_amin(np.minimum(q - model.joint_min, model.joint_max - q), axis=None))
    return FormMetrics(
        closure_position=float(np.hypot(r[0], r[1])), closure_heading=float(abs(r[2])),
        min_distance=float(d[k]) if len(d) else math.inf,
        min_pair=(pairs[k][0] + 1, pairs[k][1] + 1) if pairs else (0, 0),
        manipulability=model.manipulability(q), joint_margin=margin)


def validate_form(model: RobotModel, q: Sequence[float] | np.ndarray, *,
                  closure_tol_m: float = 1e-3, closure_tol_rad: float = 1e-3,
                  d_s: float = 0.0, w_s: float = 0.0, joint_margin: float = 0.0,
                  pairs: Sequence[tuple[int, int]] | None = None) -> list[str]:
    """Reasons why form ``q`` is not acceptable; an empty list means it is valid.

    Checks: length n and finite; every joint inside [joint_min + joint_margin, joint_max -
    joint_margin]; ring closed within ``closure_tol_m`` / ``closure_tol_rad``; every circle pair
    of ``model.collision_pairs()`` at least ``d_s`` m apart (surface to surface); w >= ``w_s``.
    """
    return _validate(model, q, closure_tol_m, closure_tol_rad, d_s, w_s, joint_margin, pairs)[0]


def _validate(model: RobotModel, q: Sequence[float] | np.ndarray, closure_tol_m: float,
              closure_tol_rad: float, d_s: float, w_s: float, joint_margin: float,
              pairs: Sequence[tuple[int, int]] | None) -> tuple[list[str], FormMetrics | None]:
    """:func:`validate_form` that also returns the metrics it computed (None if malformed)."""
    try:
        q = np.asarray(q, dtype=float)
    except (TypeError, ValueError):
        return ["form is not a list of numbers"], None
    if q.shape != (model.n,):
        return [f"form has {q.size} joint angles, expected {model.n}"], None
    if not _all(np.isfinite(q), axis=None):
        return ["form has non-finite joint angles"], None
    reasons = []
    lo, hi = model.joint_min + joint_margin, model.joint_max - joint_margin
    for j in np.flatnonzero((q < lo) | (q > hi)):
        reasons.append(f"joint{j + 1} = {q[j]:.4f} rad is outside [{lo[j]:.4f}, {hi[j]:.4f}]")
    m = form_metrics(model, q, pairs)
    if m.closure_position > closure_tol_m or m.closure_heading > closure_tol_rad:
        reasons.append(f"ring not closed: position error {m.closure_position:.3g} m (tol "
                       f"{closure_tol_m:g}), heading error {m.closure_heading:.3g} rad (tol "
                       f"{closure_tol_rad:g})")
    if m.min_distance < d_s:
        reasons.append(f"self-collision: circles of links {m.min_pair[0]} and {m.min_pair[1]} "
                       f"are {m.min_distance:.4f} m apart (< d_s = {d_s:g} m)")
    if m.manipulability < w_s:
        reasons.append(f"near-singular form: w = {m.manipulability:.4f} (< w_s = {w_s:g})")
    return reasons, m


def project_to_closed(model: RobotModel, q: np.ndarray, tol: float = 1e-10,
                      max_iter: int = 20) -> np.ndarray:
    """Nearest closed ring to ``q`` by min-norm Gauss-Newton, q <- q - J^+ r (no limits).

    Converges quadratically from forms a few cm / 0.1 rad off. Raises :class:`ClosureError`
    when the residual (inf-norm, m and rad) is still above ``tol`` after ``max_iter`` steps.
    Check the result with :func:`validate_form` (the correction may leave the joint range).
    """
    q = np.array(q, dtype=float)
    for _ in range(max_iter + 1):
        r = model.closure_residual(q)
        if _amax(np.abs(r), axis=None) <= tol:
            return q
        q = q - np.linalg.pinv(model.closure_jacobian(q)) @ r
    raise ClosureError(f"ring closure did not converge: residual {_amax(np.abs(r), axis=None):.3g}")


def _retract(model: RobotModel, q: np.ndarray, tol: float, max_iter: int = 3) -> np.ndarray:
    """Like :func:`project_to_closed` but returns the best effort instead of raising."""
    q = np.array(q, dtype=float)
    for _ in range(max_iter):
        r = model.closure_residual(q)
        if _amax(np.abs(r), axis=None) <= tol:
            break
        q = q - np.linalg.pinv(model.closure_jacobian(q)) @ r
    return q


# ---------------------------------------------------------------------------- parameters
@dataclass(frozen=True)
class PlannerParams:
    """Parameters of the planner and its node (section ``transformation_planner`` of halo.yaml).

    The one source of their defaults, ranges and meanings; cross-field rules in
    ``__post_init__``. Only ``joint_state_timeout``, ``tracking_warn`` and the servo-fault
    bounds may change at run time (the QP is built once at start), and only ``tracking_warn``
    while the robot is armed.
    """

    rate_hz: float = param(20.0, lo=0.1, hi=1000.0, unit="Hz",
                           desc="QP steps and joint_targets per second (paper: 20 Hz)")
    joint_state_timeout: float = param(0.5, lo=0.01, hi=60.0, unit="s", runtime=True,
                                       desc="joint_states older than this = stale: hold the form")
    diagnostics_period: float = param(0.5, lo=0.01, hi=3600.0, unit="s",
                                      desc="period of the diagnostics (events publish at once)")
    tracking_warn: float = param(0.2, lo=0.0, hi=10.0, unit="rad", runtime=True,
                                 while_armed=True,
                                 desc="|measured - commanded| above this is reported (WARN)")
    servo_fault_error: float = param(0.2, lo=0.01, hi=3.0, unit="rad", runtime=True,
                                     desc="a joint lagging its commanded angle by more than "
                                          "this (the commanded form moves at most "
                                          "speed_fraction x servo_speed) for servo_fault_time "
                                          "is a stuck or lagging servo: hold the measured form")
    servo_fault_time: float = param(0.5, lo=0.0, hi=60.0, unit="s", runtime=True,
                                    desc="how long the servo tracking error must exceed "
                                         "servo_fault_error (servo_hold_error)")
    servo_hold_error: float = param(0.01, lo=0.001, hi=1.0, unit="rad", runtime=True,
                                    desc="a joint off its commanded angle by more than this "
                                         "while that angle stands still, for "
                                         "servo_fault_time, is a stuck servo (a healthy one "
                                         "settles onto it; the mission waits for 0.01 rad)")
    speed_fraction: float = param(0.9, lo=0.01, hi=1.0,
                                  desc="share of servo_speed / rate_hz the QP step box may use")
    reference_weight: float = param(1e4, lo=0.0, desc="Eq. 10 reference weight (paper: 1)")
    closure_weight: float = param(1e6, lo=0.0, desc="W1, ring closure weight (paper 1e6)")
    damping_weight: float = param(1e2, lo=0.0, desc="W2, damping weight (paper 1e2)")
    q_i: float = param(0.15, lo=0.0, hi=1.0, unit="rad",
                       desc="joint damper influence distance from a range end")
    q_s: float = param(0.02, lo=0.0, hi=1.0, unit="rad",
                       desc="joint damper safety distance from a range end")
    d_i: float = param(0.15, lo=0.0, hi=2.0, unit="m",
                       desc="collision damper influence distance (circle surfaces)")
    d_s: float = param(0.05, lo=0.0, hi=1.0, unit="m",
                       desc="smallest allowed circle surface distance")
    d_margin: float = param(0.005, lo=0.0, hi=0.5, unit="m",
                            desc="the collision damper aims at d_s + d_margin")
    xi_d: float = param(0.01, lo=0.0, hi=1.0, unit="m",
                        desc="collision damper gain per step")
    w_i: float = param(0.7, lo=0.0, hi=100.0, desc="manipulability damper influence")
    w_s: float = param(0.5, lo=0.0, hi=100.0, desc="smallest allowed manipulability w")
    w_margin: float = param(0.01, lo=0.0, hi=10.0,
                            desc="the manipulability damper aims at w_s + w_margin")
    xi_w: float = param(0.01, lo=0.0, hi=10.0, desc="manipulability damper gain per step")
    target_closure_tol_m: float = param(1e-3, lo=0.0, hi=1.0, unit="m",
                                        desc="a target's ring must be closed this well")
    target_closure_tol_rad: float = param(1e-3, lo=0.0, hi=1.0, unit="rad",
                                          desc="a target's heading closure tolerance")
    retract_tol: float = param(1e-9, lo=1e-15, hi=1e-2, unit="m / rad",
                               desc="closure of every output form")
    reach_tolerance: float = param(1e-4, lo=1e-12, hi=1.0, unit="rad",
                                   desc="max joint error counted as reached")
    stall_steps: int = param(40, lo=1, hi=100000,
                             desc="steps without stall_progress of improvement = stalled")
    stall_progress: float = param(1e-4, lo=0.0, hi=1.0, unit="rad",
                                  desc="improvement of the joint error that counts as progress")

    def __post_init__(self) -> None:
        rules = [
            (self.q_i > self.q_s, "need q_i > q_s"),
            (self.d_i > self.d_s + self.d_margin, "need d_i > d_s + d_margin"),
            (self.w_i > self.w_s + self.w_margin, "need w_i > w_s + w_margin"),
            (self.reference_weight > 0.0,
             "need reference_weight > 0 (the QP's only pull toward the target)"),
        ]
        for ok, msg in rules:
            if not ok:
                raise ConfigError(f"{NODE}: {msg}")

    @classmethod
    def from_mapping(cls, values: Mapping[str, Any]) -> PlannerParams:
        """Build and validate from a mapping, ignoring keys that are not planner parameters."""
        return build(cls, values, NODE, allow_unknown=True)


#: The section of halo.yaml that holds the key forms (data, not node parameters).
KEY_FORMS_SECTION = "key_forms"


def key_forms(config: Config) -> list[tuple[str, np.ndarray]]:
    """The key-form sequence of halo.yaml: ``key_forms.sequence`` names ``key_forms.<name>``.

    The key forms are data of the transformation experiment (mission, demo, benchmarks), not a
    parameter of any node: they have a section of their own.
    """
    section = config.nodes.get(KEY_FORMS_SECTION, {})
    seq = section.get("sequence", [])
    out = []
    for name in seq:
        if name not in section or name == "sequence":
            raise ConfigError(f"{KEY_FORMS_SECTION}: sequence names unknown form {name!r}")
        q = np.asarray(section[name], dtype=float)
        if q.shape != (config.robot.n_links,):
            raise ConfigError(f"{KEY_FORMS_SECTION}.{name}: needs {config.robot.n_links} "
                              f"angles")
        out.append((str(name), q))
    return out


# ------------------------------------------------------------------------------- planner
@dataclass
class StepResult:
    """Outcome of one planner cycle."""

    q: np.ndarray  # (n,) rad, the commanded form after this cycle
    state: str  # idle | moving | reached | stalled | blocked
    moved: bool  # whether the form changed this cycle
    joint_error: float  # rad, max |q_target - q| (nan without a target)
    metrics: FormMetrics
    qp_status: str = ""
    qp_time: float = 0.0  # s, QP build + solve
    alpha: float = 0.0  # accepted fraction of the QP step (0 = held)
    notes: list[str] = field(default_factory=list)


class TransformationPlanner:
    """Steps a commanded closed form towards a target through valid forms, one QP per cycle."""

    def __init__(self, model: RobotModel, params: PlannerParams | None = None) -> None:
        self.model = model
        self.params = p = params or PlannerParams()
        self.dt = 1.0 / p.rate_hz
        self.step_max = model.params.servo_speed * self.dt  # rad per cycle, hard
        self.qp_step = self.step_max * p.speed_fraction  # rad per cycle, QP box
        self.pairs = model.collision_pairs()
        self.solver = QPSolver(model.n)
        self.limits = [
            JointLimit(self.qp_step, p.q_i, p.q_s),
            SelfCollisionLimit(p.d_i, p.d_s + p.d_margin, p.xi_d),
            ManipulabilityLimit(p.w_i, p.w_s + p.w_margin, p.xi_w),
        ]
        self.closure = ClosureTask(p.closure_weight)
        self.damping = DampingTask(p.damping_weight)
        self.q: np.ndarray | None = None
        self.target: np.ndarray | None = None
        self.state = "idle"
        self.steps = 0  # cycles since the target was set
        self._best = math.inf
        self._best_step = 0
        self._cache: tuple[bytes, FormMetrics] | None = None

    # ------------------------------------------------------------------ set-up
    def reset(self, q: np.ndarray) -> None:
        """Set the commanded form (e.g. from the first measured joints); drops the target."""
        q = np.asarray(q, dtype=float)
        if q.shape != (self.model.n,) or not _all(np.isfinite(q), axis=None):
            raise ValueError(f"form must be {self.model.n} finite angles")
        self.q = q.copy()
        self.target = None
        self.state = "idle"

    def check_target(self, q: Sequence[float] | np.ndarray) -> list[str]:
        """Reasons to refuse target ``q`` (empty = acceptable); see :func:`validate_form`.

        The joint range is shrunk by q_s and the floors raised by the damper margins: the
        dampers would never let the planner reach a target beyond them.
        """
        p = self.params
        return validate_form(self.model, q, closure_tol_m=p.target_closure_tol_m,
                             closure_tol_rad=p.target_closure_tol_rad,
                             d_s=p.d_s + p.d_margin, w_s=p.w_s + p.w_margin,
                             joint_margin=p.q_s, pairs=self.pairs)

    def set_target(self, q: Sequence[float] | np.ndarray) -> list[str]:
        """Check and adopt a target (projected onto the closed ring); returns refusal reasons."""
        reasons = self.check_target(q)
        if reasons:
            return reasons
        try:
            target = project_to_closed(self.model, np.asarray(q, dtype=float), tol=1e-12)
        except ClosureError as exc:
            return [str(exc)]
        reasons = self.check_target(target)
        if reasons:
            return reasons
        self.target = target
        self.state = "moving"
        self.steps = 0
        self._best = math.inf
        self._best_step = 0
        return []

    @property
    def joint_error(self) -> float:
        """Max |q_target - q| in rad (nan without a target or a form)."""
        if self.target is None or self.q is None:
            return math.nan
        return float(_amax(np.abs(self.target - self.q), axis=None))

    # --------------------------------------------------------------- stepping
    def step_problems(self, q_prev: np.ndarray, q_new: np.ndarray) -> list[str]:
        """Why ``q_new`` may not follow ``q_prev`` (empty = fine): validity + servo speed."""
        return self._step_check(q_prev, q_new)[0]

    def _step_check(self, q_prev: np.ndarray, q_new: np.ndarray
                    ) -> tuple[list[str], FormMetrics | None]:
        """Validity of ``q_new`` after ``q_prev`` + the servo limit.

        A figure the previous form already violated (e.g. a measured start a little outside the
        range or not quite closed) must not get worse; otherwise the floors apply as they are.
        """
        p = self.params
        prev = self._metrics_of(q_prev)
        q_new = np.asarray(q_new, dtype=float)
        reasons, metrics = _validate(
            self.model, q_new, max(1e-3, prev.closure_position), max(1e-3, prev.closure_heading),
            min(p.d_s, prev.min_distance), min(p.w_s, prev.manipulability), -math.inf,
            self.pairs)
        lo = np.minimum(self.model.joint_min, q_prev)
        hi = np.maximum(self.model.joint_max, q_prev)
        for j in np.flatnonzero((q_new < lo) | (q_new > hi)):
            reasons.append(f"joint{j + 1} = {q_new[j]:.4f} rad is outside the joint range")
        jump = float(_amax(np.abs(q_new - q_prev), axis=None))
        if jump > self.step_max * (1.0 + 1e-9):
            reasons.append(f"step {jump:.4f} rad exceeds the servo limit {self.step_max:.4f}")
        if metrics is not None:
            self._cache = (q_new.tobytes(), metrics)
        return reasons, metrics

    def _metrics_of(self, q: np.ndarray) -> FormMetrics:
        """form_metrics(q), reusing the last computed one when q is the same form."""
        q = np.asarray(q, dtype=float)
        key = q.tobytes()
        if self._cache is None or self._cache[0] != key:
            self._cache = (key, form_metrics(self.model, q, self.pairs))
        return self._cache[1]

    def _result(self, moved: bool, status: str = "", qp_time: float = 0.0, alpha: float = 0.0,
                notes: list[str] | None = None, metrics: FormMetrics | None = None
                ) -> StepResult:
        return StepResult(q=self.q.copy(), state=self.state, moved=moved,
                          joint_error=self.joint_error,
                          metrics=metrics or self._metrics_of(self.q),
                          qp_status=status, qp_time=qp_time, alpha=alpha, notes=notes or [])

    def step(self) -> StepResult:
        """One cycle: solve, retract, accept (or hold). Needs :meth:`reset` first."""
        if self.q is None:
            raise RuntimeError("planner has no form: call reset(q) first")
        if self.target is None or self.state in ("reached", "stalled", "idle"):
            return self._result(False)
        p = self.params
        self.steps += 1
        err = self.joint_error
        if err <= p.reach_tolerance:
            return self._finish_if_close()
        ctx = FormContext(self.model, self.q)
        tasks = [ReferenceTask(self.target, p.reference_weight, max_step=self.qp_step),
                 self.closure, self.damping]
        sol = self.solver.solve(tasks, self.limits, ctx)
        notes: list[str] = []
        accepted = 0.0
        metrics = None
        if sol.ok:
            for alpha in (1.0, 0.5, 0.25):
                cand = _retract(self.model, self.q + alpha * sol.dx, p.retract_tol)
                problems, m = self._step_check(self.q, cand)
                if not problems:
                    self.q, metrics = cand, m
                    accepted = alpha
                    break
                notes = problems
        else:
            notes = [f"QP failed: {sol.status}"]
        moved = accepted > 0.0
        self.state = "moving" if moved else "blocked"
        if self.joint_error <= p.reach_tolerance:
            return self._finish_if_close(sol.status, sol.solve_time, accepted)
        self._track_progress()
        return self._result(moved, sol.status, sol.solve_time, accepted, notes, metrics)

    def _finish_if_close(self, status: str = "", qp_time: float = 0.0, alpha: float = 0.0
                         ) -> StepResult:
        """Within reach_tolerance: snap onto the (closed, valid) target if that step is allowed."""
        moved = False
        problems, metrics = self._step_check(self.q, self.target)
        if not problems:
            moved = bool(_any(self.q != self.target, axis=None))
            self.q = self.target.copy()
        else:
            metrics = None
        self.state = "reached"
        return self._result(moved, status, qp_time, alpha, metrics=metrics)

    def _track_progress(self) -> None:
        err = self.joint_error
        if err < self._best - self.params.stall_progress:
            self._best, self._best_step = err, self.steps
        elif self.steps - self._best_step >= self.params.stall_steps:
            self.state = "stalled"

    def step_bound(self, q_start: np.ndarray, q_target: np.ndarray, slack_steps: int = 40
                   ) -> int:
        """Cycles within which a free path is expected: straight-line time at the QP's reduced
        speed (damping shrinks each step by W_ref / (W_ref + W2)) plus ``slack_steps``."""
        p = self.params
        shrink = p.reference_weight / (p.reference_weight + p.damping_weight)
        dist = float(np.max(np.abs(np.asarray(q_target) - np.asarray(q_start))))
        return math.ceil(dist / (self.qp_step * shrink)) + slack_steps


@dataclass
class PlanResult:
    """A whole plan run offline (tests, benchmarks, the demo)."""

    forms: list[np.ndarray]  # every commanded form, the start first
    results: list[StepResult]
    reached: bool
    refused: list[str]

    @property
    def steps(self) -> int:
        """Cycles run."""
        return len(self.results)


def plan(planner: TransformationPlanner, q_start: np.ndarray, q_target: np.ndarray,
         max_steps: int = 2000) -> PlanResult:
    """Run the planner from ``q_start`` to ``q_target`` until reached / stalled / max_steps."""
    planner.reset(q_start)
    refused = planner.set_target(q_target)
    forms = [planner.q.copy()]
    results: list[StepResult] = []
    if refused:
        return PlanResult(forms, results, False, refused)
    for _ in range(max_steps):
        res = planner.step()
        results.append(res)
        forms.append(res.q)
        if res.state in ("reached", "stalled"):
            break
    return PlanResult(forms, results, planner.state == "reached", [])
