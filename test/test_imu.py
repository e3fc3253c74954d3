"""The board IMU from the plant to the bridge core: the model against analytic cases, both
codecs, the bridge's checks and stamps, emulator -> bridge at 400 Hz over memory and a pty.

(The node publishing ``imu`` over DDS is one smoke test in test_bridge_node.py.)
"""

from __future__ import annotations

import math
import struct

import numpy as np
import pytest

from halo_ros.core.config import ConfigError, RobotParams, load_config
from halo_ros.core.rotation import quat_from_euler, quat_to_matrix
from halo_ros.hardware.bridge import BoardClock, BridgeCore, ImuOut
from halo_ros.hardware.protocols import serialframe as sf
from halo_ros.hardware.protocols.base import CodecStats
from halo_ros.hardware.protocols.mavlink import MavlinkCodec
from halo_ros.hardware.protocols.messages import (
    FLAG_ESC_ARMED,
    ROLE_BOARD,
    Heartbeat,
    ImuSample,
)
from halo_ros.hardware.transport import PtyLink, TransportSettings, open_transport
from halo_ros.sim.emulator import BoardEmulator, EmulatorParams, LockstepLink, board_settings
from halo_ros.sim.imu import ImuConfig, ImuModel, specific_force
from halo_ros.sim.plant import PlantConfig
from halo_ros.sim.world import SimWorld, WorldConfig, world_from_config

G = RobotParams().gravity
QUIET = {"gyro_noise": 0.0, "accel_noise": 0.0, "latency": 0.0}


def world(imu: ImuConfig | None = None, ground: bool = True, **plant) -> SimWorld:
    """A world without thrust noise (the truth is then exact) and the given IMU."""
    pc = PlantConfig(thrust_noise_rel=0.0, thrust_noise_abs=0.0, ground=ground, **plant)
    return SimWorld(config=WorldConfig(plant=pc, imu=imu or ImuConfig(**QUIET)))


# ---------------------------------------------------------------------------- the model
def test_specific_force_analytic_cases():
    I3, zero = np.eye(3), np.zeros(3)
    # at rest, level: +g up; tilted 30 deg about x: g along the body's view of world up
    assert np.allclose(specific_force(I3, zero, zero, zero, np.array([0.3, 0.1, 0.0]), G),
                       [0.0, 0.0, G])
    R = quat_to_matrix(quat_from_euler(math.radians(30.0), 0.0, 0.0))
    f = specific_force(R, zero, zero, zero, zero, G)
    assert np.allclose(f, [0.0, G * math.sin(math.radians(30.0)), G * math.cos(math.radians(30))])
    # free fall: nothing
    assert np.allclose(specific_force(R, np.array([0, 0, -G]), zero, zero, zero, G), 0.0)
    # spin about z at 2 rad/s, point 0.5 m ahead of the CoG: centripetal 2^2 * 0.5 toward it
    w, r = np.array([0.0, 0.0, 2.0]), np.array([0.5, 0.0, 0.0])
    assert np.allclose(specific_force(I3, np.array([0, 0, -G]), w, zero, r, G), [-2.0, 0, 0])
    # angular acceleration 3 rad/s^2 about z at that point: tangential 1.5 m/s^2 along y
    assert np.allclose(specific_force(I3, np.array([0, 0, -G]), zero, np.array([0, 0, 3.0]), r,
                                      G), [0.0, 1.5, 0.0])


def test_at_rest_on_the_ground_reads_plus_g_and_no_rate():
    w = world()
    w.imu_samples(1.0)  # the contact springs settle
    s = w.imu_samples(2.0)
    acc = np.array([r.accel for r in s])
    gyro = np.array([r.gyro for r in s])
    assert len(s) == 400
    assert np.allclose(acc.mean(axis=0), [0.0, 0.0, G], atol=1e-3)
    assert np.abs(gyro).max() < 1e-4


def test_steady_yaw_spin_centripetal_at_the_base_link_origin():
    """Free flight (no ground, no thrust: free fall) spinning about z at 3 rad/s: the base-link
    origin is off the CoG, so the accel reads the centripetal Omega^2 |r| toward the CoG, not
    the CoG's 0, and the gyro reads the spin (z is a principal axis of the flat ring)."""
    w = world(ground=False)
    omega = 3.0
    w.plant.reset(omega=np.array([0.0, 0.0, omega]), base_position=np.array([0.0, 0.0, 50.0]))
    cog = w.plant.body().cog  # base-link frame: r = -cog
    s = w.imu_samples(1.0)
    acc = np.array([r.accel for r in s])
    gyro = np.array([r.gyro for r in s])
    expected = omega ** 2 * np.array([cog[0], cog[1], 0.0])  # -Omega^2 r_xy
    assert np.linalg.norm(expected) > 1.0  # a real centripetal term (the test can fail)
    assert np.allclose(acc, expected, atol=1e-6)
    assert np.allclose(gyro, [0.0, 0.0, omega], atol=1e-9)
    # the CoG acceleration alone (the planted mistake of not moving to base_link) reads ~0
    a_cog, _, _ = w.plant.base_kinematics()
    assert np.linalg.norm(a_cog + np.array([0.0, 0.0, G])) < 1e-9


def test_free_fall_reads_no_specific_force():
    w = world(ground=False)
    w.plant.reset(base_position=np.array([0.0, 0.0, 50.0]),
                  base_quat=quat_from_euler(0.3, -0.2, 1.0))
    s = w.imu_samples(1.0)
    assert len(s) == 401  # 0, 2.5 ms, ..., 1 s (no latency)
    assert np.abs(np.array([r.accel for r in s])).max() < 1e-9
    z0 = w.plant.base_pose()[0][2]
    assert z0 < 50.0 - 0.5 * G * 0.9  # it did fall


def test_noise_std_and_bias_as_configured():
    bias_g, bias_a = (0.01, -0.02, 0.03), (0.2, -0.1, 0.05)
    cfg = ImuConfig(gyro_noise=0.004, accel_noise=0.08, gyro_bias=bias_g, accel_bias=bias_a,
                    latency=0.0)
    w = world(cfg, ground=False)
    w.plant.reset(base_position=np.array([0.0, 0.0, 1000.0]))
    s = w.imu_samples(25.0)  # 10001 samples of a truth of exactly 0
    gyro = np.array([r.gyro for r in s])
    acc = np.array([r.accel for r in s])
    n = len(s)
    assert n == 10001
    for data, bias, std in ((gyro, bias_g, 0.004), (acc, bias_a, 0.08)):
        assert np.all(np.abs(data.mean(axis=0) - bias) < 4.0 * std / math.sqrt(n))
        assert np.all(np.abs(data.std(axis=0) / std - 1.0) < 0.04)  # 4 sigma of the estimate
    assert abs(np.corrcoef(gyro[:-1, 0], gyro[1:, 0])[0, 1]) < 0.04  # white


def test_sample_times_rate_and_latency():
    w = world(ImuConfig(rate=400.0, latency=0.004, gyro_noise=0.0, accel_noise=0.0))
    got = []
    t = 0.0
    while t < 1.0:
        t = round(t + 0.002, 9)  # the plant's 500 Hz
        for r in w.imu_samples(t):
            got.append((t, r.t))
    times = np.array([g[1] for g in got])
    assert np.allclose(times, np.arange(len(times)) / 400.0, atol=1e-12)  # k / rate exactly
    delay = np.array([a - b for a, b in got])
    assert delay.min() >= 0.004 - 1e-9 and delay.max() <= 0.004 + 0.002 + 1e-9
    assert len(got) == 399  # 0 ... 0.995 delivered by 1.0 (the last one 0.9975 + 4 ms later)


def test_seeded_and_its_own_stream():
    def run(**sim):
        w = world_from_config(load_config(), sim)
        imu = w.imu_samples(1.0)
        return ([(r.gyro, r.accel) for r in imu],
                [(s.t, s.position.tolist()) for s in w.take_mocap(1.0)], w.plant.state_vector())

    a, b = run(seed=3), run(seed=3)
    assert a[0] == b[0] and len(a[0]) == 400
    assert run(seed=4)[0] != a[0]
    off = run(seed=3, imu_rate=0.0)
    assert off[0] == []
    assert off[1] == a[1] and np.array_equal(off[2], a[2])  # mocap and plant untouched by it
    noisier = run(seed=3, imu_gyro_noise=0.01)
    assert noisier[1] == a[1] and noisier[0] != a[0]
    assert [x[1] for x in noisier[0]] == [x[1] for x in a[0]]  # the accel noise is unshifted


def test_bad_imu_settings_name_the_parameter():
    with pytest.raises(ConfigError, match="simulator.imu_gyro_noise"):
        ImuConfig(gyro_noise=-1.0)
    with pytest.raises(ConfigError, match="simulator.imu_accel_bias"):
        ImuConfig(accel_bias=(0.0, math.nan, 0.0))
    assert not ImuModel(ImuConfig(rate=0.0)).wants_capture(1e9)


# ---------------------------------------------------------------------------- codecs
SAMPLE = ImuSample(1_234_567, (0.5, -0.25, 0.125), (0.75, -1.5, 9.75))  # exact in f32


def test_serial_round_trip_and_size():
    tx, rx = sf.SerialCodec(clock=lambda: 0.0), sf.SerialCodec(clock=lambda: 0.0)
    frame = tx.encode(SAMPLE)
    assert len(frame) == 41
    assert rx.decode(frame) == [SAMPLE]
    body = sf.cobs_decode(frame[1:-1])
    assert body[0] == sf.IMU == 0x0B
    assert struct.unpack("<Q6f", body[4:-2]) == (SAMPLE.time_us, *SAMPLE.gyro, *SAMPLE.accel)
    # a payload one byte short is refused, counted
    bad = struct.pack("<BHB", sf.IMU, 1, 31) + body[4:35]
    bad += struct.pack("<H", sf.crc16(bad))
    assert rx.decode(b"\x00" + sf.cobs_encode(bad) + b"\x00") == []
    assert rx.stats.bad_length == 1


def test_mavlink_round_trip_and_frd_on_the_wire():
    board = MavlinkCodec(1, 140, 1, 191, role=ROLE_BOARD)
    bridge = MavlinkCodec(1, 191, 1, 140)
    frame = board.encode(SAMPLE)
    assert bridge.decode(frame) == [SAMPLE]
    raw = bridge.d.MAVLink(None).parse_buffer(frame)[0]  # what a MAVLink tool reads
    assert raw.get_type() == "HIGHRES_IMU" and raw.fields_updated == 0x3F
    assert (raw.xacc, raw.yacc, raw.zacc) == (0.75, 1.5, -9.75)  # FRD: at rest zacc < 0
    assert (raw.xgyro, raw.ygyro, raw.zgyro) == (0.5, 0.25, -0.125)
    # a HIGHRES_IMU without the acceleration and gyro bits (e.g. a pressure-only one): refused
    enc = board.d.MAVLink(None, srcSystem=1, srcComponent=140)
    m = enc.highres_imu_encode(5, 0, 0, 0, 0, 0, 0, 0, 0, 0, 1000.0, 0, 0, 0, 0x200)
    fresh = MavlinkCodec(1, 191, 1, 140)
    assert fresh.decode(m.pack(enc)) == [] and fresh.stats.invalid_values == 1


# ---------------------------------------------------------------------------- bridge core
def _core() -> BridgeCore:
    core = BridgeCore(now=0.0)
    core.on_message(Heartbeat(ROLE_BOARD, FLAG_ESC_ARMED), 0.0)
    return core


def test_bridge_passes_good_samples_and_refuses_planted_bad_ones():
    core = _core()
    out, _ = core.on_message(ImuSample(1000, (0.1, 0.2, 0.3), (0.0, 0.0, G)), 0.01)
    assert isinstance(out, ImuOut) and out.gyro == (0.1, 0.2, 0.3) and out.accel[2] == G
    planted = [
        (ImuSample(2000, (math.nan, 0.0, 0.0), (0.0, 0.0, G)), "imu_bad", "finite"),
        (ImuSample(3000, (0.0, 0.0, 0.0), (0.0, math.inf, G)), "imu_bad", "finite"),
        (ImuSample(4000, (0.0, 0.0, 0.0), (0.0, 0.0)), "imu_bad", "finite"),
        (ImuSample(5000, (0.0, 40.0, 0.0), (0.0, 0.0, G)), "imu_out_of_range", "|gyro| 40 "),
        (ImuSample(6000, (0.0, 0.0, 0.0), (0.0, 0.0, -200.0)), "imu_out_of_range", "|accel| 200 "),
        (ImuSample(1000, (0.0, 0.0, 0.0), (0.0, 0.0, G)), "feedback_stale_time", "not after"),
    ]
    for k, (msg, counter, why) in enumerate(planted):
        before = getattr(core.c, counter)
        out, _ = core.on_message(msg, 0.02 + 0.001 * k)
        assert out is None, msg
        assert getattr(core.c, counter) == before + 1
        assert why in core.imu_refusal and "\n" not in core.imu_refusal
    assert core.c.imu_received == 7 and core.c.imu_passed == 1
    # the same checks let the next good sample through
    assert core.on_message(ImuSample(7000, (0.0,) * 3, (0.0, 0.0, G)), 0.03)[0] is not None
    diag = {s.name: s for s in core.diagnostics(0.031, CodecStats(), 0, 0, 0, "x")}["imu"]
    assert diag.values["refused_out_of_range"] == 2 and diag.values["published"] == 2


def test_bridge_withholds_imu_while_the_link_is_down():
    core = BridgeCore(now=0.0)  # no board heartbeat yet
    assert core.on_message(ImuSample(1000, (0.0,) * 3, (0.0, 0.0, G)), 0.01)[0] is None
    assert core.c.imu_dropped_link_down == 1


def test_board_clock_keeps_the_sample_spacing_under_jitter():
    rng = np.random.default_rng(1)
    clock = BoardClock(window=2.0)
    board_us = np.arange(2000) * 2500
    # received 3 ... 13 ms after sampling, in bursts, board clock 100 ppm fast, offset 7 s
    recv = 7.0 + board_us * 1e-6 * (1 - 1e-4) + 0.003 + rng.uniform(0.0, 0.010, 2000)
    stamps = np.array([clock.stamp(int(b), float(r)) for b, r in zip(board_us, recv,
                                                                       strict=True)])
    assert np.all(stamps <= recv + 1e-12)
    d = np.diff(stamps[800:])  # after the first window: the spacing is the board's +- drift
    assert np.abs(d - 0.0025).max() < 2e-4
    err = stamps - (7.0 + board_us * 1e-6 * (1 - 1e-4) + 0.003)
    assert np.abs(err[800:]).max() < 1e-3  # within 1 ms of the least-delayed path
    assert np.abs(recv - stamps)[800:].mean() > 4e-3  # receipt stamps would be far worse


# ---------------------------------------------------------------------------- end to end
@pytest.mark.parametrize("protocol", ["mavlink", "serial"])
def test_emulator_to_bridge_over_memory_at_400_hz_without_loss(protocol):
    cfg = load_config()
    link = LockstepLink(protocol, cfg.robot, model=world_from_config(cfg))
    outs = []
    for k in range(1, 2501):  # 5 s at the plant's 500 Hz
        outs += [o for o in link.step(k * 0.002) if isinstance(o, ImuOut)]
    us = np.array([o.board_time_us for o in outs])
    assert len(outs) == link.emulator.imu_sent == link.core.c.imu_passed == 2000
    assert np.all(np.diff(us) == 2500)  # none lost, none repeated
    rate = (len(us) - 1) / ((us[-1] - us[0]) * 1e-6)
    assert rate >= 400.0 - 1e-9
    stamps = np.array([o.stamp for o in outs])
    assert np.allclose(np.diff(stamps[-1000:]), 0.0025, atol=1e-9)
    acc = np.array([o.accel for o in outs[-400:]])
    assert abs(acc[:, 2].mean() - G) < 0.02  # standing on the ground
    assert link.bridge.stats.dropped == 0 and link.bridge.stats.seq_gaps == 0


def test_emulator_stepped_at_irregular_times_sends_each_sample_at_the_first_step_it_can():
    """Steps of 0.3 ... 12 ms (shorter and longer than the 2.5 ms IMU period): every sample is
    sent once, in order, at the first step at which it is due (sample time + latency) and the
    plant has reached it (the step grid nearest the step's time), none earlier."""
    cfg = load_config()
    w = world_from_config(cfg)
    link = LockstepLink("serial", cfg.robot, model=w)
    rng = np.random.default_rng(5)
    steps, sent = [], {}
    t = 0.0
    while t < 3.0:
        t += float(rng.uniform(0.0003, 0.012))
        steps.append(t)
        for o in link.step(t):
            if isinstance(o, ImuOut):
                assert o.board_time_us not in sent
                sent[o.board_time_us] = t
    dt, lat = w.plant.dt, w.imu.config.latency
    period_us = round(1e6 / w.imu.config.rate)
    assert list(sent) == list(range(0, period_us * len(sent), period_us))
    for us, at in sent.items():
        ts = us * 1e-6
        first = next(s for s in steps if s + 1e-9 >= ts + lat
                     and math.floor(s / dt + 0.5) * dt >= ts - 1e-9)
        assert at == first, (us, at, first)
    assert link.emulator.imu_sent == len(sent) and w.imu.next_delivery() > steps[-1] + 1e-9


def test_emulator_to_bridge_over_a_pty_at_400_hz_without_loss_and_the_budget():
    """The serial protocol through a real pty (the bridge's FdLink reading the slave), stepped
    on the simulated clock: every IMU sample arrives; the bytes per simulated second are the
    link budget at 921600 baud (8N1: 92160 B/s)."""
    cfg = load_config()
    w = world_from_config(cfg)
    pty = PtyLink()
    t = [0.0]
    board = open_transport(board_settings("serial", "pty"), link=pty, clock=lambda: t[0])
    emu = BoardEmulator(board, EmulatorParams.from_robot(cfg.robot), model=w,
                        clock=lambda: t[0], now=0.0)
    bridge = open_transport(TransportSettings(protocol="serial", url=f"{pty.slave_path}:921600"),
                            clock=lambda: t[0])
    core = BridgeCore(now=0.0, robot=cfg.robot)
    got: list[ImuOut] = []

    def feed(timeout: float) -> None:
        for m in bridge.receive(timeout):
            out, _ = core.on_message(m, t[0])
            if isinstance(out, ImuOut):
                got.append(out)

    try:
        for k in range(1, 2501):
            t[0] = k * 0.002
            emu.step(now=t[0])
            feed(0.0)
        for _ in range(50):
            if len(got) >= emu.imu_sent:
                break
            feed(0.05)
        tx = board.stats.tx_bytes
    finally:
        bridge.close()
        emu.stop()
    us = np.array([o.board_time_us for o in got])
    assert emu.imu_sent == 2000 and len(got) == 2000
    assert np.all(np.diff(us) == 2500)
    assert (len(us) - 1) / ((us[-1] - us[0]) * 1e-6) >= 400.0 - 1e-9
    assert bridge.stats.dropped == 0 and bridge.stats.seq_gaps == 0
    per_s = tx / 5.0
    imu_share = 41 * 400
    assert imu_share / per_s > 0.5  # the IMU is most of the board's traffic
    assert per_s < 0.5 * 92160, f"{per_s:.0f} B/s"  # at most half of a 921600 baud link
    print(f"board -> bridge: {per_s:.0f} B/s of 92160 ({per_s / 921.6:.1f} %), "
          f"IMU {imu_share} B/s")
