"""Settings of the reference link board (Raspberry Pi Pico): firmware parameters and pin map.

``PARAMS`` carries the board-firmware parameters under the names of the emulator's
``EmulatorParams`` (halo_ros/sim/emulator.py) and of the simulator's ``failsafe_*`` and
``imu_rate``, with the values the emulator derives from the default robot (config/halo.yaml);
``ROBOT`` is the robot block the failsafe descent needs and ``THRUST_CURVE`` the bridge's
``thrust_curve``. test_firmware.py holds them all equal to the configuration's. Times in s,
rates in Hz, angles in rad, masses kg, lengths m, thrust N. Edit this file to match the robot
you built, then upload it with the rest.
"""

import math

PARAMS = {
    "n": 8,                          # rotors = servos = links
    "joint_min": -math.pi / 2,       # rad
    "joint_max": math.pi / 2,        # rad
    "servo_speed": 1.0,              # rad/s: the servos' no-load speed (joint estimate)
    "safe_command": 0.0,             # ESC throttle while disarmed / after the watchdog
    "command_timeout": 0.3,          # s without a valid motor command: motors to safe, disarm
    "esc_arm_time": 0.1,             # s of continuous safe commands before ESCs accept thrust
    "heartbeat_period": 1.0,         # s
    "feedback_rate": 100.0,          # Hz: JointState + GripperState
    "telemetry_rate": 10.0,          # Hz: ActuatorOutputs + EscTelemetry + BoardStatus
    "n_grippers": 8,                 # magnets, in robot.gripper_links order
    # the failsafe descent on link loss (halo_failsafe.py; 0 m/s: cut at command_timeout)
    "failsafe_descent_speed": 0.4,   # m/s
    "failsafe_ramp_time": 1.0,       # s: the descent speed ramps up over this
    "failsafe_max_tilt": 0.6,        # rad: cut past this tilt
    "failsafe_max_time": 20.0,       # s: cut this long after taking over
    "imu_rate": 200.0,               # Hz: IMU samples (estimate, descent loop, ImuSample frames)
}

#: The robot block of config/halo.yaml the failsafe flies with (halo_failsafe.RING_FIELDS).
ROBOT = {
    "n_links": 8,
    "link_length": 0.6,              # m
    "link_mass": 0.85,               # kg, at the link midpoint
    "rotor_tilt": 0.3490658503988659,  # rad (20 deg)
    "tilt_axis": "lateral",
    "tilt_signs": [1, -1, 1, -1, 1, -1, 1, -1],
    "spin_dirs": [1, -1, 1, -1, 1, -1, 1, -1],
    "kappa": 0.016,                  # m
    "thrust_min": 0.0,               # N
    "thrust_max": 16.5,              # N
    "gravity": 9.80665,              # m/s^2
}
#: The bridge's ESC thrust curve T(u) = c0 + c1 u + c2 u^2 (hardware_bridge.thrust_curve), N.
THRUST_CURVE = (0.0, 1.5, 15.0)

#: Joint angles (rad) the estimate starts from at boot: the ring's rest form (a regular
#: polygon, 2 pi / n per joint). Place the servos there before power-up (see docs/hardware.md).
JOINT_START = [2 * math.pi / PARAMS["n"]] * PARAMS["n"]

# ---------------------------------------------------------------------------- pins (GPIO)
#: ESC signal pins, rotor 1 first. GP0 … GP7 are PWM slices 0 … 3 (A and B channels), so the
#: ESCs share no slice with the servos (a slice has one frequency for both of its channels).
ESC_PINS = [0, 1, 2, 3, 4, 5, 6, 7]
#: Hobby-servo signal pins, joint 1 first (slices 4 … 7, 50 Hz). [] disables servo output.
SERVO_PINS = [8, 9, 10, 11, 12, 13, 14, 15]
#: Magnet driver MOSFET gate pins, gripper 1 first (plain outputs, high = magnet on).
MAGNET_PINS = [16, 17, 18, 19, 20, 21, 22, 28]
#: The failsafe's IMU: an MPU-6050 on I2C bus ``i2c`` (RP2040 I2C1: SDA GP26, SCL GP27) at
#: ``address``, mounted with ``axes`` (body axis k = sign x sensor axis |axes[k]|, 1-based:
#: (1, 2, 3) = sensor x forward, z up). None: no IMU (the watchdog cuts the motors).
IMU = {"i2c": 1, "sda": 26, "scl": 27, "freq": 400000, "address": 0x68, "axes": (1, 2, 3)}
#: Battery voltage divider into an ADC pin (GP26 … GP28), or None (voltage reported as NaN).
#: The IMU and magnet 8 take all three; a board without the IMU can use GP26 for magnet 8 and
#: GP28 for the divider.
BATTERY_ADC_PIN = None
#: Battery volts per ADC volt: (R1 + R2) / R2 of the divider (10: R1 = 90 kΩ, R2 = 10 kΩ, up
#: to 33 V).
BATTERY_DIVIDER = 10.0
#: Pulled to ground at power-up (jumper GP27 to GND; with the IMU it is the I2C clock line,
#: read before the bus starts): the firmware does not start and the MicroPython REPL stays
#: free for mpremote. None: always start.
MAINTENANCE_PIN = 27
#: Status LED ("LED" is the on-board LED of the Pico and the Pico W): toggles with every
#: heartbeat, steady on while the ESCs are armed. None: unused.
LED_PIN = "LED"

# ---------------------------------------------------------------------------- outputs
#: "pwm" (standard PWM: 1000 … 2000 µs at ESC_RATE_HZ) or "oneshot125" (125 … 250 µs).
ESC_PROTOCOL = "pwm"
#: Pulse frame rate in Hz per protocol (400 Hz leaves 500 µs between 2000 µs pulses).
ESC_RATE_HZ = {"pwm": 400, "oneshot125": 2000}
#: Pulse width in µs at throttle 0 and at throttle 1 per protocol.
ESC_PULSE_US = {"pwm": (1000.0, 2000.0), "oneshot125": (125.0, 250.0)}
SERVO_RATE_HZ = 50
#: Servo pulse (µs) at 0 rad and µs per rad (500 µs per 90 degrees), sign +1 / -1 per joint.
SERVO_CENTER_US = 1500.0
SERVO_US_PER_RAD = 1000.0 / math.pi
SERVO_DIRECTION = [1, 1, 1, 1, 1, 1, 1, 1]

# ---------------------------------------------------------------------------- link, watchdog
#: "usb" (USB CDC: the Pico's /dev/ttyACM*), or (uart id, tx pin, rx pin, baud) for a UART
#: on free pins (e.g. (0, 16, 17, 921600) after moving magnets 1 and 2).
LINK = "usb"
#: Hardware watchdog timeout in ms (RP2040: at most 8388): a loop stalled this long resets the
#: board, and a reset leaves every output off.
WDT_TIMEOUT_MS = 100
#: Longest wait for input per loop iteration, ms (the loop runs at least this often).
LOOP_WAIT_MS = 1
#: Most bytes read per loop iteration (bounds one iteration's time).
READ_BUDGET = 512
