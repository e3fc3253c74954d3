"""The flight pack: the monitor's filter and thresholds, the flight core's rules (arming
refused on a low pack, a failsafe landing on a critical one), the bridge's ``battery`` from ESC
telemetry through real serial frames, and a lock-step flight on a pack that runs down."""

from __future__ import annotations

import math

import numpy as np
import pytest
from test_adversarial import hover_flight

from halo_ros.core.battery import (
    BATTERY_TIMEOUT,
    CRITICAL,
    GOOD,
    LOW,
    MISMATCH,
    OFF,
    UNKNOWN,
    BatteryMonitor,
)
from halo_ros.core.config import ConfigError, RobotParams, load_config
from halo_ros.core.flight_core import FlightCore, FlightParams
from halo_ros.core.interface_spec import BATTERY_LOW, fault_kind
from halo_ros.core.model import RobotModel
from halo_ros.core.params import build
from halo_ros.hardware.bridge import BatteryOut, BridgeCore, BridgeParams
from halo_ros.hardware.protocols.messages import EscTelemetry
from halo_ros.hardware.protocols.serialframe import SerialCodec

ROBOT = RobotParams()
Q0 = RobotModel(ROBOT).regular_polygon()
LEVEL = np.array([0.0, 0.0, 0.0, 1.0])
DT = 1.0 / 200.0


def monitor(**kw) -> BatteryMonitor:
    args = {"cells": 6, "warn_cell": 3.5, "land_cell": 3.3, "filter_time": 2.0, **kw}
    return BatteryMonitor(**args)


def feed(m: BatteryMonitor, volts, t0: float, t1: float, rate: float = 10.0) -> float:
    """Samples of ``volts`` (V or a function of t) at ``rate`` Hz over [t0, t1); returns t1."""
    for k in range(round((t1 - t0) * rate)):
        t = t0 + k / rate
        m.sample(t, volts(t) if callable(volts) else volts)
    return t1


def test_the_filter_follows_a_step_with_its_time_constant_and_the_thresholds_are_per_cell():
    m = monitor()
    assert (m.warn_voltage, m.land_voltage) == pytest.approx((21.0, 19.8))
    t = feed(m, 24.0, 0.0, 5.0)
    assert m.state(t) == GOOD and m.voltage == pytest.approx(24.0)
    feed(m, 20.5, t, t + 2.0)  # the step at 4.95 s (between two samples), 20 samples of it
    assert m.voltage == pytest.approx(20.5 + 3.5 * math.exp(-2.0 / 2.0), abs=1e-9)
    assert m.state(t + 2.0) == GOOD          # 21.79 V: not yet low
    feed(m, 20.5, t + 2.1, t + 10.0)
    assert m.state(t + 10.0) == LOW          # 20.5 V < 21.0 V
    feed(m, 19.0, t + 10.0, t + 20.0)
    assert m.state(t + 20.0) == CRITICAL     # 19.0 V < 19.8 V


def test_a_short_load_sag_does_not_count_a_long_one_does():
    m = monitor()
    t = feed(m, 22.0, 0.0, 5.0)
    t = feed(m, 18.0, t, t + 0.5)            # 0.5 s at 18 V (a take-off burst)
    assert m.voltage > 21.0 and m.state(t) == GOOD
    m2 = monitor()
    t = feed(m2, 22.0, 0.0, 5.0)
    t = feed(m2, 18.0, t, t + 3.0)
    assert m2.state(t) == CRITICAL
    m3 = monitor(filter_time=0.0)            # 0: the newest sample
    t = feed(m3, 22.0, 0.0, 1.0)
    m3.sample(t, 19.0)
    assert m3.voltage == 19.0 and m3.state(t) == CRITICAL


def test_unmeasured_samples_are_counted_and_ignored_and_silence_is_unknown():
    m = monitor()
    assert m.state(0.0) == UNKNOWN
    for v in (math.nan, 0.0, -3.0, math.inf):
        m.sample(0.1, v)
    assert m.unmeasured == 4 and m.state(0.1) == UNKNOWN
    t = feed(m, 24.0, 1.0, 2.0)
    assert m.state(t) == GOOD
    assert m.state(t - 0.1 + BATTERY_TIMEOUT) == GOOD
    assert m.state(t - 0.1 + BATTERY_TIMEOUT + 0.01) == UNKNOWN
    assert monitor(cells=0).state(0.0) == OFF


def core(**values) -> FlightCore:
    return FlightCore(ROBOT, build(FlightParams, {"rate_hz": 200.0, **values},
                                  "flight_controller"))


def fresh(c: FlightCore, t: float, volts: float | None = None) -> None:
    c.odom(t, [0, 0, 1], LEVEL, [0, 0, 0], [0, 0, 0])
    c.joints(t, Q0)
    if volts is not None:
        c.battery_voltage(t, volts)


def test_arming_is_refused_on_a_low_pack_and_allowed_without_battery_samples():
    c = core()
    for k in range(20):
        fresh(c, k * 0.1, 20.9)               # 3.48 V a cell < 3.5
    ok, msg = c.arm(2.0, True)
    assert not ok
    assert msg == ("refused: battery at 20.900 V (3.48 V a cell over 6), below "
                   "battery_warn_cell 3.50 V: charge or change the pack")
    c2 = core()
    fresh(c2, 0.0)
    assert c2.arm(0.0, True) == (True, "armed")   # no samples: not refused
    assert c2.diagnostics(0.0)[-1].message == UNKNOWN
    c3 = core()
    for k in range(20):
        fresh(c3, k * 0.1, 21.1)
    assert c3.arm(2.0, True)[0]


def test_a_pack_with_more_cells_than_configured_refuses_arming():
    """A full 6S pack (25.2 V) on a robot configured for 4 cells (6.30 V a cell): the warning
    at 14 V would never come; arming is refused naming robot.battery_cells."""
    c = FlightCore(RobotParams(battery_cells=4), build(FlightParams, {"rate_hz": 200.0},
                                                       "flight_controller"))
    for k in range(20):
        fresh(c, k * 0.1, 25.2)
    ok, msg = c.arm(2.0, True)
    assert not ok
    assert msg == ("refused: battery at 25.200 V (6.30 V a cell over 4), above 4.45 V a cell: "
                   "the pack has more cells than robot.battery_cells says")
    assert c.diagnostics(2.0)[-1].message == MISMATCH
    m = monitor()
    feed(m, 6 * 4.35, 0.0, 1.0)      # a full LiHV 6S pack: plausible
    assert m.state(1.0) == GOOD


def test_a_critical_pack_in_flight_lands_once_a_low_one_is_said_once():
    """Armed at 22 V, the pack falls to 19.5 V at 10 Hz: one "battery low" event when the
    filtered voltage passes 21.0 V, one battery_low report and the failsafe landing in the
    first cycle it passes 19.8 V, nothing more."""
    c = core()
    volts = [22.0] * 20 + [19.5] * 100
    fresh(c, 0.0, volts[0])
    assert c.arm(0.0, True)[0]
    events, faults, modes, filtered = [], [], [], []
    for k in range(1, 12 * 200):
        t = k * DT
        fresh(c, t)
        if k % 20 == 0 and k // 20 < len(volts):
            c.battery_voltage(t, volts[k // 20])
        st = c.step(t)
        events += [(t, e) for e in st.events if e.startswith("battery low")]
        faults += [(t, f) for f in st.faults]
        modes.append(st.mode)
        filtered.append((t, c.battery.voltage))
    assert len(events) == 1 and [fault_kind(f) for _, f in faults] == [BATTERY_LOW]
    t_low = next(t for t, v in filtered if v < 21.0)
    t_crit = next(t for t, v in filtered if v < 19.8)
    assert events[0][0] == t_low and faults[0][0] == t_crit
    assert faults[0][1].startswith("battery_low: failsafe land: battery critical at 19.7")
    assert modes[round(t_crit / DT)] == "land"
    assert c.diagnostics(t)[-1].level == 2  # ERROR


def test_the_thresholds_must_leave_room_between_them():
    with pytest.raises(ConfigError, match="battery_land_cell 3.5 V must be below "
                                          "battery_warn_cell 3.5 V"):
        build(FlightParams, {"battery_land_cell": 3.5, "battery_warn_cell": 3.5},
              "flight_controller")


def test_the_bridge_gives_the_mean_measured_voltage_and_the_summed_current_from_serial_frames():
    """ESC telemetry through real COBS frames: the pack is the mean of the ESCs that measure
    (finite, > 0 V), the current their sum; no ESC measuring: NaN."""
    tx, rx = SerialCodec(clock=lambda: 0.0), SerialCodec(clock=lambda: 0.0)
    bridge = BridgeCore(BridgeParams(), 0.0, robot=ROBOT)
    volts = (24.1, 24.3, math.nan, 0.0, 24.2, 24.0, 24.4, 24.2)
    amps = (9.0, 9.5, 9.1, 8.9, math.nan, 9.2, 9.0, 9.3)
    frames = tx.encode(EscTelemetry(1000, (5000.0,) * 8, volts, amps))
    (msg,) = rx.decode(frames)
    out, replies = bridge.on_message(msg, 0.5)
    assert isinstance(out, BatteryOut) and replies == []
    assert out.voltage == pytest.approx(24.2, abs=1e-5)   # (float32 on the wire)
    assert out.current == pytest.approx(64.0, abs=1e-5)
    assert out.received == 0.5
    (msg,) = rx.decode(tx.encode(EscTelemetry(2000, (0.0,) * 8, (0.0,) * 8, (math.nan,) * 8)))
    out, _ = bridge.on_message(msg, 0.6)
    assert math.isnan(out.voltage) and math.isnan(out.current)


@pytest.fixture(scope="module")
def config():
    return load_config()


def test_a_pack_that_runs_down_in_the_hover_lands_the_robot_softly(config):
    """The transformation mission on a 1 Ah pack at 45 % (21.2 V at rest, above the 21.0 V
    warning: it arms). Under the hover's current it is low, then critical: one battery_low
    report, the failsafe landing at <= 0.6 m/s and level, disarmed; the mission aborts."""
    loop, track = hover_flight(config, {"battery_charge": 0.45, "battery_capacity": 1.0})
    loop.advance(25.0, start_at=1.0)
    reports = [(t, r) for t, r in loop.faults]
    assert [fault_kind(r) for _, r in reports] == [BATTERY_LOW], reports
    t_fs = reports[0][0]
    up = [x for x in track if x[0] >= t_fs]
    assert up[0][1] > 0.5  # it was flying
    down = next(k for k, x in enumerate(up) if x[1] <= 0.01)
    assert min(x[2] for x in up[:down + 1]) >= -0.6
    assert max(tilt for *_, tilt in up) <= math.radians(5.0)
    assert not loop.armed
    assert any("battery low" in line for line in loop.log)


def test_a_clock_that_goes_back_restarts_the_filter_on_the_new_samples():
    """A simulation restarted at 0 s after 100 s on an empty pack (18 V on 6S), with a full
    pack: the new samples are received "before" the newest one. The filter starts again on
    them (a full pack, arming allowed) instead of holding the old value until the clock
    passes 100 s; without a new sample the old one is not fresh."""
    m = monitor()
    t = feed(m, 18.0, 90.0, 100.0)
    assert m.state(t) == CRITICAL
    assert m.state(1.0) == UNKNOWN          # the newest sample is from "the future"
    feed(m, 25.0, 0.0, 1.0)
    assert m.voltage == pytest.approx(25.0) and m.state(1.0) == GOOD


def test_one_absurd_sample_neither_blinds_the_monitor_nor_lands_the_robot():
    """A finite positive glitch of the ESC telemetry at 10 Hz: one 1e30 V sample on a 6S pack
    that then sits at 19.0 V (critical) must not hide it (critical within 5 s, as without the
    glitch), and one 0.5 V sample on a pack at 20.4 V (3.40 V a cell: low, not critical) must
    not make it critical: a sample moves the filter by at most CELL_STEP a cell times its
    weight."""
    clean, glitch = monitor(), monitor()
    for m in (clean, glitch):
        feed(m, 22.0, 0.0, 5.0)
    glitch.sample(5.0, 1e30)
    for m in (clean, glitch):
        t = feed(m, 19.0, 5.1, 10.0)
    assert clean.state(t) == CRITICAL and glitch.state(t) == CRITICAL
    low = monitor()
    t = feed(low, 20.4, 0.0, 5.0)
    low.sample(t, 0.5)
    assert low.state(t) == LOW and low.voltage > 20.0
    assert feed(low, 20.4, t + 0.1, t + 5.0) and low.state(t + 5.0) == LOW


def test_after_a_silence_one_sample_weighs_as_one_sample_of_the_stream():
    """The telemetry (10 Hz) stops for 10 s on a pack at 20.4 V (low) and comes back with one
    sagged sample at 19.0 V (a climb) before 20.4 V again: that sample weighs as one 0.1 s
    sample, not as 10 s of the stream (it made the pack critical at once); a pack that comes
    back really critical is judged so within the filter's time."""
    m = monitor()
    t = feed(m, 20.4, 0.0, 5.0)
    assert m.state(t + 10.0) == UNKNOWN
    m.sample(t + 10.0, 19.0)
    assert m.state(t + 10.0) == LOW and m.voltage == pytest.approx(
        20.4 - 1.4 * (1.0 - math.exp(-0.1 / 2.0)), abs=1e-6)
    back = monitor()
    t = feed(back, 20.4, 0.0, 5.0)
    t = feed(back, 19.0, t + 10.0, t + 15.0)
    assert back.state(t) == CRITICAL


def test_a_second_publisher_of_a_fuller_pack_does_not_hide_a_critical_one():
    """In flight the bridge's pack falls to 19.0 V (critical) while a stale replay publishes
    a full 24.0 V pack on ``battery`` too, both at 10 Hz: one filter over both settled at
    21.5 V (ok, no landing). Each publisher has its own; the lowest fresh one is judged: one
    battery_low report, one event line naming the second publisher, its samples counted."""
    c = core()
    fresh(c, 0.0)
    c.battery_voltage(0.0, 22.0, "bridge")
    assert c.arm(0.0, True)[0]
    faults, lines = [], []
    for k in range(1, 10 * 200):
        t = k * DT
        fresh(c, t)
        if k % 20 == 0:
            c.battery_voltage(t, 22.0 if t < 2.0 else 19.0, "bridge")
        if k % 20 == 10:
            c.battery_voltage(t, 24.0, "replay")
        st = c.step(t)
        faults += st.faults
        lines += [e for e in st.events if "publishers" in e]
    assert [fault_kind(f) for f in faults] == [BATTERY_LOW]
    assert lines == [("battery from 2 publishers (another: replay): each filtered, the lowest "
                      "fresh one judged; their samples counted in diagnostics")]
    d = c.diagnostics(t)[-1].values
    assert d["publishers"] == 2 and d["other_publisher_samples"] == 100
    assert c.judged_battery(t) is c.battery


def test_a_sample_not_taken_as_it_came_is_counted_and_said_in_one_line_per_5_s():
    """NaN, a negative and 1e30 V on ``battery`` (10 Hz for 4 s, then good samples): NaN and
    negative voltages are ignored, 1e30 V filtered as CELL_STEP a cell away; each kind said in
    one event line at most every 5 s with its count, counted in the battery diagnostics."""
    c = core()
    lines = []
    c.battery_voltage(0.0, 22.0)
    for k in range(1, 40):
        c.battery_voltage(k * 0.1, (math.nan, -5.0, 1e30)[k % 3])
        lines += c.step(k * 0.1).events
    said = [e for e in lines if e.startswith("battery: voltage")]
    assert said == [
        ("battery: voltage -5 V is not a measurement (not finite or not positive): ignored, "
         "1 so far (diagnostics: unmeasured)"),
        ("battery: voltage 1e+30 V is more than 1 V a cell from the filtered 22.000 V: "
         "filtered as that far, 1 so far (diagnostics: clipped)")]
    d = c.diagnostics(3.9)[-1].values
    assert (d["unmeasured"], d["clipped"]) == (26, 13)


def test_a_healthy_pack_in_a_hard_climb_is_judged_with_its_sag_added_back():
    """The simulated propulsion (0.01 ohm, 25 A a rotor at full thrust, current ~
    thrust^1.5): a 6S pack at 45 % (21.24 V at rest: it arms) carrying 2 kg hovers at
    20.18 V and climbs at 90 % thrust at 19.53 V. On the voltage alone it is critical 1.7 s
    into the climb (a landing with 20 % of its charge above the landing's); with
    battery_resistance 0.01 ohm it stays ok through 10 s of it, and at rest it is the
    same."""
    ocv, amps_hover, amps_climb = 21.24, 106.1, 170.8

    def climb(resistance: float) -> tuple[str, float | None]:
        m, t = monitor(resistance=resistance), 0.0
        for _ in range(50):     # 5 s of hover
            m.sample(t, ocv - 0.01 * amps_hover, amps_hover)
            t += 0.1
        for k in range(100):
            t += 0.1
            m.sample(t, ocv - 0.01 * amps_climb, amps_climb)
            if m.state(t) == CRITICAL:
                return CRITICAL, (k + 1) * 0.1
        return m.state(t), None

    assert climb(0.0) == (CRITICAL, pytest.approx(1.7))
    assert climb(0.01) == (GOOD, None)
    rest = monitor(resistance=0.01)
    feed(rest, ocv, 0.0, 1.0)
    assert rest.voltage == pytest.approx(ocv)


def test_a_filter_started_on_an_absurd_sample_starts_again_on_the_next_one():
    """The very first sample is a 1e30 V glitch, then the pack reads 22 V: a filtered voltage
    above twice CELL_MAX a cell is no pack of these cells (the filter started on a glitch):
    it starts again on the next sample (ok at once; it said "mismatch" for about 130 s, and for
    good with the CELL_STEP clip). A pack of 6 cells on a robot set for 2 still reads as a
    mismatch."""
    m = monitor()
    m.sample(0.0, 1e30)
    assert m.state(0.0) == MISMATCH
    t = feed(m, 22.0, 0.1, 1.0)
    assert m.state(t) == GOOD and m.voltage == pytest.approx(22.0)
    two = monitor(cells=2)
    t = feed(two, 25.2, 0.0, 1.0)
    assert two.state(t) == MISMATCH and two.voltage == pytest.approx(25.2)
