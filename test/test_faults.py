"""The fault campaign: ``demo --lockstep``'s short mission flown with one injected fault each.

Every case draws its fault time (and rotor or joint, or outage length) from a generator seeded
with the campaign seed, printed with every flight: ``HALO_FAULT_SEED`` when set (to replay a
run), else a fresh one per test session. Each case is flown once (a module-scoped cache) and
judged twice:

- :func:`test_fault_campaign`, from the bag by the demo's fault analysis
  (:mod:`halo_ros.tools.faults`, ground truth): no crash (max tilt <= 20 deg, touchdown
  vertical speed <= 0.5 m/s, <= 1.0 m/s after odom lost for good or the board link lost),
  disarmed at the end, at most 1 m (2 m for odom or link) from where the fault struck, the
  fault named in the summary; a rotor dead before take-off: never above 0.3 m;
- :func:`test_fault_reaction`, the rule that reacted (the reports on ``faults``, the mission's
  result and phases, the controller's log and diagnostics): a rotor loss found within 0.5 s,
  its thrust zero from then on, the landing at once; a stuck servo reported by the planner; an
  outage up to the ride-through flown through (the mission completes), a longer one reported
  and landed on; and the controller's log never says "touched down" above the ground.

The run goes on until the mission ends (an abort's landing, or its completion when the fault
was ridden through or never seen). The board link loss is the boards' failsafe
(:mod:`halo_ros.sim.board_failsafe`); the other kinds are the flight core's and the planner's
rules (``docs/safety.md``, "Faults"). The default suite flies two cases (a rotor dead before
take-off, odom lost for good); ``-m slow`` flies them all.
"""

from __future__ import annotations

import dataclasses
import math
import os
import re
import secrets
from dataclasses import dataclass
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

from halo_ros.core.config import Config, RobotParams, load_config
from halo_ros.core.flight_core import FlightParams
from halo_ros.core.interface_spec import (
    JOINT_FEEDBACK_LOST,
    ODOM_LOST,
    ROTOR_LOSS,
    SERVO_FAULT,
    TAKEOFF_REFUSED,
    fault_kind,
)
from halo_ros.core.model import RobotModel
from halo_ros.core.params import build
from halo_ros.nodes.demo import analyse, fault_schedule, settings
from halo_ros.planning import mission_core as M
from halo_ros.sim import faults as F
from halo_ros.tools.analysis import FlightData, load_flight
from halo_ros.tools.faults import (
    CONTACT_BAND,
    FAULT_EVENTS,
    GROUND_TRUTH,
    FaultReport,
    fault_reports,
    truth_arrays,
)
from halo_ros.tools.lockstep import Lockstep

#: One worker flies these, each case once (the module's flight cache).
pytestmark = pytest.mark.xdist_group("fault_campaign")
#: The campaign seed (printed with every flight).
SEED = int(os.environ.get("HALO_FAULT_SEED") or secrets.randbelow(2**31))
#: The short mission hovers at its height from ~9.4 s and transforms until ~15.5 s.
AIRBORNE = (9.5, 15.0)
#: Climbing through 0.3 ... 0.9 m during the take-off.
CLIMB = (6.0, 9.0)
#: Take-off starts at ~1.0 s (mission start after the settle).
BEFORE_TAKEOFF = (0.0, 1.0)
#: Simulated time flown after the fault at most, s (the mission's end ends the run earlier).
AFTER = 100.0
#: s: a rotor loss is found within this of its strike.
ROTOR_DETECTION = 0.5
#: s: outages this close to the ride-through bound may go either way (the last sample before
#: the outage and the latency add to its length).
RIDE_MARGIN = 0.05
#: s: the mission's abort landing starts within this of the report (a mission step or two).
LAND_AT_ONCE = 0.1
MAX_TILT = math.radians(20.0)
TOUCHDOWN = 0.5  # m/s
TOUCHDOWN_BLIND = 1.0  # m/s: odom lost for good, or the board link lost
DISTANCE = 1.0  # m
DISTANCE_BLIND = 2.0  # m: odom or link
NEVER_ABOVE = 0.3  # m: a rotor dead before take-off
#: "[  12.34 s] flight_controller: ..." lines of the run's log.
LOG_TIME = re.compile(r"^\[\s*([-0-9.]+) s\] flight_controller: (.*)$")


@dataclass(frozen=True)
class Case:
    """One campaign case: ``draw(rng)`` gives the ``simulator.fault_*`` values."""

    name: str
    kind: str
    window: tuple[float, float] = AIRBORNE
    duration: tuple[float, float] | None = None  # outages: drawn in this range; None = for good
    gain: float = 0.0  # rotor loss
    slow: bool = True

    def draw(self, rng: np.random.Generator) -> dict[str, list[float]]:
        t = round(float(rng.uniform(*self.window)), 3)
        if self.kind == F.ROTOR_LOSS:
            row = [t, int(rng.integers(1, 9)), self.gain]
        elif self.kind == F.SERVO_STUCK:
            row = [t, int(rng.integers(1, 9))]
        else:
            d = 0.0 if self.duration is None else round(float(rng.uniform(*self.duration)), 3)
            row = [t, d]
        return {F.PARAMS[self.kind]: row}

    @property
    def blind(self) -> bool:
        """Odom lost for good or the link lost: the looser touchdown / distance bounds."""
        return self.kind == F.LINK_LOSS or (self.kind == F.ODOM_LOSS and self.duration is None)


CASES = [
    Case("link_loss_for_good", F.LINK_LOSS, window=CLIMB),
    Case("link_loss_brief", F.LINK_LOSS, window=CLIMB, duration=(0.5, 2.0)),
    Case("link_loss_hover", F.LINK_LOSS),
    Case("link_loss_long", F.LINK_LOSS, duration=(3.0, 8.0)),
    Case("rotor_dead", F.ROTOR_LOSS),
    Case("rotor_weak", F.ROTOR_LOSS, gain=0.5),
    Case("rotor_dead_before_takeoff", F.ROTOR_LOSS, window=BEFORE_TAKEOFF, slow=False),
    Case("servo_stuck", F.SERVO_STUCK),
    Case("feedback_loss_ride_through", F.FEEDBACK_LOSS, duration=(0.2, 0.45)),
    Case("feedback_loss_brief", F.FEEDBACK_LOSS, duration=(0.55, 1.5)),
    Case("feedback_loss_for_good", F.FEEDBACK_LOSS),
    Case("odom_loss_ride_through", F.ODOM_LOSS, duration=(0.2, 0.45)),
    Case("odom_loss_brief", F.ODOM_LOSS, duration=(0.55, 1.0)),
    Case("odom_loss_for_good", F.ODOM_LOSS, slow=False),
]
PARAMS = [pytest.param(c, id=c.name, marks=[pytest.mark.slow] if c.slow else [])
          for c in CASES]


@pytest.fixture(scope="module")
def base_config() -> Config:
    return load_config()


def with_faults(config: Config, values: dict) -> Config:
    """``config`` with ``values`` in its simulator section (as ``--config FILE`` would)."""
    sim = {**config.nodes.get("simulator", {}), **values}
    return dataclasses.replace(config, nodes={**config.nodes, "simulator": sim})


@dataclass
class Flown:
    values: dict
    report: FaultReport
    summary: str
    result: str
    loop: Lockstep | None = None
    data: FlightData | None = None


def fly(config: Config, values: dict, out: Path) -> Flown:
    """``demo --lockstep --short`` with the faults ``values`` until the mission ends: the run,
    its bag's flight and its fault report."""
    cfg = with_faults(config, values)
    s = settings(cfg, short=True)
    schedule = fault_schedule(cfg)
    assert len(schedule) == 1
    loop = Lockstep(cfg, s.mission, bag=out / "bag")
    res = loop.run(limit=schedule.faults[0].t + AFTER)
    data = load_flight(out / "bag", cfg.robot)
    summary, _ = analyse(out / "bag", out, cfg, s, res.completed, plots=False, data=data)
    (report,) = fault_reports(data, schedule)
    return Flown(values, report, summary, res.result, loop, data)


_FLOWN: dict[str, Flown] = {}


@pytest.fixture(scope="module")
def flights(base_config: Config, tmp_path_factory: pytest.TempPathFactory):
    """Each case's flight, flown at its first use in this module."""

    def get(case: Case) -> Flown:
        if case.name not in _FLOWN:
            rng = np.random.default_rng([SEED, CASES.index(case)])
            values = case.draw(rng)
            print(f"fault campaign seed {SEED} (HALO_FAULT_SEED={SEED} replays it): "
                  f"{case.name} {values}")
            f = _FLOWN[case.name] = fly(base_config, values, tmp_path_factory.mktemp(case.name))
            seen = ", ".join(f"{fault_kind(r)} +{t - f.report.t:.2f} s"
                             for t, r in f.loop.faults) if f.loop is not None else ""
            print("\n".join([f"  result: {f.result}", f"  reports: {seen or 'none'}",
                             *f.report.describe()]))
        return _FLOWN[case.name]

    return get


def check(case: Case, f: Flown) -> list[str]:
    """The campaign's figures for one run: the list of those it misses."""
    r = f.report
    bad = []
    if not r.seen or r.fault.describe() not in f.summary:
        bad.append("the fault is not named in the summary")
    if not r.max_tilt <= MAX_TILT:
        bad.append(f"max tilt {math.degrees(r.max_tilt):.1f} deg > 20")
    limit = TOUCHDOWN_BLIND if case.blind else TOUCHDOWN
    if not r.touchdown_speed <= limit:
        bad.append(f"touchdown {r.touchdown_speed:.2f} m/s > {limit} (nan: not at rest)")
    if r.disarmed is not True:
        bad.append("not disarmed at the end")
    dist = DISTANCE_BLIND if case.kind in (F.ODOM_LOSS, F.LINK_LOSS) else DISTANCE
    if not r.distance <= dist:
        bad.append(f"{r.distance:.2f} m from where the fault struck > {dist}")
    if case.window == BEFORE_TAKEOFF and not r.max_height <= NEVER_ABOVE:
        bad.append(f"rose to {r.max_height:.2f} m > {NEVER_ABOVE}")
    return bad


def _context(case: Case, f: Flown) -> str:
    return (f"seed {SEED}, {case.name} {f.values} ({f.result})\n"
            + "\n".join(f.report.describe()))


@pytest.mark.timeout(600)
@pytest.mark.parametrize("case", PARAMS)
def test_fault_campaign(case: Case, flights):
    f = flights(case)
    bad = check(case, f)
    assert not bad, "; ".join(bad) + "\n" + _context(case, f)


def controller_log(f: Flown) -> list[tuple[float, str]]:
    """The flight controller's log lines of the run: (simulated s, text)."""
    assert f.loop is not None
    out = []
    for line in f.loop.log:
        m = LOG_TIME.match(line)
        if m:
            out.append((float(m.group(1)), m.group(2)))
    return out


def ride_through(config: Config, case: Case, f: Flown) -> bool | None:
    """An outage this case should fly through (True), or not (False); None: too close to the
    bound to say (or not an outage the flight core rides through)."""
    p = build(FlightParams, config.node_params("flight_controller"), "flight_controller")
    bound = {F.ODOM_LOSS: max(p.odom_timeout, p.odom_ride_through),
             F.FEEDBACK_LOSS: max(p.joint_timeout, p.joint_ride_through)}.get(case.kind)
    if bound is None:
        return None
    d = f.report.fault.duration
    if f.report.fault.for_good or d > bound:
        return False
    return True if d <= bound - RIDE_MARGIN else None


def reaction(config: Config, case: Case, f: Flown) -> list[str]:
    """What the rules of ``case`` should have done and did not (module doc)."""
    loop = f.loop
    assert loop is not None
    fault = f.report.fault
    kinds = [fault_kind(r) for _, r in loop.faults]
    bad = []
    log = controller_log(f)
    # never "touched down" above the ground (ground truth at the line's time)
    tr = truth_arrays(f.data.series if f.data is not None else {})
    for t, text in log:
        if "touched down" in text and tr.t.size:
            k = min(int(np.searchsorted(tr.t, t)), tr.t.size - 1)
            up = float(tr.pos[k, 2] - tr.pos[-1, 2])
            if up > CONTACT_BAND:
                bad.append(f"log says {text!r} at {t:.2f} s with the robot {up:.2f} m up")
    after = [p for t, p in loop.phases if t >= fault.t]
    if case.kind == F.ROTOR_LOSS:
        want = TAKEOFF_REFUSED if case.window == BEFORE_TAKEOFF else ROTOR_LOSS
        if kinds != [want]:
            return bad + [f"fault reports {kinds}, want [{want}]"]
        t_found, text = loop.faults[0]
        i = fault.index - 1
        if f"rotor {fault.index} lost" not in text:
            bad.append(f"the report blames another rotor: {text}")
        if want == ROTOR_LOSS and not t_found - fault.t <= ROTOR_DETECTION:
            bad.append(f"found {t_found - fault.t:.2f} s after the loss > {ROTOR_DETECTION}")
        fc = loop.flight
        if fc.dead_rotors != [i] or bool(fc.controller.rotor_available[i]):
            bad.append(f"rotor {fault.index} not dropped: {fc.dead_rotors}")
        rotors = next(s for s in fc.diagnostics(loop.now) if s.name == "rotors")
        if rotors.values["lost"] != str(fault.index) or rotors.values["in_use"] != 7:
            bad.append(f"rotors diagnostics {rotors.values}")
        d = f.data
        assert d is not None
        cmd = d.thrusts[d.thrust_t > t_found + 0.05, i]  # (the bag stamps the next cycle)
        if cmd.size == 0 or float(np.max(np.abs(cmd))) != 0.0:
            bad.append(f"rotor {fault.index} still commanded after its loss "
                       f"(max {float(np.max(np.abs(cmd))) if cmd.size else math.nan:.2f} N)")
        head = "take-off refused: " if want == TAKEOFF_REFUSED else ""
        if not f.result.startswith(f"aborted: {head}rotor {fault.index} lost"):
            bad.append(f"mission result {f.result!r}")
        t_land = next((t for t, p in loop.phases if t >= t_found and p == M.ABORT_LAND), None)
        if t_land is None or t_land - t_found > LAND_AT_ONCE:
            bad.append(f"no landing at once: phases after the fault {after}")
        return bad
    if case.kind == F.SERVO_STUCK:
        if kinds == []:  # stuck where it was to stay: the mission completes
            if f.result != "completed":
                bad.append(f"no servo fault reported, mission result {f.result!r}")
        elif kinds != [SERVO_FAULT] or not f.result.startswith(
                f"aborted: joint {fault.index} lags"):
            bad.append(f"fault reports {kinds}, mission result {f.result!r}")
        return bad
    if case.kind == F.LINK_LOSS:  # the boards' failsafe: the figures judge it
        return bad
    ride = ride_through(config, case, f)
    want = ODOM_LOST if case.kind == F.ODOM_LOSS else JOINT_FEEDBACK_LOST
    if ride is True:
        if kinds or f.result != "completed":
            bad.append(f"not ridden through: reports {kinds}, mission result {f.result!r}")
        return bad
    if ride is None and not kinds:  # at the bound, flown through: the mission completes
        if f.result != "completed":
            bad.append(f"no report and mission result {f.result!r}")
        return bad
    if kinds != [want] or not f.result.startswith("aborted"):
        bad.append(f"fault reports {kinds} (want [{want}]), mission result {f.result!r}")
    touched = [text for _, text in log if "failsafe landing: touched down" in text]
    source = "(accelerometer" if case.kind == F.ODOM_LOSS and fault.for_good else "(CoG"
    if fault.for_good and not any(source in text for text in touched):
        bad.append(f"no touchdown detected {source}...): {touched}")
    return bad


@pytest.mark.timeout(600)
@pytest.mark.parametrize("case", PARAMS)
def test_fault_reaction(case: Case, flights, base_config: Config):
    f = flights(case)
    bad = reaction(base_config, case, f)
    assert not bad, "; ".join(bad) + "\n" + _context(case, f)


def test_check_fails_a_crash():
    """The campaign's judge is not blind: a planted crash report misses every figure."""
    fault = F.Fault(F.ROTOR_LOSS, 0.5, 3, 0.0)
    crash = FaultReport(fault, 0.5, True, max_tilt=math.radians(80.0), touchdown_speed=4.5,
                        max_height=0.6, distance=2.5, disarmed=False)
    case = next(c for c in CASES if c.name == "rotor_dead_before_takeoff")
    bad = check(case, Flown({}, crash, "no faults here", "aborted"))
    assert len(bad) == 6, bad
    fine = dataclasses.replace(crash, max_tilt=0.1, touchdown_speed=0.2, max_height=0.1,
                               distance=0.3, disarmed=True)
    assert check(case, Flown({}, fine, fault.describe(), "aborted")) == []


def planted(f: Flown, result: str, faults: list, log: list[str]) -> Flown:
    """``f`` with its run's reports, log and mission result replaced."""
    loop = f.loop
    assert loop is not None
    fake = SimpleNamespace(faults=faults, log=log, phases=loop.phases, flight=loop.flight,
                           now=loop.now)
    return dataclasses.replace(f, result=result, loop=fake)  # type: ignore[arg-type]


def test_reaction_fails_planted_flights(flights, base_config: Config):
    """The reaction's judge is not blind (on the default suite's two flights): a report that
    blames another rotor, a mission that flew on, a touchdown logged in the air, a lost odom
    never reported nor landed on."""
    case = next(c for c in CASES if c.name == "rotor_dead_before_takeoff")
    f = flights(case)
    assert reaction(base_config, case, f) == []
    i = f.report.fault.index % 8 + 1
    t0, text = f.loop.faults[0]
    wrong = text.replace(f"rotor {f.report.fault.index} lost", f"rotor {i} lost")
    bad = reaction(base_config, case, planted(f, "completed", [(t0, wrong)], f.loop.log))
    assert len(bad) == 2 and "another rotor" in bad[0] and "mission result" in bad[1], bad
    case = next(c for c in CASES if c.name == "odom_loss_for_good")
    f = flights(case)
    assert reaction(base_config, case, f) == []
    t = f.report.fault.t
    lie = f"[{t:7.2f} s] flight_controller: failsafe landing: touched down (CoG 0.01 m up)"
    bad = reaction(base_config, case, planted(f, "completed", [], [lie]))
    assert len(bad) == 3, bad
    assert bad[0].startswith("log says") and "m up" in bad[0]
    assert "fault reports []" in bad[1] and "no touchdown detected (accelerometer" in bad[2]


BEAN = [0.7366993449438801, 1.080940606273179, 1.2241880006151231, -0.3639393187292964,
        1.2268343550992045, 1.081687097249336, 0.7328342756089642, 0.5639409461191953]


def _spinning(drift: float) -> SimpleNamespace:
    """A bean-form ring turning 3 rad about z over 6 s at 1 m, its CoG moving ``drift`` m in x,
    landed and disarmed (ground truth, joint_states, a fault line at 1 s)."""
    N = SimpleNamespace
    robot = RobotParams()
    c = RobotModel(robot).cog(np.array(BEAN))  # base-link axes
    rows = []
    for k in range(801):
        t = k * 0.01
        yaw = 0.5 * min(max(t - 1.0, 0.0), 6.0)
        z = 1.0 if t < 4.0 else max(0.0, 1.0 - 0.5 * (t - 4.0))
        cs, sn = math.cos(yaw), math.sin(yaw)
        cog = np.array([drift * min(max(t - 1.0, 0.0), 6.0) / 6.0, 0.0, z])
        base = cog - np.array([cs * c[0] - sn * c[1], sn * c[0] + cs * c[1], c[2]])
        q = N(x=0.0, y=0.0, z=math.sin(yaw / 2), w=math.cos(yaw / 2))
        vz = -0.5 if 4.0 <= t < 6.0 else 0.0
        rows.append((t, N(pose=N(pose=N(position=N(x=base[0], y=base[1], z=base[2]),
                                        orientation=q)),
                          twist=N(twist=N(linear=N(x=0.0, y=0.0, z=vz))))))
    series = {GROUND_TRUTH: rows, FAULT_EVENTS: [(1.0, N(data="fault: rotor 2 loss at 1.00 s "
                                                            "(gain 0.00)"))]}
    return N(series=series, robot=robot, joint_t=np.array([0.0]), q=np.array([BEAN]))


def test_the_distance_is_the_cogs_not_the_base_links_circling_it():
    """Spinning 3 rad about its CoG, the base link of the bean form moves ~1.5 m: the robot
    stayed; a CoG that drifts 0.6 m is 0.6 m from where the fault struck."""
    s = F.FaultSchedule.from_values({"fault_rotor_loss": [1.0, 2, 0.0]})
    (r,) = fault_reports(_spinning(0.0), s)
    assert r.seen and r.distance == pytest.approx(0.0, abs=1e-9)
    assert r.base_distance > 1.0, r.base_distance
    (r,) = fault_reports(_spinning(0.6), s)
    assert r.distance == pytest.approx(0.6, abs=1e-9)
