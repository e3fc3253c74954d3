"""halo_ros.tools.analysis on a synthetic bag with known errors (written with rosbags, no ROS).

The expected numbers come from closed forms or from a small independent forward kinematics in
this file (not from RobotModel): octagon CoG, guard-circle chords, closure residual.
"""

from __future__ import annotations

import contextlib
import functools
import io
import math
from pathlib import Path

import numpy as np
import pytest

from halo_ros.core.config import RobotParams
from halo_ros.tools import analysis
from halo_ros.tools.analysis import (
    FlightData,
    format_summary,
    load_flight,
    phase_table,
)
from halo_ros.tools.bags import BagWriter, QosSpec, jazzy_typestore

ROBOT = RobotParams()
L = ROBOT.link_length
OCT = np.full(8, 2 * math.pi / 8)
T0 = 1_700_000_000_000_000_000  # bag time origin, ns
DT_NS = 10_000_000  # 100 Hz
TARGET = np.array([1.0, 2.0, 1.0])
TARGET_YAW = 0.5
DELTA = 0.02  # peak joint perturbation in "transform", rad


# ------------------------------------------------------ independent little kinematics
def _links(q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Joint positions (9, 2) and link midpoints (8, 2) of the open chain, body frame."""
    heading = np.concatenate([[0.0], np.cumsum(q)])[:-1]
    steps = L * np.stack([np.cos(heading), np.sin(heading)], 1)
    joints = np.vstack([[0.0, 0.0], np.cumsum(steps, 0)])
    return joints, joints[:-1] + steps / 2


def _cog(q: np.ndarray) -> np.ndarray:
    return np.append(_links(q)[1].mean(0), 0.0)  # equal link masses at the midpoints


def _rot(roll: float, pitch: float, yaw: float) -> np.ndarray:
    cr, sr, cp, sp, cy, sy = (math.cos(roll), math.sin(roll), math.cos(pitch), math.sin(pitch),
                              math.cos(yaw), math.sin(yaw))
    Rz = np.array([[cy, -sy, 0], [sy, cy, 0], [0, 0, 1]])
    Ry = np.array([[cp, 0, sp], [0, 1, 0], [-sp, 0, cp]])
    Rx = np.array([[1, 0, 0], [0, cr, -sr], [0, sr, cr]])
    return Rz @ Ry @ Rx


def _quat(R: np.ndarray) -> np.ndarray:
    """[x, y, z, w] of a rotation matrix (w > 0 branch; fine for the small angles used)."""
    w = math.sqrt(max(0.0, 1 + np.trace(R))) / 2
    return np.array([(R[2, 1] - R[1, 2]) / (4 * w), (R[0, 2] - R[2, 0]) / (4 * w),
                     (R[1, 0] - R[0, 1]) / (4 * w), w])


# ----------------------------------------------------------------- the flight script
def _delta(t: float) -> float:
    return DELTA * max(0.0, 1 - abs(t - 4.0) / 2.0) if 2.0 <= t < 6.0 else 0.0


def _state(k: int) -> dict:
    """Everything at tick k (t = k / 100 s): form, CoG error, attitude error, thrusts."""
    t = k / 100
    q = OCT.copy()
    d = _delta(t)
    q[0] += d
    q[1] -= d
    if t < 2.0:  # takeoff: perfect tracking
        err, rpy = np.zeros(3), (0.0, 0.0, 0.0)
    elif t < 6.0:  # transform: constant offset and attitude error
        err, rpy = np.array([0.01, -0.02, 0.0]), (0.01, 0.0, 0.03)
    elif t < 7.0:  # hover_with_object, first second: 0.2 m altitude transient
        err, rpy = np.array([0.0, 0.0, 0.2]), (0.0, 0.0, 0.0)
    else:  # hover_with_object: 0.05 m x oscillation (period 2 s), 0.02 m z offset
        err, rpy = np.array([0.05 * math.sin(math.pi * t), 0.0, 0.02]), (0.0, -0.004, 0.0)
    Rd = _rot(0.0, 0.0, TARGET_YAW)
    R = Rd @ _rot(*rpy)
    base = TARGET + err - R @ _cog(q)
    thrust = np.full(8, 8.0 if t >= 1.0 else 0.0)  # 0 N while disarmed (t < 1): not counted
    if 8.0 <= t < 8.5:
        thrust[2] = 16.5
    if k == 900:
        thrust[4] = 16.5 - 1e-3  # close to the limit but not at it
    if k == 1000:
        thrust[5] = 1e-7  # within 1e-6 N of 0: saturated
    return {"t": t, "q": q, "base": base, "quat": _quat(R), "target_quat": _quat(Rd),
            "thrust": thrust}


N = 1600  # 16 s


#: Placeholder topic of the phase marks in :func:`_messages` (named when a bag is written).
PHASE = "<phase>"


@functools.cache
def _messages() -> tuple[tuple[str, int, bytes], ...]:
    """(topic, time ns, CDR) of the flight script, in write order; serialised once for every
    bag of the module."""
    ts = jazzy_typestore()
    T = ts.types

    def ser(msg, typ: str) -> bytes:
        return bytes(ts.serialize_cdr(msg, typ))

    def header(k: int):
        sec, nsec = divmod(T0 + k * DT_NS, 1_000_000_000)
        return T["std_msgs/msg/Header"](stamp=T["builtin_interfaces/msg/Time"](
            sec=sec, nanosec=nsec), frame_id="world")

    def pose(p, qt):
        return T["geometry_msgs/msg/Pose"](
            position=T["geometry_msgs/msg/Point"](x=p[0], y=p[1], z=p[2]),
            orientation=T["geometry_msgs/msg/Quaternion"](x=qt[0], y=qt[1], z=qt[2], w=qt[3]))

    zero_odom = _default(ts, "nav_msgs/msg/Odometry")
    out = []
    for k in range(N):
        s = _state(k)
        t_ns = T0 + k * DT_NS
        if k in (0, 200, 600):
            name = {0: "takeoff", 200: "transform", 600: "hover_with_object"}[k]
            out.append((PHASE, t_ns, ser(T["std_msgs/msg/String"](data=name),
                                         "std_msgs/msg/String")))
        if k in (0, 100):
            out.append(("/flight_controller/armed", t_ns, ser(T["std_msgs/msg/Bool"](
                data=k == 100), "std_msgs/msg/Bool")))
        if k % 10 == 0:
            out.append(("/target_pose", t_ns, ser(T["geometry_msgs/msg/PoseStamped"](
                header=header(k), pose=pose(TARGET, s["target_quat"])),
                "geometry_msgs/msg/PoseStamped")))
        out.append(("/joint_states", t_ns, ser(T["sensor_msgs/msg/JointState"](
            header=header(k), name=[f"joint{i}" for i in (2, 1, 3, 4, 5, 6, 7, 8)],
            position=s["q"][[1, 0, 2, 3, 4, 5, 6, 7]], velocity=np.zeros(0),
            effort=np.zeros(0)), "sensor_msgs/msg/JointState")))
        zero_odom.header = header(k)
        zero_odom.pose.pose = pose(s["base"], s["quat"])
        out.append(("/odom", t_ns, ser(zero_odom, "nav_msgs/msg/Odometry")))
        out.append(("/rotor_thrusts", t_ns, ser(T["std_msgs/msg/Float64MultiArray"](
            layout=T["std_msgs/msg/MultiArrayLayout"](dim=[], data_offset=0),
            data=s["thrust"]), "std_msgs/msg/Float64MultiArray")))
    return tuple(out)


def _write_bag(path: Path, phases: bool = True, phase_topic: str = "/mission/phase") -> None:
    q = QosSpec(history="unknown", depth=0)
    latched = QosSpec(durability="transient_local", history="unknown", depth=0)
    with BagWriter(path) as w:
        w.add_topic("/odom", "nav_msgs/msg/Odometry", [q])
        w.add_topic("/joint_states", "sensor_msgs/msg/JointState", [q])
        w.add_topic("/target_pose", "geometry_msgs/msg/PoseStamped", [q])
        w.add_topic("/rotor_thrusts", "std_msgs/msg/Float64MultiArray", [q])
        w.add_topic("/flight_controller/armed", "std_msgs/msg/Bool", [latched])
        w.add_topic(phase_topic, "std_msgs/msg/String", [q])
        for topic, t_ns, data in _messages():
            if topic != PHASE:
                w.write(topic, t_ns, data)
            elif phases:
                w.write(phase_topic, t_ns, data)


def _default(ts, typ: str):
    """A zero-valued rosbags message of ``typ`` (recursively)."""
    cls = ts.types[typ]
    _, fields = ts.fielddefs[typ]
    kwargs = {}
    for name, desc in fields:
        kind, rest = desc
        if kind.name == "NAME":
            kwargs[name] = _default(ts, rest)
        elif kind.name == "BASE":
            kwargs[name] = "" if rest[0] == "string" else (
                0.0 if rest[0].startswith("float") else 0)
        elif kind.name == "ARRAY":
            kwargs[name] = np.zeros(rest[1])
        else:
            kwargs[name] = []
    return cls(**kwargs)


@pytest.fixture(scope="module")
def bag(tmp_path_factory) -> Path:
    path = tmp_path_factory.mktemp("analysis") / "flight"
    _write_bag(path)
    return path


@pytest.fixture(scope="module")
def table(bag) -> list:
    return phase_table(load_flight(bag, ROBOT))


def _by_name(table, name):
    return next(r for r in table if r.name == name)


def test_phases_come_from_mission_phase_marks(table):
    assert [r.name for r in table] == ["takeoff", "transform", "hover_with_object"]
    assert [(r.start, r.end) for r in table] == [
        (0.0, pytest.approx(2.0)), (pytest.approx(2.0), pytest.approx(6.0)),
        (pytest.approx(6.0), pytest.approx(15.99))]
    assert [r.samples for r in table] == [200, 400, 1000]


def test_cog_position_and_attitude_errors(table):
    take, trans, hover = (_by_name(table, n) for n in ("takeoff", "transform",
                                                       "hover_with_object"))
    assert take.pos_err_max == pytest.approx(0.0, abs=1e-9)
    assert take.att_err_max_rpy == pytest.approx((0, 0, 0), abs=1e-9)
    assert trans.pos_err_max == pytest.approx(math.hypot(0.01, 0.02), abs=1e-9)
    assert trans.pos_err_rms == pytest.approx(math.hypot(0.01, 0.02), abs=1e-9)
    assert trans.pos_err_max_xyz == pytest.approx((0.01, 0.02, 0.0), abs=1e-9)
    assert trans.att_err_max_rpy == pytest.approx((0.01, 0.0, 0.03), abs=1e-9)
    assert trans.att_err_rms_rpy == pytest.approx((0.01, 0.0, 0.03), abs=1e-9)
    assert hover.pos_err_max == pytest.approx(0.2, abs=1e-9)
    assert hover.pos_err_max_xyz == pytest.approx((0.05, 0.0, 0.2), abs=1e-9)
    assert hover.att_err_max_rpy == pytest.approx((0.0, 0.004, 0.0), abs=1e-9)


def test_settle_time_drops_the_transient(bag):
    hover = _by_name(phase_table(load_flight(bag, ROBOT), settle=1.0), "hover_with_object")
    assert hover.samples == 900
    assert hover.pos_err_max_xyz == pytest.approx((0.05, 0.0, 0.02), abs=1e-9)
    assert hover.pos_err_max == pytest.approx(math.hypot(0.05, 0.02), abs=1e-9)
    # 4.5 periods of sin^2 average exactly 1/2
    assert hover.pos_err_rms == pytest.approx(math.sqrt(0.05**2 / 2 + 0.02**2), rel=1e-9)
    assert hover.pos_err_rms_xyz == pytest.approx((0.05 / math.sqrt(2), 0.0, 0.02), rel=1e-9)


def test_ring_closure_and_circle_distance(table):
    take, trans = _by_name(table, "takeoff"), _by_name(table, "transform")
    assert take.closure_err_max == pytest.approx(0.0, abs=1e-12)
    assert take.closure_heading_err_max == pytest.approx(0.0, abs=1e-12)
    q = OCT.copy()
    q[0] += DELTA
    q[1] -= DELTA
    end = _links(q)[0][-1]
    assert trans.closure_err_max == pytest.approx(float(np.hypot(*end)), rel=1e-9)
    assert trans.closure_err_max > 1e-3  # the perturbation really opens the ring
    assert trans.closure_heading_err_max == pytest.approx(0.0, abs=1e-12)  # sum q unchanged
    # octagon: rotors on the inscribed circle; nearest non-neighbours 3 links apart
    r_in = L / 2 / math.tan(math.pi / 8)
    gap = 2 * r_in * math.sin(3 * math.pi / 8) - 2 * ROBOT.guard_radius
    assert take.min_circle_distance == pytest.approx(gap, rel=1e-9)
    _, mids = _links(q)
    pairs = [(i, j) for i in range(8) for j in range(i + 1, 8) if min(j - i, 8 - j + i) > 2]
    worst = min(np.linalg.norm(mids[i] - mids[j]) for i, j in pairs) - 2 * ROBOT.guard_radius
    assert trans.min_circle_distance == pytest.approx(min(gap, worst), rel=1e-9)


def test_thrust_saturation_time(table):
    take, trans, hover = (_by_name(table, n) for n in ("takeoff", "transform",
                                                       "hover_with_object"))
    assert take.saturation_time == 0.0  # 0 N before t = 1 s but disarmed
    assert trans.saturation_time == 0.0
    assert hover.saturation_time == pytest.approx(0.51, abs=1e-9)  # 50 + 1 samples of 10 ms
    assert hover.saturation_fraction == pytest.approx(0.51 / 9.99, rel=1e-6)


def test_an_older_bag_with_demo_phase_marks_has_the_same_phases(tmp_path, table):
    path = tmp_path / "legacy"
    _write_bag(path, phase_topic="/demo/phase")
    assert [(r.name, r.samples) for r in phase_table(load_flight(path, ROBOT))] == \
        [(r.name, r.samples) for r in table]


def test_no_phase_marks_is_one_phase(tmp_path):
    path = tmp_path / "nophase"
    _write_bag(path, phases=False)
    (row,) = phase_table(load_flight(path, ROBOT))
    assert row.name == "flight" and row.samples == N
    assert row.pos_err_max == pytest.approx(0.2, abs=1e-9)
    assert row.saturation_time == pytest.approx(0.51, abs=1e-9)


def test_arrays_give_the_same_table_as_the_bag(bag, table):
    """The demo can hand arrays over directly."""
    states = [_state(k) for k in range(N)]
    t = np.arange(N) / 100
    data = FlightData(
        robot=ROBOT, odom_t=t, base_pos=[s["base"] for s in states],
        base_quat=[s["quat"] for s in states], joint_t=t, q=[s["q"] for s in states],
        target_t=t[::10], target_pos=[TARGET] * (N // 10),
        target_quat=[states[k]["target_quat"] for k in range(0, N, 10)],
        thrust_t=t, thrusts=[s["thrust"] for s in states], armed_t=[0.0, 1.0],
        armed=[False, True], phase_marks=[(0.0, "takeoff"), (2.0, "transform"),
                                          (6.0, "hover_with_object")])
    direct = phase_table(data)
    for a, b in zip(direct, table, strict=True):
        assert a.name == b.name and a.samples == b.samples
        assert a.pos_err_max == pytest.approx(b.pos_err_max, abs=1e-9)
        assert a.att_err_max_rpy == pytest.approx(b.att_err_max_rpy, abs=1e-9)
        assert a.saturation_time == pytest.approx(b.saturation_time, abs=1e-9)


def test_summary_fits_one_screen(table):
    text = format_summary(table)
    lines = text.splitlines()
    assert len(lines) <= 24 and max(len(s) for s in lines) <= 100
    hover = next(s for s in lines if s.startswith("hover_with_object"))
    fields = hover.split()
    assert fields[1] == "10.0"  # duration, s
    assert fields[2] == "20.00"  # max position error, cm
    assert fields[-1] == "0.51"  # saturation time, s
    trans = next(s for s in lines if s.startswith("transform")).split()
    assert trans[4:7] == ["0.57", "0.00", "1.72"]  # roll, pitch, yaw max, deg


@pytest.fixture(scope="module")
def cli_run(bag, tmp_path_factory) -> tuple[int, str, Path]:
    """``halo_analyze BAG -o DIR --settle 1`` once (its plots are drawn by :func:`plot_flight`):
    (exit code, stdout, plot folder)."""
    out = tmp_path_factory.mktemp("cli") / "plots"
    with contextlib.redirect_stdout(io.StringIO()) as text:
        code = analysis.main([str(bag), "-o", str(out), "--settle", "1"])
    return code, text.getvalue(), out


def test_plots_are_written(cli_run):
    """plot_flight's figures, in order (the CLI prints the paths plot_flight returned); this
    bag has no payload estimate, so no payload.png."""
    _, text, out = cli_run
    paths = [Path(ln.split(" ", 1)[1]) for ln in text.splitlines() if ln.startswith("wrote ")]
    assert paths == [out / n for n in ("flight.png", "hover_object.png", "thrusts.png",
                                       "top_view.png", "form_metrics.png",
                                       "thrust_fraction.png")]
    for p in paths:
        assert p.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and p.stat().st_size > 10_000


def test_cli_prints_the_table_and_writes_plots(cli_run):
    code, text, out = cli_run
    assert code == 0
    assert "hover_with_object" in text and "wrote" in text
    assert (out / "flight.png").is_file()


def test_cli_errors_are_one_line(tmp_path, capsys):
    assert analysis.main([str(tmp_path / "missing")]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "no such bag" in err[0]
    empty = tmp_path / "empty"
    with BagWriter(empty) as w:
        w.add_topic("/mission/phase", "std_msgs/msg/String")
    assert analysis.main([str(empty), "--no-plots"]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "no /odom or /joint_states" in err[0]


def _robot(n: int) -> RobotParams:
    signs = [1, -1] * (n // 2)
    return RobotParams(n_links=n, tilt_signs=signs, spin_dirs=signs,
                       gripper_links=list(range(1, n + 1)), gripper_offsets=[0.6] * n)


def test_a_bag_of_another_robot_is_refused_in_one_line(bag, tmp_path, capsys):
    """HALO's 8-link bag read as a 6- or a 10-link robot's (and so another robot's bag read as
    HALO's). Without the refusal a 10-link robot's joint1 .. joint8 are taken as HALO's form and
    its figures printed (a 370 mm "ring gap"), exit 0; a 6-link robot's are dropped, exit 0 with
    an empty table. Refused, one line, exit 1."""
    cases = ((6, "joint 'joint7' beyond joint6"), (10, "missing joints: joint9, joint10"))
    for n, first in cases:
        with pytest.raises(analysis.AnalysisError,
                           match=rf"1600 of 1600 joint_states do not fit {n} joints "
                                 rf"\(first: {first}\): the bag is not of the robot"):
            load_flight(bag, _robot(n))
    ts = jazzy_typestore()
    js = "sensor_msgs/msg/JointState"
    thr = "std_msgs/msg/Float64MultiArray"
    other = tmp_path / "other"
    with BagWriter(other) as w:
        w.add_topic("/joint_states", js)
        w.add_topic("/rotor_thrusts", thr)
        for k in range(3):
            w.write("/joint_states", T0 + k * DT_NS, bytes(ts.serialize_cdr(ts.types[js](
                header=_default(ts, "std_msgs/msg/Header"), name=list("abcdefgh"),
                position=OCT, velocity=np.zeros(0), effort=np.zeros(0)), js)))
    with pytest.raises(analysis.AnalysisError, match=r"3 of 3 joint_states .* missing joints"):
        load_flight(other)  # named, but not joint1 .. joint8: not taken in order
    capsys.readouterr()
    assert analysis.main([str(other), "--no-plots"]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "not of the robot in halo.yaml (8 links" in err[0]
    thrusts = tmp_path / "thrusts"
    with BagWriter(thrusts) as w:
        w.add_topic("/rotor_thrusts", thr)
        for k, size in enumerate((8, 6, 6)):
            w.write("/rotor_thrusts", T0 + k * DT_NS, bytes(ts.serialize_cdr(ts.types[thr](
                layout=_default(ts, "std_msgs/msg/MultiArrayLayout"),
                data=np.full(size, 5.0)), thr)))
    with pytest.raises(analysis.AnalysisError, match="2 of 3 rotor_thrusts have 6 values, not 8"):
        load_flight(thrusts)
    assert load_flight(bag).q.shape == (1600, 8)


def _per_sample_cog_error(data: FlightData, model, shift: int = 0) -> np.ndarray:
    """CoG - target at each odom sample with a joint state and a target, the CoG of each
    sample's own latest joint state (``shift``: of a later one, the planted mistake)."""
    iq = np.searchsorted(data.joint_t, data.odom_t, side="right") - 1
    it = np.searchsorted(data.target_t, data.odom_t, side="right") - 1
    ok = (iq >= 0) & (it >= 0)
    rows = np.minimum(iq[ok] + shift, data.q.shape[0] - 1)
    cogs = np.array([model.cog(data.q[k]) for k in rows]).reshape(-1, 3)
    R = analysis.quat_to_matrix(data.base_quat[ok])
    return data.base_pos[ok] + np.einsum("nij,nj->ni", R, cogs) - data.target_pos[it[ok]]


def test_cog_error_of_each_distinct_form_is_the_per_sample_one_bit_for_bit():
    """error_series computes the CoG once per distinct form of all the joint samples: its
    position errors and its per-joint-sample CoG are bit for bit the ones of every sample's
    own form (random flight, forms held over several samples, odom before the first joint
    state and the first target); the CoG of the next joint sample (planted) differs."""
    from halo_ros.core.model import RobotModel

    rng = np.random.default_rng(11)
    model = RobotModel(ROBOT)
    holds = np.repeat(OCT + rng.normal(0.0, 0.05, (40, 8)), rng.integers(1, 9, 40), axis=0)
    m = holds.shape[0]
    joint_t = np.sort(rng.uniform(0.5, 10.0, m))
    odom_t = np.sort(rng.uniform(0.0, 10.0, 3 * m))
    quat = rng.normal(size=(odom_t.size, 4))
    tq = rng.normal(size=(20, 4))
    data = FlightData(robot=ROBOT, odom_t=odom_t, base_pos=rng.normal(size=(odom_t.size, 3)),
                      base_quat=quat, joint_t=joint_t, q=holds,
                      target_t=np.sort(rng.uniform(1.0, 10.0, 20)),
                      target_pos=rng.normal(size=(20, 3)), target_quat=tq)
    s = analysis.error_series(data)
    want = _per_sample_cog_error(data, model)
    assert s.pos_err.shape == want.shape and want.shape[0] > 0
    assert np.array_equal(s.pos_err.view(np.uint64), want.view(np.uint64))
    per_joint = np.array([model.cog(q) for q in holds])
    assert np.array_equal(s.cog.view(np.uint64), per_joint.view(np.uint64))
    assert not np.array_equal(s.pos_err, _per_sample_cog_error(data, model, shift=1))


@pytest.mark.parametrize("topic", ["/odom", "/joint_states", "/target_pose",
                                   "/flight_controller/armed", "/rotor_thrusts"])
def test_an_analysed_topic_of_another_type_is_refused_in_one_line(tmp_path, capsys, topic):
    """A bag whose /odom (or another analysed topic) holds std_msgs/String: each would end in
    an AttributeError traceback (or, for the arm state, a String read as armed); refused
    naming the topic and both types, exit 1."""
    ts = jazzy_typestore()
    s = "std_msgs/msg/String"
    path = tmp_path / "bag"
    with BagWriter(path) as w:
        w.add_topic(topic, s)
        for k in range(3):
            w.write(topic, T0 + k * DT_NS, bytes(ts.serialize_cdr(ts.types[s](data="1"), s)))
    expected = analysis.EXPECTED_TYPES[topic.lstrip("/")]
    with pytest.raises(analysis.AnalysisError,
                       match=rf"{topic} is a {s}, not a {expected}"):
        load_flight(path)
    capsys.readouterr()
    assert analysis.main([str(path), "--no-plots"]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith(f"halo_analyze: error: {path}: {topic} is a")


def test_an_unwritable_plot_folder_is_one_line(bag, tmp_path, capsys):
    """-o under a regular file (no folder can be made there, even as root): one line, exit 1,
    for one bag and for --compare."""
    blocker = tmp_path / "file"
    blocker.write_text("x")
    for argv in ([str(bag), "-o", str(blocker / "plots")],
                 ["--compare", str(bag), str(bag), "-o", str(blocker / "cmp")]):
        capsys.readouterr()
        assert analysis.main(argv) == 1
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and err[0].startswith("halo_analyze: error: cannot write"), err
        assert str(blocker) in err[0]


@pytest.mark.parametrize("args, message", [
    (["--settle", "nan"], "--settle must be a finite number >= 0 s, got nan"),
    (["--settle", "-1"], "--settle must be a finite number >= 0 s, got -1.0"),
    (["--settle", "inf"], "--settle must be a finite number >= 0 s, got inf"),
    (["--hover-pattern", "("], "--hover-pattern is not a regular expression"),
])
def test_cli_refuses_a_bad_settle_or_pattern(bag, tmp_path, capsys, args, message):
    """--settle nan dropped every sample, a negative one took samples of the phase before
    into each phase's figures (exit 0 either way); a hover pattern that is not a regex was an
    re.error traceback after the table. A usage error, exit 2."""
    with pytest.raises(SystemExit) as stop:
        analysis.main([str(bag), "-o", str(tmp_path / "plots"), *args])
    assert stop.value.code == 2
    assert message in capsys.readouterr().err
