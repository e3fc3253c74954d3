"""MissionCore on a fake clock against a kinematic stand-in of the robot (no ROS, no plant).

The fake robot answers every request the mission makes and moves its CoG toward the setpoint with
a first-order lag, its joints toward the last target form at the servo speed; the grippers hold
when switched on at the grasp height over the object. Times are plain floats (s).
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from halo_ros.core.config import ConfigError, load_config
from halo_ros.core.model import RobotModel
from halo_ros.core.params import build
from halo_ros.core.rotation import quat_to_matrix
from halo_ros.planning import mission_core as M
from halo_ros.planning.planner import key_forms

DT = 0.04  # s, mission step (25 Hz)


@pytest.fixture(scope="module")
def config():
    return load_config()


def fast_params(**changes) -> M.MissionParams:
    base = {"settle": 0.2, "key_form_hold": 0.1, "object_hover": 2.0, "steady_time": 0.2,
            "abort_hold": 0.2}
    base.update(changes)
    return build(M.MissionParams, base, "mission")


class FakeRobot:
    """Answers the mission's requests and follows its setpoints (see the module docstring)."""

    def __init__(self, config, obj: M.MissionObject, grasp_q: np.ndarray) -> None:
        self.model = RobotModel(config.robot)
        self.obj = obj
        self.grasp_q = grasp_q
        self.q = self.model.regular_polygon()
        self.q_goal = self.q.copy()
        self.cog = np.array([0.0, 0.0, 0.0])
        self.vel = np.zeros(3)
        self.yaw = 0.0
        self.armed = False
        self.grippers = np.zeros(len(config.robot.gripper_links), dtype=int)
        self.magnets = False
        self.payload: tuple[float, np.ndarray] = (0.0, np.zeros(3))
        self.form: tuple[float, np.ndarray] | None = None
        self.grasp_pose: tuple[float, np.ndarray, float] | None = None
        self.answers: list[M.Answer] = []
        self.refuse: dict[str, str] = {}   # request kind -> refusal message
        self.odom_alive = True
        self.hold_fails = False
        self.log: list[tuple[float, str, object]] = []  # (t, what, value)
        self.setpoint: tuple[np.ndarray, float] | None = None

    def obs(self, now: float) -> M.MissionObs:
        R = quat_to_matrix(M.yaw_quat(self.yaw))
        pos = self.cog - R @ self.model.cog(self.q)
        o = M.MissionObs(
            odom_time=now if self.odom_alive else None, position=pos, quat=M.yaw_quat(self.yaw),
            velocity=self.vel.copy(), joints_time=now, q=self.q.copy(), armed=self.armed,
            grippers_time=now, grippers=self.grippers.copy(), form=self.form,
            grasp_pose=self.grasp_pose, answers=self.answers)
        self.answers = []
        return o

    def apply(self, now: float, cmd: M.MissionCommands) -> None:
        for r in cmd.requests:
            self.log.append((now, r.kind, r.value))
            if r.kind in self.refuse:
                self.answers.append(M.Answer(r.id, False, self.refuse[r.kind]))
                continue
            if r.kind == M.ARM:
                self.armed = bool(r.value)
            elif r.kind == M.OPTIMIZE_REQ:
                self.form = (now, self.grasp_q.copy())
                self.grasp_pose = (now, np.array([*self.obj.cog, self.obj.top_z]), 0.3)
            elif r.kind == M.GRIPPERS:
                self.magnets = bool(r.value)
            elif r.kind == M.PAYLOAD_REQ:
                self.payload = r.value
            self.answers.append(M.Answer(r.id, True, "ok"))
        if cmd.gripper_command is not None:
            self.log.append((now, "gripper_command", cmd.gripper_command))
            self.magnets = any(cmd.gripper_command)
        if cmd.target_form is not None:
            self.q_goal = cmd.target_form.copy()
        if cmd.setpoint is not None:
            self.setpoint = cmd.setpoint

    def advance(self, dt: float) -> None:
        step = np.clip(self.q_goal - self.q, -dt, dt)  # 1 rad/s
        self.q = self.q + step
        if self.armed and self.setpoint is not None:
            pos, yaw = self.setpoint
            new = self.cog + (pos - self.cog) * (1.0 - math.exp(-dt / 0.15))
            new[2] = max(new[2], 0.0)
            self.vel = (new - self.cog) / dt
            self.cog = new
            self.yaw += (M.wrap_angle(yaw - self.yaw)) * (1.0 - math.exp(-dt / 0.15))
        else:
            self.vel = np.zeros(3)
        at_height = abs(self.cog[2] - (self.obj.top_z + 0.25)) < 0.1
        if self.magnets:
            hold = (at_height or np.all(self.grippers == 2)) and not self.hold_fails
            self.grippers[:] = 2 if hold else 1
        else:
            self.grippers[:] = 0


class Run:
    """The fake robot and the core stepped together; hooks at chosen phases."""

    def __init__(self, config, params: M.MissionParams | None = None) -> None:
        self.params = params or fast_params()
        self.obj = M.configured_object(self.params, config)
        forms = key_forms(config)
        self.core = M.MissionCore(self.params, config.robot, forms, self.obj)
        self.robot = FakeRobot(config, self.obj, forms[1][1])
        self.t = 0.0
        self.phases: list[tuple[float, str]] = []
        self.cmds: list[M.MissionCommands] = []

    def step(self) -> M.MissionCommands:
        cmd = self.core.step(self.t, self.robot.obs(self.t))
        self.phases += [(self.t, p) for p in cmd.phases]
        self.robot.apply(self.t, cmd)
        self.robot.advance(DT)
        self.t = round(self.t + DT, 9)
        return cmd

    def until(self, pred, limit: float = 400.0) -> None:
        end = self.t + limit
        while not pred():
            assert self.t < end, f"not reached by {self.t:.1f} s; phases {self.names()[-4:]}"
            self.step()

    def names(self) -> list[str]:
        return [p for _, p in self.phases]

    def start(self) -> None:
        self.step()
        ok, msg = self.core.start(self.t, self.robot.obs(self.t))
        assert ok, msg


def test_phases_in_the_paper_order_and_the_requests_they_make(config):
    r = Run(config)
    r.start()
    r.until(lambda: not r.core.running)
    assert r.core.completed and r.core.result == "completed"
    expected = [M.TAKEOFF, M.HOVER, "transform: octagon (1/4)", "transform: oval (2/4)",
                "transform: bean (3/4)", "transform: octagon (4/4)", M.OPTIMIZE, M.GRASP_FORM,
                M.FLY_TO_OBJECT, M.DESCEND, M.GRASP, M.PAYLOAD, M.LIFT, M.HOVER_OBJECT,
                M.PUT_DOWN, M.RELEASE, M.RETURN, M.LAND, M.DISARM, M.DONE]
    assert r.names() == expected
    kinds = [(k, v if not isinstance(v, tuple) or k != M.PAYLOAD_REQ else v[0])
             for _, k, v in r.robot.log]
    assert kinds == [(M.ARM, True), (M.OPTIMIZE_REQ, None), (M.GRIPPERS, True),
                     (M.PAYLOAD_REQ, 1.25), (M.PAYLOAD_REQ, 0.0),
                     ("gripper_command", (0,) * 8), (M.ARM, False)]
    # the hover with the object lasted object_hover, with the object held throughout
    t = {p: t for t, p in r.phases}
    assert t[M.PUT_DOWN] - t[M.HOVER_OBJECT] == pytest.approx(2.0, abs=2 * DT)
    # the payload offset is the object CoG from the CoG, in the CoG frame (level, yaw 0.3)
    _, _, (_mass, offset) = next(x for x in r.robot.log if x[1] == M.PAYLOAD_REQ)
    assert offset[2] == 0.0 and np.linalg.norm(offset) < 0.05
    assert not r.robot.armed and np.all(r.robot.grippers == 0)
    assert r.robot.cog[2] < 0.02 and np.hypot(*r.robot.cog[:2]) < 0.05  # back home


def test_start_is_refused_while_running_with_stale_odom_or_armed(config):
    r = Run(config)
    r.step()
    r.robot.odom_alive = False
    ok, msg = r.core.start(r.t, r.robot.obs(r.t))
    assert not ok and msg == "refused: odom is stale or missing (never received)"
    r.robot.odom_alive = True
    r.robot.armed = True
    ok, msg = r.core.start(r.t, r.robot.obs(r.t))
    assert not ok and "armed" in msg
    r.robot.armed = False
    obs = r.robot.obs(r.t)
    obs.odom_time = r.t - 0.6  # input_timeout 0.5 s
    ok, msg = r.core.start(r.t, obs)
    assert not ok and msg == "refused: odom is stale or missing (age 0.6 s)"
    obs.odom_time = r.t + 5.0  # the clock went back past the last odom: not fresh either
    ok, msg = r.core.start(r.t, obs)
    assert not ok and msg.startswith("refused: odom is stale or missing"), msg
    r.start()
    r.until(lambda: r.core.phase == M.HOVER)
    ok, msg = r.core.start(r.t, r.robot.obs(r.t))
    assert not ok and msg == "refused: a mission is running (phase 'hover')"


def _abort_reason(r: Run) -> str:
    r.until(lambda: not r.core.running)
    assert not r.core.completed
    return r.core.abort_reason


@pytest.mark.parametrize("kind, phase, reason", [
    (M.ARM, M.TAKEOFF, "takeoff: arming refused: no"),
    (M.OPTIMIZE_REQ, M.OPTIMIZE, "optimize form: form optimisation failed: no"),
    (M.GRIPPERS, M.GRASP, "grasp: magnets on refused: no"),
    (M.PAYLOAD_REQ, M.PAYLOAD, "payload feed-forward: payload feed-forward refused: no"),
])
def test_a_refused_request_aborts_with_its_reason(config, kind, phase, reason):
    r = Run(config, fast_params(experiments=["grasp"]))
    r.robot.refuse[kind] = "no"
    r.start()
    assert _abort_reason(r) == reason
    assert r.names()[-1] == M.ABORTED and phase in r.names()
    assert not r.robot.armed


def test_each_precondition_failure_aborts_with_its_reason(config):
    # grasp form not reached: the planner never moves the joints
    r = Run(config, fast_params(experiments=["grasp"], phase_timeout=3.0))
    r.start()
    r.until(lambda: r.core.phase == M.GRASP_FORM)
    r.robot.q_goal = r.robot.q.copy()
    r.robot.apply = _without_forms(r.robot.apply)
    assert _abort_reason(r).startswith("transform: grasp form: timed out after 3 s waiting for "
                                       "the grasp form")
    # grippers never hold: the grasp times out with the states named
    r = Run(config, fast_params(experiments=["grasp"]))
    r.robot.hold_fails = True
    r.start()
    assert _abort_reason(r) == ("grasp: timed out after 5 s waiting for every gripper holding "
                                "on grippers/state")
    # grippers/state missing at the grasp: the precondition fails
    r = Run(config, fast_params(experiments=["grasp"]))
    r.start()
    r.until(lambda: r.core.phase == M.DESCEND)
    orig = r.robot.obs

    def no_grippers(now):
        o = orig(now)
        o.grippers, o.grippers_time = None, None
        return o

    r.robot.obs = no_grippers
    assert _abort_reason(r) == "grasp: precondition failed: grippers/state is stale or missing"
    # odom lost in flight: the guard aborts, and lands (odom comes back for the landing)
    r = Run(config)
    r.start()
    r.until(lambda: r.core.phase == M.HOVER)
    r.robot.odom_alive = False
    r.step()
    r.step()
    assert r.core.aborting
    assert r.core.abort_reason.startswith("odom is stale")


def _without_forms(apply):
    def wrapped(now, cmd):
        cmd.target_form = None
        apply(now, cmd)
    return wrapped


def test_abort_in_the_hover_with_the_object_lands_holding_then_disarms(config):
    r = Run(config, fast_params(experiments=["grasp"], object_hover=30.0))
    r.start()
    r.until(lambda: r.core.phase == M.HOVER_OBJECT)
    r.until(lambda: r.t - r.phases[-1][0] > 1.0)
    ok, msg = r.core.abort(r.t)
    assert ok and msg == "aborting: abort requested"
    ok, msg = r.core.abort(r.t)
    assert not ok and "already aborting" in msg
    x0 = r.robot.cog[:2].copy()
    held_at_touchdown = None
    while r.core.running:
        r.step()
        if held_at_touchdown is None and r.robot.cog[2] < 0.02:
            held_at_touchdown = (bool(np.all(r.robot.grippers == 2)), r.robot.armed)
    assert r.names()[-4:] == [M.ABORT_HOLD, M.ABORT_LAND, M.ABORT_DISARM, M.ABORTED]
    assert held_at_touchdown == (True, True)  # on the ground, still armed, object held
    events = [(k, v) for _, k, v in r.robot.log if k in (M.ARM, "gripper_command")]
    assert events[-2:] == [(M.ARM, False), ("gripper_command", (0,) * 8)]  # disarm, then off
    assert np.linalg.norm(r.robot.cog[:2] - x0) < 0.01  # landed where it was
    assert r.core.result == "aborted: abort requested"


def test_pause_holds_the_setpoint_and_resume_goes_on(config):
    r = Run(config, fast_params(experiments=[]))
    r.start()
    r.until(lambda: r.core.phase == M.TAKEOFF and r.robot.armed and r.robot.cog[2] > 0.3)
    ok, msg = r.core.pause(r.t)
    assert ok, msg
    assert r.core.pause(r.t)[0] is False
    sp0 = r.step().setpoint
    assert r.cmds == [] and r.names()[-1] == "paused: takeoff"
    for _ in range(100):  # 4 s paused: the setpoint does not move, no timeout runs
        cmd = r.step()
        assert np.array_equal(cmd.setpoint[0], sp0[0]) and cmd.phase == "paused: takeoff"
    ok, msg = r.core.resume(r.t)
    assert ok and msg == "resumed 'takeoff'"
    r.step()
    assert r.names()[-1] == M.TAKEOFF
    r.until(lambda: not r.core.running)
    assert r.core.completed
    assert r.names() == [M.TAKEOFF, "paused: takeoff", M.TAKEOFF, M.HOVER, M.LAND, M.DISARM,
                         M.DONE]


def test_mission_params_refuse_bad_values():
    with pytest.raises(ConfigError, match="mission.experiments"):
        build(M.MissionParams, {"experiments": ["flip"]}, "mission")
    with pytest.raises(ConfigError, match="mission.cruise_speed: must be >= 0.01"):
        build(M.MissionParams, {"cruise_speed": 0.0}, "mission")


def _busy_optimizer(robot: FakeRobot, answers: list[str]) -> None:
    """The optimizer answers ``answers`` (failures) first, then as usual."""
    orig = robot.apply

    def apply(now, cmd):
        for r in list(cmd.requests):
            if r.kind == M.OPTIMIZE_REQ and answers:
                robot.log.append((now, r.kind, r.value))
                robot.answers.append(M.Answer(r.id, False, answers.pop(0)))
                cmd.requests.remove(r)
        orig(now, cmd)

    robot.apply = apply


def test_a_busy_form_optimizer_is_asked_again_within_the_timeout(config):
    """Busy (another run), then 'outline changed during the optimisation': asked again after
    optimize_retry_delay 0.5 s each time; the third request succeeds and the grasp goes on."""
    from halo_ros.planning.form_optimizer_core import BUSY, SUPERSEDED

    r = Run(config, fast_params(experiments=["grasp"]))
    superseded = (f"{SUPERSEDED} (this run was for outline #1, the latest is #2): nothing "
                  f"published; call optimize again")
    _busy_optimizer(r.robot, [BUSY, superseded])
    r.start()
    r.until(lambda: r.core.phase == M.GRASP_FORM)
    asked = [t for t, kind, _ in r.robot.log if kind == M.OPTIMIZE_REQ]
    assert len(asked) == 3 and r.core.optimizer_retries == 2
    gaps = np.diff(asked)
    assert np.all(gaps >= 0.5 - 1e-9) and np.all(gaps <= 0.5 + 3 * DT), gaps


@pytest.mark.parametrize("changes, answers, reason", [
    ({"optimize_retries": 2}, ["an optimisation is already running"] * 5,
     ("optimize form: form optimisation failed: an optimisation is already running (busy "
      "after 3 requests in 1.")),
    ({"optimize_timeout": 1.2}, ["an optimisation is already running"] * 50,
     ("optimize form: form optimisation failed: an optimisation is already running (busy "
      "after 3 requests in 1.")),
    ({}, ["infeasible: no form holds the object"],
     "optimize form: form optimisation failed: infeasible: no form holds the object"),
])
def test_a_busy_optimizer_beyond_the_bounds_or_a_real_failure_aborts(config, changes, answers,
                                                                     reason):
    r = Run(config, fast_params(experiments=["grasp"], **changes))
    _busy_optimizer(r.robot, answers)
    r.start()
    assert _abort_reason(r).startswith(reason), r.core.abort_reason
    asked = [t for t, kind, _ in r.robot.log if kind == M.OPTIMIZE_REQ]
    assert len(asked) == (1 if "infeasible" in reason else 3)


# ------------------------------------------------------------------------------- faults
def _report_in(r: Run, phase: str, report: str) -> list[float]:
    """Make the fake robot report ``report`` on ``faults`` once, in the first step of ``phase``.
    Returns [the time it was reported] once it was."""
    obs, sent = r.robot.obs, []

    def with_fault(now: float) -> M.MissionObs:
        o = obs(now)
        if r.core.phase == phase and not sent:
            sent.append(now)
            o.faults = [report]
        return o

    r.robot.obs = with_fault
    return sent


ROTOR_REPORT = ("rotor_loss: rotor 3 lost (wrench residual matches its column of Q: cosine "
                "0.97, 9.0 N of its 9.1 N missing): dropped from the allocation, flying on 7 "
                "rotors (roll, pitch and thrust held, yaw given up)")


def test_a_rotor_loss_lands_at_once_by_default(config):
    r = Run(config, fast_params(experiments=["transformation"], abort_hold=5.0))
    sent = _report_in(r, "transform: oval (2/4)", ROTOR_REPORT)
    r.start()
    r.until(lambda: not r.core.running)
    t = {p: t for t, p in r.phases}
    assert r.core.abort_reason.startswith("rotor 3 lost (wrench residual")
    assert r.core.faults == [ROTOR_REPORT]
    # no abort hold for a fault (abort_hold 5 s): the landing starts in the step of the report
    assert t[M.ABORT_LAND] - sent[0] <= 2 * DT
    assert "transform: bean (3/4)" not in t and r.names()[-1] == M.ABORTED
    assert not r.robot.armed


def test_a_rotor_loss_with_finish_phase_ends_the_phase_then_lands(config):
    r = Run(config, fast_params(experiments=["transformation"], key_form_hold=1.0,
                                rotor_loss_action="finish_phase"))
    sent = _report_in(r, "transform: oval (2/4)", ROTOR_REPORT)
    r.start()
    r.until(lambda: bool(sent) and r.t > sent[0] + 0.2)
    (d,) = r.core.diagnostics(r.t)  # the landing due is shown while the phase goes on
    assert d.level == 1 and d.message.startswith("transform: oval (2/4), then landing")
    assert d.values["faults"] == 1 and d.values["last_fault"] == ROTOR_REPORT
    assert d.values["landing_after_phase"].startswith("rotor 3 lost")
    r.until(lambda: not r.core.running)
    (d,) = r.core.diagnostics(r.t)
    assert d.level == 2 and d.values["abort_reason"].startswith("rotor 3 lost")
    t = {p: t for t, p in r.phases}
    assert "transform: bean (3/4)" not in t
    # the oval phase ran to its end (its form reached, held key_form_hold) before the landing
    assert t[M.ABORT_LAND] - t["transform: oval (2/4)"] >= 1.0
    assert t[M.ABORT_LAND] > sent[0] + 0.5
    assert r.core.abort_reason.endswith("(phase 'transform: oval (2/4)' finished)")
    assert not r.robot.armed


@pytest.mark.parametrize("report", [
    ("servo_fault: joint 4 lags its commanded angle by 0.3 rad > servo_fault_error 0.2 for "
     "0.50 s (stuck or lagging servo): transformation stopped, holding the measured form"),
    "joint_feedback_lost: failsafe land: joint_states stale (0.105 s): landing upright",
])
def test_other_faults_abort_at_once_and_the_abort_ends_at_a_disarm(config, report):
    r = Run(config, fast_params(experiments=["transformation"], rotor_loss_action="finish_phase"))
    sent = _report_in(r, "transform: oval (2/4)", report)
    r.start()
    r.until(lambda: r.core.phase == M.ABORT_LAND)
    assert r.t - sent[0] <= 2 * DT
    assert r.core.abort_reason == report.split(":", 1)[1].strip()
    r.robot.armed = False  # the flight controller's failsafe landed and disarmed it
    r.until(lambda: not r.core.running, limit=2.0)
    assert r.names()[-1] == M.ABORTED


@pytest.mark.parametrize("off, seconds, aborts", [(0.6, 1.3, True), (0.4, 3.0, False),
                                                  (0.6, 0.8, False)])
def test_a_robot_that_does_not_follow_its_setpoint_aborts_the_mission(config, off, seconds,
                                                                      aborts):
    """The CoG pushed ``off`` m sideways off the setpoint for ``seconds`` in the hover with the
    object (a snag, an unstable loop): beyond max_tracking_error (0.5 m) for tracking_timeout
    (1 s) the mission aborts, naming the distance; closer, or shorter, it flies on."""
    r = Run(config, fast_params(experiments=["grasp"], object_hover=30.0))
    r.start()
    r.until(lambda: r.core.phase == M.HOVER_OBJECT)
    end = r.t + seconds
    while r.t < end:
        r.robot.cog = r.robot.setpoint[0] + [off, 0.0, 0.0]  # held there, whatever it commands
        r.step()
    r.step()
    if aborts:
        assert r.core.aborting and M.ABORT_HOLD in r.names()[-3:], r.names()[-3:]
        assert r.core.abort_reason.startswith(
            f"{M.HOVER_OBJECT}: tracking lost: the CoG is {off:.2f} m from its setpoint, beyond "
            f"max_tracking_error 0.5 m for 1."), r.core.abort_reason
    else:
        assert not r.core.aborting and r.core.phase == M.HOVER_OBJECT, r.core.abort_reason
