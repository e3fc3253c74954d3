"""Self-test of the firmware's codec and board logic; drives no pin.

On the board: ``mpremote cp firmware/pico/halo_*.py :`` then ``mpremote run
firmware/pico/check.py``. On a PC: ``python firmware/pico/check.py`` or ``micropython
firmware/pico/check.py``. Prints ``frame <hex>`` lines (the codec's frames of a fixed message
set; test_firmware.py checks them against halo_ros's serialframe), ``board ...`` lines (an
arming and command-watchdog run of :class:`halo_board.Board` on recorded pins, ticks starting
just before the tick counter wraps), ``failsafe ...`` lines (the link lost in a hover: the
descent on a stand-in IMU that flies the board's own outputs, on one that lies still, on one
tilted past the bound) and finally ``check ok`` or ``check FAILED: ...``.
"""

import sys

try:
    sys.path.append(__file__.rsplit("/", 1)[0])  # run from another directory (a PC)
except (AttributeError, NameError):  # mpremote run: modules come from the board's /
    pass

import halo_board
import halo_config
import halo_frame as hf

TICKS_PERIOD = 1 << 30


def ticks_diff(a, b):
    half = TICKS_PERIOD // 2
    return ((a - b + half) & (TICKS_PERIOD - 1)) - half


def codec_frames():
    """Frames of one message of every type (values exact in f32, as on the RP2040)."""
    c = hf.Codec()
    q = [0.5, -0.25, 0.125, 1.5, -1.5, 0.0, 0.75, -0.75]
    return [
        c.encode(hf.HEARTBEAT, hf.pack_heartbeat(hf.ROLE_BOARD, 3)),
        c.encode(hf.MOTOR_COMMAND, hf.pack_array([0.0, 0.25, 0.5, 1.0])),
        c.encode(hf.JOINT_TARGETS, hf.pack_array(q)),
        c.encode(hf.JOINT_STATE, hf.pack_joint_state(123456789, q, [0.5] * 8)),
        c.encode(hf.ACTUATOR_OUTPUTS, hf.pack_actuator_outputs(2 ** 40, [0.25] * 8)),
        c.encode(hf.ESC_TELEMETRY, hf.pack_esc_telemetry(7, [1.0] * 2, [25.5] * 2, [2.0] * 2)),
        c.encode(hf.BOARD_STATUS, hf.pack_board_status(99, 1, 2 ** 32 - 1, 5, 0, 65535)),
        c.encode(hf.TIMESYNC, hf.pack_timesync(1, -(2 ** 62))),
        c.encode(hf.GRIPPER_COMMAND, hf.pack_gripper_command(4, [1, 0] * 8)),
        c.encode(hf.GRIPPER_STATE, hf.pack_gripper_state(0, 0, [0, 1, 2])),
        c.encode(hf.MOTOR_COMMAND, hf.pack_array([])),
        c.encode(hf.IMU, hf.pack_imu(2 ** 33, [0.5, -0.25, 0.125], [0.0, -1.5, 9.75])),
    ]


_PULSES = []  # ESC 1's first two pulse widths (ns), then its latest one (small: a Pico's heap)


class _Pwm:
    def __init__(self, pin):
        self.pin = pin

    def freq(self, f=None):
        return None

    def duty_ns(self, ns=None):
        if ns is not None and self.pin.id == halo_config.ESC_PINS[0]:
            if len(_PULSES) < 3:
                _PULSES.append(ns)
            else:
                _PULSES[2] = ns


class _Pin:
    IN = 0
    OUT = 1
    PULL_UP = 1

    def __init__(self, id, mode=0, pull=-1, value=None):
        self.id = id

    def value(self, v=None):
        return 0


class _Adc:
    def __init__(self, pin):
        pass

    def read_u16(self):
        return 20000


class _Machine:
    """Recording stand-ins for machine.Pin/PWM/ADC: the check never touches a real pin."""

    Pin = _Pin
    PWM = _Pwm
    ADC = _Adc


def board_run(start_ticks):
    """Safe commands every 10 ms until armed, throttle 0.5, then silence until the command
    watchdog stops the motors. Returns (µs from the first safe command to armed, µs from the
    last command to zero throttle, ESC 1 pulses in ns: first, spinning, after the watchdog)."""
    _PULSES.clear()
    p = halo_config.PARAMS
    outputs = halo_board.PicoOutputs(_Machine, halo_config)
    ticks = start_ticks
    board = halo_board.Board(p, outputs, ticks, ticks_diff, joint_start=halo_config.JOINT_START)
    tx = hf.Codec()
    first = None
    while not board.esc_armed:
        board.step(tx.encode(hf.MOTOR_COMMAND, hf.pack_array([0.0] * p["n"])), ticks)
        first = board.now_us if first is None else first
        ticks = (ticks + 10000) & (TICKS_PERIOD - 1)
    armed = board.armed_at_us - first
    board.step(tx.encode(hf.MOTOR_COMMAND, hf.pack_array([0.5] * p["n"])), ticks)
    last = board.now_us
    spin = _PULSES[-1]
    while not board.watchdog_tripped:
        ticks = (ticks + 1000) & (TICKS_PERIOD - 1)
        board.step(b"", ticks)
    zero = board.now_us - last
    pulses = _PULSES
    return armed, zero, pulses[0], pulses[1], spin, pulses[-1]


class _Imu:
    """A stand-in IMU: level, no rotation, rolled by ``tilt`` rad; with ``fly`` the board's
    outputs lift a point mass whose weight is the hover thrust ``weight`` N (specific force
    = thrust / mass), else it lies still (specific force g)."""

    def __init__(self, tilt=0.0, fly=False):
        self.board = None
        self.tilt = tilt
        self.fly = fly
        self.weight = None  # N: set when released into the hover
        self.v = 0.0
        self.v_min = 0.0
        self.at = None

    def read(self):
        import math
        g = halo_config.ROBOT["gravity"]
        f = g
        b = self.board
        if self.fly and self.weight is not None:
            thrust = sum(b.curve.thrust(u) for u in b.outputs) if b.motors_on else 0.0
            f = thrust * g / self.weight
            now = b.now_us
            if self.at is not None:
                self.v += (f - g) * (now - self.at) * 1e-6
                self.v_min = min(self.v_min, self.v)
            self.at = now
        return [0.0, 0.0, 0.0], [0.0, f * math.sin(self.tilt), f * math.cos(self.tilt)]


def failsafe_run(imu, max_time):
    """Arm, hover at throttle 0.6 for 5 s, then silence: (µs from the last command to the
    descent, to the cut, the cut's reason, ESC 1 pulses in µs 0.5 s and 1.5 s after the last
    command and after the cut)."""
    _PULSES.clear()
    p = dict(halo_config.PARAMS, failsafe_max_time=max_time)
    outputs = halo_board.PicoOutputs(_Machine, halo_config)
    ticks = 0
    board = halo_board.Board(p, outputs, ticks, ticks_diff, joint_start=halo_config.JOINT_START,
                             imu=imu, robot=halo_config.ROBOT, curve=halo_config.THRUST_CURVE)
    imu.board = board
    tx = hf.Codec()
    while not board.esc_armed:
        board.step(tx.encode(hf.MOTOR_COMMAND, hf.pack_array([0.0] * p["n"])), ticks)
        ticks += 5000
    imu.weight = sum(board.curve.thrust(0.6) for _ in range(p["n"]))
    for _ in range(1000):
        board.step(tx.encode(hf.MOTOR_COMMAND, hf.pack_array([0.6] * p["n"])), ticks)
        ticks += 5000
    last = board.now_us
    marks = {}
    while board.descent is not None or board.failsafe_descents == 0:
        ticks += 1000
        board.step(b"", ticks)
        el = board.now_us - last
        if board.failsafe_descents == 0 and board.watchdog_tripped:
            break
        if board.failsafe_descents and "start" not in marks:
            marks["start"] = el
        for t in (500000, 1500000):
            if el >= t and t not in marks:
                marks[t] = _PULSES[-1] // 1000
    cut = board.now_us - last
    stopped = _PULSES[-1] // 1000
    return (marks.get("start"), cut, board.failsafe_reason, marks.get(500000),
            marks.get(1500000), stopped)


def main():
    errors = []
    if hf.crc16(b"123456789") != 0x29B1:
        errors.append("crc")
    for data in (b"", b"\x00", bytes(range(1, 255)), bytes(range(1, 256)) * 2 + b"\x00"):
        if hf.cobs_decode(hf.cobs_encode(data)) != data or 0 in hf.cobs_encode(data):
            errors.append(f"cobs {len(data)}")
    frames = codec_frames()
    rx = hf.Codec()
    if len(rx.decode(b"".join(frames), 0)) != len(frames) or rx.dropped:
        errors.append("decode")
    for f in frames:
        print("frame", "".join(f"{b:02x}" for b in f))
    p = halo_config.PARAMS
    for start in (0, TICKS_PERIOD - 150000):
        armed, zero, off, safe, spin, stopped = board_run(start)
        print("board start", start, "armed_after_us", armed, "zero_after_us", zero,
              "pulses_ns", off, safe, spin, stopped)
        if armed != int(p["esc_arm_time"] * 1e6):
            errors.append("arming")
        if zero != int(p["command_timeout"] * 1e6) + 1000:
            errors.append("watchdog")
        if (off, safe, stopped) != (0, 1000000, 1000000) or abs(spin - 1500000) > 1:
            errors.append("pulses")
    timeout = int(p["command_timeout"] * 1e6)
    imu_us = int(1e6 / p["imu_rate"])
    for name, imu in (("flying", _Imu(fly=True)), ("still", _Imu()), ("tilted", _Imu(0.7))):
        start, cut, reason, mid, late, stopped = failsafe_run(imu, 2.0)
        print("failsafe", name, "descent_after_us", start, "cut_after_us", cut, "reason",
              reason.split(" ")[0] or "-", "pulses_us", mid, late, stopped,
              "v_min_mm_s", int(imu.v_min * 1000))
        if start != timeout + 1000 or stopped != 1000:
            errors.append("failsafe " + name)
        elif name == "flying" and (reason.split(" ")[0] != "time" or
                                   not 2000000 < cut - start <= 2000000 + imu_us or
                                   not 1000 < late < 1600 or
                                   not -500 < imu.v_min * 1000 < -300):
            errors.append("failsafe descent")
        elif name == "still" and (reason != "touchdown" or not 1300000 <= cut - start <=
                                  1310000):
            errors.append("failsafe touchdown")
        elif name == "tilted" and (reason.split(" ")[0] != "tilt" or cut != start):
            errors.append("failsafe tilt")
    print("check ok" if not errors else "check FAILED: " + ", ".join(errors))
    return not errors


main()
