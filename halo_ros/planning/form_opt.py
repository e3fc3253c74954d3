"""Shape-adaptive grasping form (paper Sec. IV, Eq. 22-29): form + base pose over a flat object.

Variables q~ = [q_x, q_y, q_psi, q_1..q_n] (Eq. 24): the base-link pose in the object's planar
frame (m, rad) and the joints (rad). Each iteration solves one QP (Eq. 28) over the shared solver:

    min  ||J dq - dx||^2_W1 (ring closure) + ||dq~||^2_W2 (damping) + ||J_CoG dq~ - dx_CoG||^2_W3
    s.t. joint range (Eq. 13), self-collision (Eq. 16), manipulability (Eq. 19), contact (Eq. 27)

and steps q~ += dq~ (Eq. 29). A start *converges* when, all measured on the actual form (not the
linearisation): the 2-D CoG distance < ``cog_tolerance``, every gripper is inside the outline by
at least the contact margin ``contact_d_s``, and the form passes the planner's
:func:`~halo_ros.planning.planner.validate_form`
(joints inside the range less ``q_s``, ring closed within
``closure_tolerance`` m and rad, every checked guard-circle pair >= ``collision_d_s`` apart,
w >= ``w_s``). Starts (:meth:`FormOptimizer.starts`): the given (current) form if it is a valid
closed form, alternating with the regular polygon, at headings spread over the form's period,
each with the base placed so the robot CoG sits on the object CoG. Each start has an iteration
cap and is abandoned when it stalls; all starts share a wall-time budget. If Eq. 27's alpha rows
make a QP infeasible, that step relaxes them (see :meth:`FormOptimizer._step`).

The outline is pre-checked (:func:`check_outline`) with necessary conditions only, so a rejected
outline can really not be held; an outline that passes may still fail after every start.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field, fields

import numpy as np

from halo_ros.core.geometry import Polygon, points_from_flat
from halo_ros.core.model import TWO_PI, RobotModel, rot2
from halo_ros.planning.planner import form_metrics, validate_form
from halo_ros.planning.qp.context import FormContext
from halo_ros.planning.qp.core import QPSolver, Solution
from halo_ros.planning.qp.grasp import CoGTask, ContactLimit, ContactPullTask
from halo_ros.planning.qp.limits import JointLimit, ManipulabilityLimit, SelfCollisionLimit
from halo_ros.planning.qp.tasks import ClosureTask, DampingTask


@dataclass(frozen=True)
class FormParams:
    """Form optimizer settings (the ``form_optimizer`` section of halo.yaml). SI units, rad."""

    # Weights of Eq. 28 (W1 closure, W2 damping on all 11 variables, W3 CoG).
    w_closure: float = 1e6
    w_damping: float = 1e2
    w_cog: float = 1e4
    w_contact_pull: float = 1e4  # soft alpha rows of the fallback step (see _step)
    cog_max_step: float = 0.05  # m, clip of dx_CoG per iteration
    # Joint range damper (Eq. 13-15): dq_max rad per iteration, q_i / q_s rad from the ends.
    dq_max: float = 0.1
    q_i: float = 0.2
    q_s: float = 0.03
    # Self-collision damper between guard circles (Eq. 16-17), m and m per iteration.
    collision_d_i: float = 0.15
    collision_d_s: float = 0.06
    collision_xi: float = 0.02
    collision_skip: int = 2
    # Manipulability damper (Eq. 18-19).
    w_i: float = 0.8
    w_s: float = 0.55
    w_xi: float = 0.05
    # Contact limit (Eq. 26-27): margin d_s inside the outline, damper zone d_i, gain xi,
    # alpha = the inward step (m per iteration) demanded of a gripper inside by less than d_s.
    contact_d_i: float = 0.1
    contact_d_s: float = 0.03
    contact_xi: float = 0.02
    contact_alpha: float = 0.01
    # Convergence (paper: CoG distance < 5 mm) and budgets.
    cog_tolerance: float = 0.005
    closure_tolerance: float = 2e-4  # m and rad
    max_iterations: int = 300  # per start
    stall_iterations: int = 30  # give a start up after this many iterations without progress
    time_budget: float = 3.0  # s, all starts together
    start_headings: int = 8  # start headings per start form (see starts())
    max_starts: int = 8
    # OSQP accuracy per QP.
    qp_eps: float = 1e-6
    qp_max_iter: int = 2000

    @classmethod
    def from_dict(cls, values: dict) -> FormParams:
        """Build from a parameter mapping (unknown keys ignored); validates ranges."""
        known = {f.name: f for f in fields(cls)}
        kw = {}
        for k, v in values.items():
            if k not in known:
                continue
            if known[k].type in ("int",):
                kw[k] = int(v)
            else:
                kw[k] = float(v)
        p = cls(**kw)
        p.validate()
        return p

    def validate(self) -> None:
        """Raise ValueError naming the first inconsistent setting."""
        positive = ("w_closure", "w_damping", "w_cog", "w_contact_pull", "cog_max_step",
                    "dq_max", "collision_xi", "w_xi", "contact_xi", "contact_alpha",
                    "cog_tolerance", "closure_tolerance", "time_budget", "qp_eps")
        for name in positive:
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0.0):
                raise ValueError(f"{name} must be > 0, got {v}")
        pairs = (("q_i", "q_s"), ("collision_d_i", "collision_d_s"), ("w_i", "w_s"),
                 ("contact_d_i", "contact_d_s"))
        for hi, lo in pairs:
            if not getattr(self, hi) > getattr(self, lo):
                raise ValueError(f"{hi} ({getattr(self, hi)}) must exceed {lo} "
                                 f"({getattr(self, lo)})")
        if self.contact_d_s < 0.0 or self.collision_d_s < 0.0 or self.w_s < 0.0:
            raise ValueError("safety margins (contact_d_s, collision_d_s, w_s) must be >= 0")
        if min(self.max_iterations, self.max_starts, self.qp_max_iter, self.stall_iterations,
               self.start_headings) < 1:
            raise ValueError("max_iterations, stall_iterations, max_starts, start_headings and "
                             "qp_max_iter must be >= 1")


@dataclass
class FormStatus:
    """How far a form is from a valid grasp (all measured, not linearised)."""

    cog_distance: float  # m, 2-D robot CoG to object CoG
    min_contact: float  # m, smallest signed gripper distance to the outline (positive inside)
    closure: float  # max of the closure position (m) and heading (rad) errors
    joint_margin: float  # rad to the nearest range end (negative = outside)
    min_collision: float  # m, smallest checked guard-circle surface distance
    manipulability: float  # w

    def grasp_violations(self, p: FormParams) -> list[str]:
        """The grasp's own criteria not yet met: CoG distance and gripper margins."""
        out = []
        if not self.cog_distance < p.cog_tolerance:
            out.append(f"CoG distance {self.cog_distance * 1e3:.1f} mm >= "
                       f"{p.cog_tolerance * 1e3:.1f} mm")
        if not self.min_contact >= p.contact_d_s:
            out.append(f"a gripper is only {self.min_contact * 1e3:.1f} mm inside "
                       f"(< {p.contact_d_s * 1e3:.0f} mm)")
        return out


@dataclass
class FormResult:
    """Outcome of one optimisation (the best attempt when it failed)."""

    success: bool
    reason: str  # one line: what failed, or "converged"
    q: np.ndarray  # (n,) joint angles, rad
    pose: np.ndarray  # (3,) base-link [x, y, psi] in the object frame (m, rad)
    object_cog: np.ndarray  # (2,) m, object frame
    robot_cog: np.ndarray  # (2,) m, object frame
    iterations: int  # QP iterations over all starts
    starts: int  # starts tried
    elapsed: float  # s wall time
    status: FormStatus | None = None
    grippers: np.ndarray = field(default_factory=lambda: np.zeros((0, 2)))  # (g, 2) object frame
    trace: list[float] = field(default_factory=list)  # CoG distance per iteration, last start
    relaxed_steps: int = 0  # iterations that needed the relaxed contact rows (last start)

    @property
    def cog_distance(self) -> float:
        """2-D robot-CoG to object-CoG distance, m."""
        return float(np.linalg.norm(self.robot_cog - self.object_cog))

    def summary(self) -> str:
        """One-line report (the service response message)."""
        head = "converged" if self.success else f"failed: {self.reason}"
        st = self.status
        if st is None:  # refused before any iteration
            return f"{head}; {self.elapsed * 1e3:.0f} ms"
        return (f"{head}; CoG distance {self.cog_distance * 1e3:.2f} mm, min gripper margin "
                f"{st.min_contact * 1e3:.1f} mm, {self.iterations} iterations, "
                f"{self.starts} start(s), {self.elapsed * 1e3:.0f} ms")


def van_der_corput(count: int) -> list[float]:
    """The first ``count`` base-2 van der Corput fractions in [0, 1): 0, 1/2, 1/4, 3/4, 1/8..."""
    out = []
    for i in range(count):
        f, denom, k = 0.0, 1.0, i
        while k:
            denom *= 2.0
            f += (k & 1) / denom
            k >>= 1
        out.append(f)
    return out


def outline_requirements(model: RobotModel, p: FormParams) -> float:
    """The narrowest strip (m) that can hold every gripper, a necessary condition.

    Link headings change by at most q_max = max |joint limit| per joint and turn by 2 pi around
    the ring, so for every direction some link lies within q_max / 2 of it; that link's grippers
    span ``s cos(q_max / 2)`` across a strip perpendicular to it, s = the distance between the
    outermost grippers on one link (a gripper at offset L of link k sits at offset 0 of link k+1).
    The smallest s over the links gives the bound (0 if some link holds fewer than two grippers).
    """
    n, L = model.n, model.L
    on_link: list[list[float]] = [[] for _ in range(n)]
    for k, s in zip(model.gripper_links, model.gripper_offsets, strict=True):
        on_link[k].append(float(s))
        if s >= L - 1e-12:
            on_link[(k + 1) % n].append(0.0)
    spans = [max(v) - min(v) if len(v) >= 2 else 0.0 for v in on_link]
    q_max = max(abs(model.params.joint_min), abs(model.params.joint_max))
    return min(spans) * max(math.cos(0.5 * q_max), 0.0)


def check_outline(polygon: Polygon, model: RobotModel, p: FormParams) -> str | None:
    """A reason the outline can certainly not hold every gripper, or None (necessary checks)."""
    r, _ = polygon.inradius()
    if r <= p.contact_d_s:
        return (f"outline too thin: no point is {p.contact_d_s * 1e3:.0f} mm inside it "
                f"(largest inscribed circle radius {r * 1e3:.0f} mm)")
    need = outline_requirements(model, p)
    width = polygon.hull_width() - 2.0 * p.contact_d_s
    if width < need:
        return (f"outline too small or too thin to hold every gripper: {width:.3f} m wide inside "
                f"the margin, the ring needs at least {need:.3f} m")
    return None


def sample_objects(node_params: dict) -> dict[str, Polygon]:
    """The ``samples`` outlines of the form_optimizer config section, by name."""
    raw = node_params.get("samples", {}) or {}
    return {str(k): Polygon.from_points(points_from_flat(v)) for k, v in raw.items()}


class FormOptimizer:
    """Eq. 28-29 iterated from a few starts; see the module docstring."""

    def __init__(self, model: RobotModel, params: FormParams | None = None) -> None:
        self.model = model
        self.params = params or FormParams()
        self.params.validate()
        p = self.params
        self._limits_common = [
            JointLimit(p.dq_max, p.q_i, p.q_s),
            SelfCollisionLimit(p.collision_d_i, p.collision_d_s, p.collision_xi,
                               p.collision_skip),
            ManipulabilityLimit(p.w_i, p.w_s, p.w_xi),
        ]
        self._pairs = model.collision_pairs(p.collision_skip)

    # ------------------------------------------------------------ evaluation
    def status(self, q: np.ndarray, pose: np.ndarray, polygon: Polygon, target: np.ndarray
               ) -> FormStatus:
        """Measured distance of (q, pose) from a valid grasp of ``polygon`` with CoG ``target``."""
        m = self.model
        c, _ = m.cog_world(np.concatenate([pose, q]))
        grip = m.to_world(pose, m.gripper_points(q))
        fm = form_metrics(m, q, self._pairs)
        return FormStatus(
            cog_distance=float(np.linalg.norm(c - target)),
            min_contact=float(polygon.signed_distance(grip).d.min()),
            closure=max(fm.closure_position, fm.closure_heading),
            joint_margin=fm.joint_margin,
            min_collision=fm.min_distance,
            manipulability=fm.manipulability,
        )

    def form_violations(self, q: np.ndarray) -> list[str]:
        """The planner's form validity (:func:`~.planner.validate_form`): joint range
        shrunk by ``q_s``, ring closure within ``closure_tolerance``, guard circles >=
        ``collision_d_s``, w >= ``w_s``."""
        p = self.params
        return validate_form(self.model, q, closure_tol_m=p.closure_tolerance,
                             closure_tol_rad=p.closure_tolerance, d_s=p.collision_d_s,
                             w_s=p.w_s, joint_margin=p.q_s, pairs=self._pairs)

    def violations(self, st: FormStatus, q: np.ndarray) -> list[str]:
        """Everything not yet met (empty = a converged grasp): grasp criteria + form validity."""
        return st.grasp_violations(self.params) + self.form_violations(q)

    def start_pose(self, q: np.ndarray, psi: float, target: np.ndarray) -> np.ndarray:
        """Base pose [x, y, psi] that puts the CoG of form q, heading psi, on ``target``."""
        c = self.model.cog(q)[:2]
        xy = np.asarray(target) - rot2(psi) @ c
        return np.array([xy[0], xy[1], psi])

    def usable_start(self, q: np.ndarray | None) -> bool:
        """True when q is a closed, in-range form (worth starting from)."""
        if q is None:
            return False
        q = np.asarray(q, dtype=float)
        m = self.model
        if q.shape != (m.n,) or not np.all(np.isfinite(q)):
            return False
        if np.any(q < m.joint_min - 1e-6) or np.any(q > m.joint_max + 1e-6):
            return False
        return bool(np.abs(m.closure_residual(q)).max() < 1e-3)

    def shortfall(self, q: np.ndarray, psi: float, polygon: Polygon, target: np.ndarray
                  ) -> float:
        """Total contact shortfall sum(max(d_s - d_j, 0)) (m) of form q centred at heading psi."""
        pose = self.start_pose(q, psi, target)
        d = polygon.signed_distance(self.model.to_world(pose, self.model.gripper_points(q))).d
        return float(np.maximum(self.params.contact_d_s - d, 0.0).sum())

    def starts(self, initial_q: np.ndarray | None, initial_psi: float | None = None
               ) -> list[tuple[np.ndarray, float]]:
        """(form, heading) starts in the order tried, at most ``max_starts``.

        Forms: the current one (if usable) and the regular polygon, alternately. Headings: a
        van der Corput sequence over the form's period (2 pi; 2 pi / n for the regular polygon,
        its symmetry), i.e. 0, 1/2, 1/4, 3/4, 1/8 ... of it, so each retry lands as far as
        possible from the ones before, ``start_headings`` of them per form. ``initial_psi``
        (rad) replaces the current form's first heading. (Ranking the headings by the start's
        contact shortfall was tried and is worse: in a C the least-outside start is the one with
        a link stuck across the slot.)
        """
        p, m = self.params, self.model
        per_form: list[list[tuple[np.ndarray, float]]] = []
        if self.usable_start(initial_q):
            q = np.clip(np.asarray(initial_q, dtype=float), m.joint_min, m.joint_max)
            heads = [TWO_PI * f for f in van_der_corput(p.start_headings)]
            if initial_psi is not None and math.isfinite(initial_psi):
                heads = [float(initial_psi), *heads[:-1]]
            per_form.append([(q, h) for h in heads])
        regular = m.regular_polygon()
        per_form.append([(regular, TWO_PI / m.n * f) for f in van_der_corput(p.start_headings)])
        out = [s for group in zip(*per_form, strict=True) for s in group]
        return out[: p.max_starts]

    # ------------------------------------------------------------ optimise
    def optimize(self, polygon: Polygon, object_cog: np.ndarray | None = None,
                 initial_q: np.ndarray | None = None, initial_psi: float | None = None,
                 should_stop: Callable[[], bool] | None = None) -> FormResult:
        """Find a grasping form for ``polygon`` (object frame, m); see the module docstring.

        ``object_cog`` (2,) m defaults to the area centroid; ``initial_q`` (rad) is the current
        form (used first if it is a valid closed form), ``initial_psi`` (rad) an extra first
        start heading. ``should_stop`` is asked before every iteration: True ends the run
        (reason "cancelled").
        """
        t0 = time.perf_counter()
        p, m = self.params, self.model
        target = polygon.centroid if object_cog is None else np.asarray(object_cog, float)[:2]
        q_reg = m.regular_polygon()
        fallback = FormResult(False, "", q_reg, self.start_pose(q_reg, 0.0, target), target,
                              target.copy(), 0, 0, 0.0)
        if not np.all(np.isfinite(target)):
            fallback.reason = "object CoG is not finite"
            return self._finish(fallback, t0)
        reason = check_outline(polygon, m, p)
        if reason:
            fallback.reason = reason
            return self._finish(fallback, t0)
        # All weights divided by W3: the same minimiser, far fewer OSQP iterations (the raw
        # 1e2..1e6 spread makes ADMM crawl).
        s = 1.0 / p.w_cog
        contact = ContactLimit(polygon, p.contact_d_i, p.contact_d_s, p.contact_xi,
                               p.contact_alpha)
        tasks = [ClosureTask(p.w_closure * s), DampingTask(p.w_damping * s),
                 CoGTask(target, p.w_cog * s, p.cog_max_step)]
        limits = [*self._limits_common, contact]
        pull = ContactPullTask(contact, p.w_contact_pull * s)
        solver = QPSolver(3 + m.n, eps=p.qp_eps, max_iter=p.qp_max_iter)
        deadline = t0 + p.time_budget
        best: tuple[float, FormResult] | None = None
        total_iters, n_starts, timed_out, cancelled = 0, 0, False, False
        for q0, psi in self.starts(initial_q, initial_psi):
            if time.perf_counter() >= deadline:
                timed_out = True
                break
            n_starts += 1
            solver.reset()
            res = self._run_start(q0, psi, polygon, target, tasks, limits, pull, solver,
                                  deadline, should_stop)
            total_iters += res.iterations
            res.iterations, res.starts = total_iters, n_starts
            if res.success:
                return self._finish(res, t0)
            cancelled = res.reason.startswith("cancelled")
            timed_out = cancelled or res.reason.startswith("timed out")
            score = self._badness(res.status)
            if best is None or score < best[0]:
                best = (score, res)
            if timed_out:
                break
        res = best[1] if best is not None else fallback
        res.iterations, res.starts = total_iters, n_starts
        if cancelled:
            head = f"cancelled after {n_starts} start(s)"
        elif timed_out:
            head = f"time budget {p.time_budget:g} s exhausted after {n_starts} start(s)"
        else:
            head = f"no valid form from {n_starts} start(s)"
        res.reason = f"{head}; best attempt: {res.reason}" if best is not None else head
        return self._finish(res, t0)

    @staticmethod
    def _step(tasks: list, limits: list, pull: ContactPullTask, solver: QPSolver,
              ctx: FormContext) -> tuple[Solution, int]:
        """One QP of Eq. 28; if Eq. 27's alpha rows make it fail, relax them step by step.

        Fallback (not in the paper): the rows of grippers still inside by less than d_s become
        'no worse' (dd >= 0), then free, each time with a soft pull (ContactPullTask) towards
        the alpha step instead; every other limit stays hard.
        """
        sol = solver.solve(tasks, limits, ctx)
        if sol.ok:
            return sol, ContactLimit.STRICT
        for level in (ContactLimit.NO_WORSE, ContactLimit.FREE):
            pull.contact.relax = level
            try:
                sol = solver.solve([*tasks, pull], limits, ctx)
            finally:
                pull.contact.relax = ContactLimit.STRICT
            if sol.ok:
                break
        return sol, level

    def _badness(self, st: FormStatus | None) -> float:
        """Progress measure (m): 10 x contact shortfall + CoG distance + closure error."""
        if st is None:
            return math.inf
        return (10.0 * max(self.params.contact_d_s - st.min_contact, 0.0) + st.cog_distance
                + st.closure)

    def _finish(self, res: FormResult, t0: float) -> FormResult:
        res.elapsed = time.perf_counter() - t0
        return res

    def _run_start(self, q0: np.ndarray, psi: float, polygon: Polygon, target: np.ndarray,
                   tasks: list, limits: list, pull: ContactPullTask, solver: QPSolver,
                   deadline: float, should_stop: Callable[[], bool] | None = None
                   ) -> FormResult:
        """Iterate Eq. 28-29 from one start until converged, stuck or out of budget."""
        p, m = self.params, self.model
        ctx = FormContext(m, q0.copy(), self.start_pose(q0, psi, target))
        trace: list[float] = []
        fallbacks, it = 0, 0
        best_score, best_it = math.inf, 0
        while True:
            st = self.status(ctx.q, ctx.pose, polygon, target)
            trace.append(st.cog_distance)
            if not (st.grasp_violations(p) or self.form_violations(ctx.q)):
                reason = "converged"
                break
            score = self._badness(st)
            if score < best_score - 1e-4:
                best_score, best_it = score, it
            if it >= p.max_iterations:
                reason = f"iteration budget ({p.max_iterations} per start) exhausted"
                break
            if it - best_it >= p.stall_iterations:
                reason = f"stuck for {p.stall_iterations} iterations"
                break
            if time.perf_counter() >= deadline:
                reason = "timed out"
                break
            if should_stop is not None and should_stop():
                reason = "cancelled"
                break
            sol, level = self._step(tasks, limits, pull, solver, ctx)
            it += 1
            fallbacks += level > ContactLimit.STRICT
            if not sol.ok:
                reason = f"QP {sol.status} even with relaxed contact rows"
                break
            ctx = ctx.step(sol.dx)
        if reason != "converged":
            reason = f"{reason}: " + "; ".join(self.violations(st, ctx.q))
        c, _ = m.cog_world(ctx.qt)
        grip = m.to_world(ctx.pose, m.gripper_points(ctx.q))
        return FormResult(success=reason == "converged", reason=reason, q=ctx.q.copy(),
                          pose=ctx.pose.copy(), object_cog=np.asarray(target, float).copy(),
                          robot_cog=c, iterations=it, starts=1, elapsed=0.0, status=st,
                          grippers=grip, trace=trace, relaxed_steps=fallbacks)
