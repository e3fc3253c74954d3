"""The form optimizer's service logic as a core: outlines in, one answer per optimize call.

:class:`FormOptimizerCore` holds what the ``form_optimizer`` node serves: the latest outline
(valid or
not, with why not), the measured form used as the first start, the parameters, the answer of the
last optimisation and its health. It never reads a clock: ``now`` (s) comes with every call; the
optimizer's compute budget is its own (``time_budget``).

Rules:

- **The latest outline only.** Every outline received gets a sequence number; ``optimize``
  works on the latest. If another outline arrives while an optimisation runs, that run is
  cancelled at its next iteration and the answer is ``success=False`` "outline changed during
  the optimisation ...": nothing is published for an outline that a newer one replaced
  (call ``optimize`` again). A run that finishes in the instant the outline changes is refused
  the same way, so an answer always belongs to the latest outline.
- **Bounded input.** An outline with more than ``max_outline_vertices`` vertices is refused on
  arrival, before any geometry is computed (the polygon checks are super-linear); simplify it
  first.
- **Stoppable.** :meth:`cancel` ends a running optimisation at its next iteration (the answer
  says "cancelled"); :meth:`close` (node shutdown) does that and refuses every later call.
- Thread-safe: ``outline``/``joint_states``/``diagnostics`` may be called from other threads
  while ``optimize`` runs (the node runs it in its own executor thread).

Where the optimisation runs is the ``runner``'s business: by default in the calling thread (a
lock-step run, the tests); the node passes a :class:`ProcessRunner`, which runs it in a child
process. That keeps the node's interpreter free (no GIL contention with its callbacks) and its
SIGINT handling intact: OSQP installs its own SIGINT handler during every solve and swallows the
signal, so a node solving QPs in its own process can miss a Ctrl-C.

Also here: :class:`FormOptimizerParams` (the ``form_optimizer`` node's parameter schema: a
:class:`~halo_ros.planning.form_optimizer.FormParams` with the node's own fields) and
:func:`object_samples` (the ``object_samples`` data section of halo.yaml).
"""

from __future__ import annotations

import concurrent.futures
import contextlib
import ctypes
import math
import multiprocessing
import signal
import threading
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from halo_ros.core.config import Config, ConfigError, GraspObjectParams
from halo_ros.core.geometry import Polygon, PolygonError, points_from_flat
from halo_ros.core.model import RobotModel
from halo_ros.core.params import param, reuse
from halo_ros.core.status import ERROR, OK, WARN, Status
from halo_ros.planning.form_optimizer import FormOptimizer, FormParams, FormResult

NODE = "form_optimizer"
#: The section of halo.yaml that holds the sample outlines (data, not node parameters).
SAMPLES_SECTION = "object_samples"

#: Answer of optimize while another optimisation runs (a caller may retry it).
BUSY = "an optimisation is already running"
#: Start of the answer of a run whose outline was replaced meanwhile (a caller may retry it).
SUPERSEDED = "outline changed during the optimisation"
#: Start of the answer before any outline arrived (a caller may retry it).
NO_OUTLINE = "no outline yet"
#: Answers that say "busy, ask again" rather than "cannot".
RETRYABLE = (BUSY, SUPERSEDED, NO_OUTLINE)


# ------------------------------------------------------------------------------ parameters
@dataclass(frozen=True)
class FormOptimizerParams(FormParams):
    """Parameters of the form_optimizer node (section ``form_optimizer``): every
    :class:`~halo_ros.planning.form_optimizer.FormParams` field plus the node's own. The object's
    mass and CoG come from ``grasp_object`` (:class:`~halo_ros.core.config.GraspObjectParams`)."""

    object_mass: float = reuse(GraspObjectParams, "mass", runtime=True,
                               desc="the object's mass (reported with the result; "
                                    "grasp_object.mass)")
    object_cog: tuple = reuse(GraspObjectParams, "cog", runtime=True,
                              desc="[x, y] object CoG in the outline frame, [] = area centroid "
                                   "(grasp_object.cog)")
    use_joint_states: bool = param(True, desc="start from the measured form (joint_states) when "
                                              "it is valid")
    initial_object: str = param("", desc="name of an object_samples outline to load at start-up "
                                         "('' = none)")
    initial_object_frame: str = param("world", desc="frame_id of that sample outline")
    diagnostics_period: float = param(1.0, lo=0.0, hi=3600.0, unit="s",
                                      desc="period of the diagnostics (0 = none)")
    max_outline_vertices: int = param(100, lo=3, hi=100000, runtime=True,
                                      desc="outlines with more vertices are refused on arrival "
                                           "(simplify them first)")

    def __post_init__(self) -> None:
        super().__post_init__()
        if len(self.object_cog) not in (0, 2):
            raise ConfigError(f"{NODE}.object_cog: must be [x, y] or [], got "
                              f"{list(self.object_cog)}")

    def cog(self) -> np.ndarray | None:
        """The object CoG (2,) m, or None for the area centroid."""
        return np.asarray(self.object_cog, dtype=float) if len(self.object_cog) == 2 else None


def object_samples(config: Config) -> dict[str, Polygon]:
    """The sample outlines of the ``object_samples`` section (flat [x0, y0, ...] m), by name."""
    raw = config.nodes.get(SAMPLES_SECTION, {}) or {}
    out = {}
    for name, flat in raw.items():
        try:
            out[str(name)] = Polygon.from_points(points_from_flat(flat))
        except PolygonError as exc:
            raise ConfigError(f"{SAMPLES_SECTION}.{name}: {exc}") from exc
    return out


# ---------------------------------------------------------------------------------- runners
#: runner(model, params, polygon, object_cog, initial_q, should_stop) -> FormResult
Runner = Callable[[RobotModel, FormParams, Polygon, "np.ndarray | None", "np.ndarray | None",
                   Callable[[], bool]], FormResult]


def run_here(model: RobotModel, params: FormParams, polygon: Polygon,
             object_cog: np.ndarray | None, initial_q: np.ndarray | None,
             should_stop: Callable[[], bool]) -> FormResult:
    """The optimisation in the calling thread."""
    return FormOptimizer(model, params).optimize(polygon, object_cog, initial_q=initial_q,
                                                 should_stop=should_stop)


_WORKER_STOP: Any = None  # the stop event, in the child process
PR_SET_PDEATHSIG = 1  # prctl option: signal sent to this process when its parent dies


def _worker_init(stop: Any) -> None:
    global _WORKER_STOP
    _WORKER_STOP = stop
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # the parent decides when the child stops
    signal.signal(signal.SIGTERM, signal.SIG_DFL)  # ... with SIGTERM, which ends it, even if the
    signal.pthread_sigmask(signal.SIG_UNBLOCK, {signal.SIGTERM})  # spawning thread blocked it
    with contextlib.suppress(Exception):  # Linux: end with the parent, however it ends
        ctypes.CDLL(None).prctl(PR_SET_PDEATHSIG, signal.SIGTERM)


def _worker_ready() -> bool:
    return True


def _worker_optimize(model: RobotModel, params: FormParams, polygon: Polygon,
                     object_cog: np.ndarray | None, initial_q: np.ndarray | None) -> FormResult:
    return run_here(model, params, polygon, object_cog, initial_q, _WORKER_STOP.is_set)


class ProcessRunner:
    """Runs each optimisation in one persistent child process (``spawn``, started at once).

    ``should_stop`` is polled every ``poll`` s while the child works; when it turns true the
    child is told to stop at its next iteration (a shared event). :meth:`close` stops the child
    and does not wait for it.
    """

    def __init__(self, poll: float = 0.02) -> None:
        ctx = multiprocessing.get_context("spawn")
        self.poll = poll
        self._stop = ctx.Event()
        self._pool = concurrent.futures.ProcessPoolExecutor(
            max_workers=1, mp_context=ctx, initializer=_worker_init, initargs=(self._stop,))
        self._pool.submit(_worker_ready)  # start the child now, not at the first optimize

    def __call__(self, model: RobotModel, params: FormParams, polygon: Polygon,
                 object_cog: np.ndarray | None, initial_q: np.ndarray | None,
                 should_stop: Callable[[], bool]) -> FormResult:
        self._stop.clear()
        future = self._pool.submit(_worker_optimize, model, params, polygon, object_cog,
                                   initial_q)
        while True:
            try:
                return future.result(timeout=self.poll)
            except concurrent.futures.TimeoutError:
                if should_stop():
                    self._stop.set()

    def close(self) -> None:
        """Tell the child to stop, end it, and release the pool (a daemon thread kills a child
        still there after ``KILL_AFTER`` s). Waits at most ``KILL_AFTER`` s for the pool's
        manager thread, which ends once the child has: an interpreter that exits while that
        thread closes its wake-up pipe gets an OSError traceback from the pool's exit hook
        (CPython 3.11 checks and writes the pipe without a lock)."""
        self._stop.set()
        processes = list((getattr(self._pool, "_processes", None) or {}).values())
        manager = getattr(self._pool, "_executor_manager_thread", None)
        self._pool.shutdown(wait=False, cancel_futures=True)
        for proc in processes:
            proc.terminate()
        if processes:
            threading.Thread(target=_kill_late, args=(processes,), name="form-child-reaper",
                             daemon=True).start()
        if manager is not None and manager is not threading.current_thread():
            manager.join(KILL_AFTER)


#: s a terminated optimisation child may take to end before it is killed.
KILL_AFTER = 2.0


def _kill_late(processes: list[Any]) -> None:
    """Kill each of ``processes`` still alive ``KILL_AFTER`` s after its SIGTERM."""
    for proc in processes:
        proc.join(KILL_AFTER)
        if proc.is_alive():
            proc.kill()
            proc.join(KILL_AFTER)


# --------------------------------------------------------------------------------- answers
@dataclass(frozen=True)
class Outline:
    """One received outline: its number, the polygon (None if refused) and why, frame, z."""

    seq: int
    polygon: Polygon | None
    error: str
    frame_id: str
    z: float  # m, height of the outline in its frame (the grasp pose's z)
    received: float  # s, ``now`` at arrival
    vertices: int  # as received


@dataclass(frozen=True)
class GraspPose:
    """Where the robot CoG and base heading must be: x, y, z (m) in ``frame_id``, psi (rad).

    x, y: the solution's robot CoG (within ``cog_tolerance`` of the object CoG)."""

    x: float
    y: float
    z: float
    psi: float
    frame_id: str


@dataclass
class FormAnswer:
    """The answer to one optimize call (what the Trigger response and the outputs carry)."""

    success: bool
    message: str  # one line: the summary, or the reason nothing was found / published
    q: np.ndarray | None = None  # (n,) rad, the form (success only)
    grasp: GraspPose | None = None  # success only
    outline: Outline | None = None  # the outline this answer is for
    result: FormResult | None = None  # the optimizer's result (also a failed best attempt)
    stamp: float = math.nan  # s, ``now`` of the call
    superseded: bool = False  # another outline arrived during the run (nothing to publish)

    @property
    def publishable(self) -> bool:
        """True when the form and grasp pose should be published (success, latest outline)."""
        return self.success and self.q is not None and not self.superseded


class FormOptimizerCore:
    """Latest outline + optimize on demand; see the module docstring."""

    def __init__(self, model: RobotModel, params: Any = None,
                 samples: dict[str, Polygon] | None = None,
                 outline_topic: str = f"{NODE}/object", runner: Runner = run_here) -> None:
        self.model = model
        self.runner = runner
        self.params = params if params is not None else FormOptimizerParams()
        self.samples = dict(samples or {})
        self.outline_topic = outline_topic
        self._lock = threading.Lock()
        self._outline: Outline | None = None
        self._seq = 0
        self._current_q: np.ndarray | None = None
        self._running: tuple[int, float] | None = None  # (outline seq, start time)
        self._cancel = False
        self._closed = False
        self.last: FormAnswer | None = None
        self.calls = 0
        self.outlines_refused = 0
        self.answers_superseded = 0

    # -------------------------------------------------------------------------- inputs
    def set_params(self, params: Any) -> None:
        """New parameters (a validated FormOptimizerParams); used from the next optimize on."""
        with self._lock:
            self.params = params

    def outline(self, now: float, points_xy: Sequence[Sequence[float]] | np.ndarray,
                frame_id: str = "world", z: float = 0.0) -> str:
        """A new outline (m, vertices (m, 2) in ``frame_id`` at height ``z``), now the latest.

        Returns why it is refused ("" = valid). A refused outline still replaces the previous
        one: ``optimize`` then answers with the reason (never for an older outline).
        """
        n = len(points_xy)
        limit = self.params.max_outline_vertices
        poly: Polygon | None = None
        if n > limit:
            err = (f"outline has {n} vertices, more than max_outline_vertices = {limit}: "
                   f"simplify it")
        else:
            try:
                poly, err = Polygon.from_points(points_xy), ""
            except PolygonError as exc:
                err = str(exc)
        z = float(z) if math.isfinite(z) else 0.0
        with self._lock:
            self._seq += 1
            self._outline = Outline(self._seq, poly, err, str(frame_id), z, float(now), n)
            if err:
                self.outlines_refused += 1
        return err

    def load_sample(self, now: float, name: str, frame_id: str = "world") -> str:
        """Make the sample outline ``name`` the latest one (ConfigError if there is none)."""
        if name not in self.samples:
            raise ConfigError(f"{NODE}.initial_object: {name!r} is not a sample "
                              f"({', '.join(self.samples) or 'none'})")
        return self.outline(now, self.samples[name].vertices, frame_id, 0.0)

    def joint_states(self, now: float, q: np.ndarray) -> None:
        """The measured form (rad), the first start of the next optimisation when valid."""
        with self._lock:
            self._current_q = np.array(q, dtype=float)

    def cancel(self) -> None:
        """Stop a running optimisation at its next iteration (answer: "cancelled")."""
        self._cancel = True

    def close(self) -> None:
        """Shutdown: cancel a running optimisation and refuse every later one."""
        self._closed = True
        self._cancel = True
        close = getattr(self.runner, "close", None)
        if close is not None:
            close()

    # ------------------------------------------------------------------------ optimise
    def optimize(self, now: float, should_stop: Callable[[], bool] | None = None
                 ) -> FormAnswer:
        """Optimise for the latest outline (blocking, within ``time_budget``); never raises
        for bad input: every failure is ``success=False`` with the reason."""
        with self._lock:
            if self._closed:
                return FormAnswer(False, "shutting down", stamp=now)
            if self._running is not None:
                return FormAnswer(False, BUSY, stamp=now)
            outline, params = self._outline, self.params
            current = self._current_q if params.use_joint_states else None
            self.calls += 1
            self._cancel = False
            if outline is not None and outline.polygon is not None:
                self._running = (outline.seq, float(now))
        answer = self._answer(now, outline, params, current, should_stop)
        with self._lock:
            self._running = None
            self.last = answer
        return answer

    def _answer(self, now: float, outline: Outline | None, params: Any,
                current: np.ndarray | None, should_stop: Callable[[], bool] | None
                ) -> FormAnswer:
        if outline is None:
            return FormAnswer(False, f"{NO_OUTLINE}: publish a geometry_msgs/PolygonStamped "
                                     f"on {self.outline_topic}", stamp=now)
        if outline.polygon is None:
            return FormAnswer(False, f"bad outline: {outline.error}", outline=outline, stamp=now)

        def stop() -> bool:
            return (self._cancel or self._seq != outline.seq
                    or (should_stop is not None and should_stop()))

        try:
            res = self.runner(self.model, params, outline.polygon, params.cog(), current,
                              stop)
        except (concurrent.futures.CancelledError, concurrent.futures.BrokenExecutor,
                RuntimeError) as exc:
            if self._closed:
                return FormAnswer(False, "shutting down", outline=outline, stamp=now)
            raise RuntimeError(f"optimisation failed: {exc!r}") from exc
        with self._lock:
            latest = self._seq
        if latest != outline.seq:
            self.answers_superseded += 1
            return FormAnswer(False, f"{SUPERSEDED} (this run was "
                                     f"for outline #{outline.seq}, the latest is #{latest}): "
                                     f"nothing published; call optimize again", outline=outline,
                              result=res, stamp=now, superseded=True)
        if self._cancel:
            return FormAnswer(False, f"cancelled: {res.summary()}", outline=outline, result=res,
                              stamp=now)
        message = f"{res.summary()}; object mass {params.object_mass:g} kg"
        if not res.success:
            return FormAnswer(False, message, outline=outline, result=res, stamp=now)
        # The solution's robot CoG (within cog_tolerance of the object CoG): with it and the
        # form, every gripper sits where the optimizer verified its margin.
        grasp = GraspPose(float(res.robot_cog[0]), float(res.robot_cog[1]), outline.z,
                          float(res.pose[2]), outline.frame_id)
        return FormAnswer(True, message, q=res.q.copy(), grasp=grasp, outline=outline,
                          result=res, stamp=now)

    # ------------------------------------------------------------------------- reports
    @property
    def latest(self) -> Outline | None:
        """The latest outline received (None before the first)."""
        return self._outline

    @property
    def running(self) -> bool:
        """True while an optimisation runs."""
        return self._running is not None

    def diagnostics(self, now: float) -> list[Status]:
        """One ``status``: outline state, running time, last answer."""
        with self._lock:
            outline, running, last = self._outline, self._running, self.last
        values: dict[str, Any] = {"optimisations": self.calls,
                                  "object_mass_kg": float(self.params.object_mass),
                                  "outlines_refused": self.outlines_refused,
                                  "answers_superseded": self.answers_superseded}
        if outline is None:
            level, text = WARN, "no outline yet"
        elif outline.polygon is None:
            level, text = ERROR, f"bad outline: {outline.error}"
            values["outline_vertices"] = outline.vertices
        else:
            values["outline_vertices"] = len(outline.polygon.vertices)
            values["outline_area_m2"] = float(outline.polygon.area)
            values["outline_seq"] = outline.seq
            level, text = OK, "ready"
        if last is not None and last.result is not None:
            r = last.result
            values.update({"converged": r.success, "cog_distance_m": r.cog_distance,
                           "iterations": r.iterations, "time_s": r.elapsed})
        if last is not None:
            values["last_result"] = last.message
            if not last.success and level == OK:
                level, text = WARN, "last optimisation failed"
        if running is not None:
            values["running_s"] = now - running[1]
            if level != ERROR:
                level, text = OK, f"optimising outline #{running[0]}"
        return [Status(level, "status", text, values)]
