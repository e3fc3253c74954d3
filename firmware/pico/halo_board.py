"""The link board's firmware logic (MicroPython and CPython): the emulator's board contract.

:class:`Board` follows the rules of ``BoardEmulator`` in halo_ros/sim/emulator.py, with the
same parameter names (``halo_config.PARAMS``):

- A motor command is valid with exactly ``n`` finite throttles in [0, 1]; anything else is
  rejected (counted) and the outputs are kept. The ESCs start unarmed and arm after valid safe
  commands (all ``safe_command``) for ``esc_arm_time``; while unarmed a non-safe command is
  rejected and the motors get the safe command.
- Command watchdog: no valid motor command for ``command_timeout`` → trip counted and flagged;
  with an IMU (``imu``), the robot (``robot``, ``curve``) and ``failsafe_descent_speed`` > 0,
  while the ESCs are armed and the hover thrust carries the robot, the board flies the
  controlled descent of :mod:`halo_failsafe` on its own IMU (:mod:`halo_imu`'s estimate) and
  cuts on touchdown, past ``failsafe_max_tilt``, ``failsafe_max_time`` after it took over, or
  when the IMU gives no sample for :data:`IMU_STALE_US`; a valid motor command ends it. Else,
  and at that cut: motors to the safe command, ESCs disarmed (they re-arm as at boot).
- IMU: sampled every 1 / ``imu_rate`` s (the estimate runs whatever the link does), each
  sample sent as an ImuSample frame (body frame, board µs).
- Joint targets (``n`` finite angles) are clamped to [joint_min, joint_max] and sent to the
  servos. The board has no angle sensor: JointState reports an estimate, the commanded
  target approached at ``servo_speed`` (max-norm) from ``halo_config.JOINT_START``.
- Gripper commands with ``n_grippers`` values 0/1 and a new command id switch the magnets; no
  gripper watchdog (on link loss the magnets stay as they are). State 1 = on (no hold sense).
- JointState + GripperState at ``feedback_rate``, ActuatorOutputs + EscTelemetry (rpm and
  current not measured: NaN; voltage from the battery divider or NaN) + BoardStatus at
  ``telemetry_rate``, Heartbeat every ``heartbeat_period`` and at once when the bridge first
  talks, TimeSync replies with the board time.

Outputs before the first valid motor command are off (no pulses): an ESC without a signal stays
disarmed. Time: :meth:`Board.step` takes the raw ``ticks_us`` value; the board keeps its own
µs-since-boot count from tick differences (wrap-safe), all its times are integer µs.
"""

import halo_failsafe as fs
import halo_frame as hf
import halo_imu

_NAN = float("nan")
#: A descent without an IMU sample for this long cuts the motors, µs.
IMU_STALE_US = 50000


def _finite(v):
    return v - v == 0.0  # False for inf and nan


class Board:
    """Board state machine. ``outputs``: :class:`PicoOutputs` or anything with its methods;
    ``ticks``: ``ticks_us()`` at boot; ``ticks_diff``: ``time.ticks_diff``; ``wdt_reset``: the
    last reset was the hardware watchdog's (flagged as a watchdog trip until a valid command);
    ``imu``: an object whose ``read()`` gives (gyro rad/s, specific force m/s^2) in the body
    frame (:class:`halo_imu.Mpu6050`) or raises OSError, None without one; ``robot``: the
    ``robot`` fields of :data:`halo_failsafe.RING_FIELDS` (a dict), ``curve``: the ESC thrust
    curve's (c0, c1, c2). The failsafe descent needs all three."""

    def __init__(self, params, outputs, ticks, ticks_diff, joint_start=None, wdt_reset=False,
                 imu=None, robot=None, curve=None):
        p = params
        self.n = int(p["n"])
        self.n_grippers = int(p["n_grippers"])
        self.joint_min = float(p["joint_min"])
        self.joint_max = float(p["joint_max"])
        self.servo_speed = float(p["servo_speed"])
        self.safe = float(p["safe_command"])
        self.timeout_us = int(p["command_timeout"] * 1e6)
        self.arm_us = int(p["esc_arm_time"] * 1e6)
        self.hb_us = int(p["heartbeat_period"] * 1e6)
        self.fb_us = int(1e6 / p["feedback_rate"])
        self.tm_us = int(1e6 / p["telemetry_rate"])
        self.out = outputs
        self.ticks_diff = ticks_diff
        self.codec = hf.Codec()
        self._ticks = ticks
        self.now_us = 0                     # µs since boot
        self.outputs = [self.safe] * self.n
        self.motors_on = False              # pulses started (first valid command)
        self.esc_armed = False
        self.watchdog_tripped = bool(wdt_reset)
        self.accepted = 0
        self.rejected = 0
        self.watchdog_trips = 0
        self.joint_targets_received = 0
        self.joint_targets_rejected = 0
        self.gripper_commands_received = 0
        self.gripper_commands_rejected = 0
        self.gripper_command_id = 0
        self.magnets = [0] * self.n_grippers
        self.bridge_heartbeats = 0
        self.bridge_flags = 0
        self.heartbeats_sent = 0
        self.last_cmd_us = None             # board µs of the newest valid motor command
        self.last_cmd_ticks = None          # its raw ticks_us value
        self.armed_at_us = None             # board µs the ESCs last armed
        self.arm_start_us = None            # board µs its run of safe commands began
        self._safe_since = None
        start = joint_start if joint_start is not None else [0.0] * self.n
        self.q = [min(max(float(v), self.joint_min), self.joint_max) for v in start]
        self.qd = [0.0] * self.n
        self.target = None                  # servo targets, rad (None: servos off)
        self._peer_seen = False
        self._next_hb = 0
        self._next_fb = 0
        self._next_tm = 0
        self._q_at = 0
        self._tx = bytearray()
        # IMU and the failsafe descent
        self.imu = imu
        self.imu_us = int(1e6 / p.get("imu_rate", 200.0))
        self.imu_samples = 0
        self.imu_errors = 0
        self._imu_at = None                 # board µs of the newest IMU sample
        self._next_imu = 0
        self.settings = fs.settings_from(p)
        self.ring = fs.Ring(robot) if robot is not None else None
        self.curve = fs.Curve(curve, self.ring.thrust_min, self.ring.thrust_max) \
            if curve is not None and self.ring is not None else None
        self.estimator = halo_imu.Estimator(self.ring.gravity if self.ring else halo_imu.G0)
        self.hover = fs.HoverFilter()
        self._hover_at = None
        self.descent = None                 # the running halo_failsafe.Descent
        self.descent_at = None              # board µs it took over
        self.failsafe_descents = 0
        self.failsafe_reason = ""           # why the last descent ended
        outputs.off()

    @property
    def failsafe_ready(self):
        """The board can fly the descent (IMU, robot, curve, enabled)."""
        return self.imu is not None and self.curve is not None and self.settings.enabled

    # ------------------------------------------------------------------ loop
    def step(self, data, ticks):
        """One loop iteration: clock from ``ticks`` (raw ticks_us), received bytes ``data``
        (may be empty), then the watchdog and the schedule. Returns the bytes to send."""
        self.now_us += self.ticks_diff(ticks, self._ticks)
        self._ticks = ticks
        now = self.now_us
        if data:
            for kind, fields in self.codec.decode(data, now):
                self.handle(kind, fields, now, ticks)
        self.tick(now)
        out, self._tx = self._tx, bytearray()
        return out

    def idle(self):
        """The link went quiet: drop a pending partial frame."""
        self.codec.flush()

    def _send(self, kind, payload):
        self._tx += self.codec.encode(kind, payload)

    # ------------------------------------------------------------------ messages
    def handle(self, kind, fields, now, ticks=None):
        """One decoded message from the bridge at board time ``now`` (µs)."""
        if not self._peer_seen:
            self._peer_seen = True
            self._next_hb = now  # greet a new peer at once
        if kind == hf.MOTOR_COMMAND:
            self._motor_command(fields[0], now, ticks)
        elif kind == hf.JOINT_TARGETS:
            self._joint_targets(fields[0], now)
        elif kind == hf.GRIPPER_COMMAND:
            self._gripper_command(fields[0], fields[1])
        elif kind == hf.HEARTBEAT:
            if fields[0] == hf.ROLE_BRIDGE:
                self.bridge_heartbeats += 1
                self.bridge_flags = fields[1]
        elif kind == hf.TIMESYNC and fields[0] == 0:
            self._send(hf.TIMESYNC, hf.pack_timesync(max(1, now * 1000), fields[1]))

    def _motor_command(self, vals, now, ticks):
        ok = len(vals) == self.n
        if ok:
            for v in vals:
                if not (_finite(v) and 0.0 <= v <= 1.0):
                    ok = False
                    break
        if not ok:
            self.rejected += 1
            return
        self.last_cmd_us = now
        self.last_cmd_ticks = ticks
        self.watchdog_tripped = False
        sc = self.safe
        safe = True
        for v in vals:
            if v != sc:
                safe = False
                break
        if not self.esc_armed:
            if safe:
                if self._safe_since is None:
                    self._safe_since = now
                if now - self._safe_since >= self.arm_us:
                    self.esc_armed = True
                    self.armed_at_us = now
                    self.arm_start_us = self._safe_since
            else:
                self._safe_since = None
        if self.esc_armed or safe:
            self.accepted += 1
            self.outputs = list(vals)
            if self.descent is not None:
                self._end_descent("a motor command: the flight controller has it again")
            if self.curve is not None:
                dt = (now - self._hover_at) * 1e-6 if self._hover_at is not None else 0.0
                self.hover.update([self.curve.thrust(v) for v in vals], dt)
                self._hover_at = now
        else:
            self.rejected += 1
            self.outputs = [sc] * self.n
        self.motors_on = True
        self.out.motors(self.outputs)

    def _joint_targets(self, vals, now):
        self.joint_targets_received += 1
        if len(vals) != self.n or not all(_finite(v) for v in vals):
            self.joint_targets_rejected += 1
            return
        lo, hi = self.joint_min, self.joint_max
        self._advance(now)
        self.target = [lo if v < lo else min(v, hi) for v in vals]
        self.out.servos(self.target)

    def _gripper_command(self, command_id, on):
        self.gripper_commands_received += 1
        if len(on) != self.n_grippers:
            self.gripper_commands_rejected += 1
            return
        if command_id == self.gripper_command_id:
            return  # a retransmission of the command already applied
        self.gripper_command_id = command_id
        self.magnets = list(on)
        self.out.magnets(self.magnets)

    @property
    def flags(self):
        return (hf.FLAG_ESC_ARMED if self.esc_armed else 0) | \
            (hf.FLAG_WATCHDOG_TRIPPED if self.watchdog_tripped else 0)

    def _advance(self, now):
        """Move the joint estimate toward the target at most servo_speed (max-norm)."""
        dt = (now - self._q_at) * 1e-6
        self._q_at = now
        if self.target is None or dt <= 0.0:
            self.qd = [0.0] * self.n
            return
        step = [t - q for t, q in zip(self.target, self.q)]  # noqa: B905 (MicroPython's zip has no strict)
        biggest = max(abs(s) for s in step)
        limit = self.servo_speed * dt
        scale = 1.0 if biggest <= limit else limit / biggest
        self.q = [q + s * scale for q, s in zip(self.q, step)]  # noqa: B905 (MicroPython's zip has no strict)
        self.qd = [s * scale / dt for s in step]

    # ------------------------------------------------------------------ failsafe
    def _cut(self):
        """Motors to the safe command, ESCs disarmed (they re-arm as at boot)."""
        self.esc_armed = False
        self._safe_since = None
        self.outputs = [self.safe] * self.n
        self.out.motors(self.outputs)

    def _start_descent(self, now):
        """Take over with the descent at the watchdog trip; False: cut instead."""
        hover = self.hover.hover
        if not self.failsafe_ready or not self.esc_armed or hover is None or \
                self.estimator.quat is None or self._imu_at is None or \
                now - self._imu_at > IMU_STALE_US or not fs.airborne(hover, self.ring):
            return False
        self._advance(now)
        try:
            mix = self.ring.mixer(self.q)
        except ValueError:  # a form without a full-rank allocation
            return False
        self.descent = fs.Descent(self.settings, self.ring, hover, self.q, mix)
        self.descent_at = now
        self.estimator.hold(True)
        self.failsafe_descents += 1
        self.failsafe_reason = ""
        self._fly(now)
        return True

    def _end_descent(self, why):
        self.failsafe_reason = why
        self.descent = None
        self.estimator.hold(False)

    def _fly(self, now):
        """The descent's motor commands at ``now`` (µs), or its cut."""
        est = self.estimator
        t = self.descent.thrusts((now - self.descent_at) * 1e-6, est.quat, est.omega,
                                 est.vertical.v)
        if t is None:
            self._end_descent(self.descent.reason)
            self._cut()
            return
        curve = self.curve
        self.outputs = [curve.command(v) for v in t]
        self.out.motors(self.outputs)

    def _sample_imu(self, now):
        try:
            gyro, accel = self.imu.read()
        except OSError:
            self.imu_errors += 1
            return
        dt = (now - self._imu_at) * 1e-6 if self._imu_at is not None else 0.0
        self._imu_at = now
        self.imu_samples += 1
        self.estimator.update(dt, gyro, accel)
        self._send(hf.IMU, hf.pack_imu(now, gyro, accel))
        if self.descent is not None:
            self._fly(now)

    # ------------------------------------------------------------------ periodic
    def tick(self, now):
        """The command watchdog, the IMU and the failsafe descent, and the scheduled
        transmissions at board time ``now`` (µs)."""
        if self.last_cmd_us is not None and not self.watchdog_tripped and \
                now - self.last_cmd_us > self.timeout_us:
            self.watchdog_tripped = True
            self.watchdog_trips += 1
            if not self._start_descent(now):
                self._cut()
        if self.imu is not None and now >= self._next_imu:
            self._next_imu = max(self._next_imu + self.imu_us, now)
            self._sample_imu(now)
        if self.descent is not None and now - self._imu_at > IMU_STALE_US:
            self._end_descent(f"no IMU sample for {IMU_STALE_US // 1000} ms")
            self._cut()
        if now >= self._next_hb:
            self._next_hb = max(self._next_hb + self.hb_us, now)
            self._send(hf.HEARTBEAT, hf.pack_heartbeat(hf.ROLE_BOARD, self.flags))
            self.heartbeats_sent += 1
            self.out.led(self.esc_armed or self.heartbeats_sent % 2 == 1)
        if now >= self._next_fb:
            self._next_fb = max(self._next_fb + self.fb_us, now)
            self._advance(now)
            self._send(hf.JOINT_STATE, hf.pack_joint_state(now, self.q, self.qd))
            self._send(hf.GRIPPER_STATE, hf.pack_gripper_state(now, self.gripper_command_id,
                                                               self.magnets))
        if now >= self._next_tm:
            self._next_tm = max(self._next_tm + self.tm_us, now)
            n = self.n
            nan = [_NAN] * n
            self._send(hf.ACTUATOR_OUTPUTS, hf.pack_actuator_outputs(now, self.outputs))
            self._send(hf.ESC_TELEMETRY, hf.pack_esc_telemetry(now, nan,
                                                               [self.out.voltage()] * n, nan))
            self._send(hf.BOARD_STATUS, hf.pack_board_status(
                now, self.flags, self.accepted, self.rejected, self.codec.dropped,
                self.watchdog_trips))


class PicoOutputs:
    """The board's pins through ``machine``: ESC and servo PWM (duty in ns), magnet pins, the
    battery ADC and the LED, from the pin map and pulse settings in ``cfg`` (halo_config)."""

    def __init__(self, machine, cfg):
        self.cfg = cfg
        Pin, PWM = machine.Pin, machine.PWM
        self.esc_min, self.esc_max = cfg.ESC_PULSE_US[cfg.ESC_PROTOCOL]
        self.esc = [PWM(Pin(p)) for p in cfg.ESC_PINS]
        for pwm in self.esc:
            pwm.freq(cfg.ESC_RATE_HZ[cfg.ESC_PROTOCOL])
        self.servo = [PWM(Pin(p)) for p in cfg.SERVO_PINS]
        for pwm in self.servo:
            pwm.freq(cfg.SERVO_RATE_HZ)
        self.magnet = [Pin(p, Pin.OUT, value=0) for p in cfg.MAGNET_PINS]
        self.adc = machine.ADC(Pin(cfg.BATTERY_ADC_PIN)) if cfg.BATTERY_ADC_PIN is not None \
            else None
        self.led_pin = Pin(cfg.LED_PIN, Pin.OUT, value=0) if cfg.LED_PIN is not None else None

    def esc_pulse_ns(self, u):
        """ESC pulse width (ns) of throttle ``u`` (clamped to 0 … 1)."""
        u = 0.0 if u < 0.0 else min(u, 1.0)
        return int((self.esc_min + (self.esc_max - self.esc_min) * u) * 1000.0 + 0.5)

    def servo_pulse_ns(self, k, angle):
        """Servo ``k``'s pulse width (ns) for ``angle`` rad."""
        cfg = self.cfg
        us = cfg.SERVO_CENTER_US + cfg.SERVO_DIRECTION[k] * cfg.SERVO_US_PER_RAD * angle
        return int(us * 1000.0 + 0.5)

    def motors(self, throttles):
        for pwm, u in zip(self.esc, throttles):  # noqa: B905 (MicroPython's zip has no strict)
            pwm.duty_ns(self.esc_pulse_ns(u))

    def servos(self, angles):
        for k, (pwm, q) in enumerate(zip(self.servo, angles)):  # noqa: B905 (MicroPython's zip has no strict)
            pwm.duty_ns(self.servo_pulse_ns(k, q))

    def magnets(self, on):
        for pin, v in zip(self.magnet, on):  # noqa: B905 (MicroPython's zip has no strict)
            pin.value(1 if v else 0)

    def led(self, on):
        if self.led_pin is not None:
            self.led_pin.value(1 if on else 0)

    def voltage(self):
        """Battery voltage in V (NaN without a divider)."""
        if self.adc is None:
            return _NAN
        return self.adc.read_u16() * (3.3 / 65535.0) * self.cfg.BATTERY_DIVIDER

    def off(self):
        """Every output off: no ESC or servo pulses, magnets off."""
        for pwm in self.esc + self.servo:
            pwm.duty_ns(0)
        for pin in self.magnet:
            pin.value(0)
