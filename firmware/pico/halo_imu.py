"""The link board's IMU: an MPU-6050 on I2C and the board's attitude and vertical estimate.

:class:`Mpu6050` reads gyro (rad/s) and specific force (m/s^2; +g up at rest level) in the body
frame (``base_link``, FLU) through the mounting map ``axes``: body axis k = sign(axes[k]) x
sensor axis |axes[k]| (1-based). Settings: gyro +-2000 deg/s (16.4 LSB per deg/s), accel +-8 g
(4096 LSB per g), digital low-pass 44 Hz, sample rate 1 kHz / (1 + ``SMPLRT_DIV``).

:class:`Estimator` is what the failsafe flies on (pure logic, MicroPython and CPython):

- Gyro bias: the mean of the first :data:`CALIBRATION_SAMPLES` samples whose gyro spread stays
  under :data:`STILL_SPREAD` (the board lies still after power-up); the window restarts while it
  moves. Until then the bias is 0.
- Attitude: quaternion [x, y, z, w] (world from body, yaw free), first from the accelerometer's
  gravity direction, then the bias-corrected gyro integrated with a Mahony correction toward the
  accelerometer (gain :data:`ACCEL_GAIN` 1/s, only when |a| is within :data:`ACCEL_TRUST` of g).
- Vertical: the world-vertical specific force minus a gravity reference (its low-pass,
  :data:`GRAVITY_FILTER` s, frozen during a descent: it absorbs the accelerometer's offset and
  scale error) is the vertical acceleration, integrated into the failsafe's
  ``VerticalEstimator``.
"""

import math
import struct

import halo_failsafe as fs

#: Standard gravity, m/s^2 (the accelerometer's unit).
G0 = 9.80665
ADDRESS = 0x68
WHO_AM_I = 0x75
PWR_MGMT_1 = 0x6B
SMPLRT_DIV = 0x19
CONFIG = 0x1A
GYRO_CONFIG = 0x1B
ACCEL_CONFIG = 0x1C
ACCEL_XOUT_H = 0x3B
GYRO_LSB = 16.4 * 180.0 / math.pi   # LSB per rad/s at +-2000 deg/s
ACCEL_LSB = 4096.0 / G0             # LSB per m/s^2 at +-8 g

#: Samples averaged for the gyro bias (1 s at 200 Hz).
CALIBRATION_SAMPLES = 200
#: Largest gyro spread (max - min, any axis) of a still calibration window, rad/s.
STILL_SPREAD = 0.05
#: Attitude correction toward the accelerometer, 1/s.
ACCEL_GAIN = 0.5
#: The accelerometer corrects the attitude only when |a| is within this fraction of g.
ACCEL_TRUST = 0.15
#: Gravity reference low-pass time constant, s (as long as the vertical estimate's leak).
GRAVITY_FILTER = fs.LEAK_TIME


class Mpu6050:
    """An MPU-6050 on ``i2c`` (a ``machine.I2C``) at ``address``; ``rate`` Hz sample rate.
    OSError when it does not answer or is another chip."""

    def __init__(self, i2c, address=ADDRESS, axes=(1, 2, 3), rate=200):
        self.i2c = i2c
        self.address = address
        self.axes = [(abs(a) - 1, 1.0 if a > 0 else -1.0) for a in axes]
        who = i2c.readfrom_mem(address, WHO_AM_I, 1)[0]
        if who != 0x68:
            raise OSError(f"not an MPU-6050 (WHO_AM_I 0x{who:02x})")
        for reg, value in ((PWR_MGMT_1, 0x01),                        # awake, gyro X clock
                           (SMPLRT_DIV, max(0, min(255, int(1000 // rate) - 1))),
                           (CONFIG, 0x03),                            # DLPF 44 Hz
                           (GYRO_CONFIG, 0x18),                       # +-2000 deg/s
                           (ACCEL_CONFIG, 0x10)):                     # +-8 g
            i2c.writeto_mem(address, reg, bytes([value]))

    def read(self):
        """(gyro (3,) rad/s, specific force (3,) m/s^2), body frame. OSError on a bus error."""
        ax, ay, az, _, gx, gy, gz = struct.unpack(
            ">hhhhhhh", self.i2c.readfrom_mem(self.address, ACCEL_XOUT_H, 14))
        acc = (ax / ACCEL_LSB, ay / ACCEL_LSB, az / ACCEL_LSB)
        gyr = (gx / GYRO_LSB, gy / GYRO_LSB, gz / GYRO_LSB)
        return [s * gyr[k] for k, s in self.axes], [s * acc[k] for k, s in self.axes]


def _quat_mul(a, b):
    ax, ay, az, aw = a
    bx, by, bz, bw = b
    return (aw * bx + bw * ax + ay * bz - az * by,
            aw * by + bw * ay + az * bx - ax * bz,
            aw * bz + bw * az + ax * by - ay * bx,
            aw * bw - ax * bx - ay * by - az * bz)


class Estimator:
    """The board's attitude ``quat``, bias-corrected body rates ``omega`` and vertical velocity
    (``vertical.v``) from IMU samples (module docstring); ``g`` m/s^2 the gravity the gravity
    reference starts from."""

    def __init__(self, g=G0):
        self.quat = None
        self.omega = [0.0, 0.0, 0.0]
        self.bias = [0.0, 0.0, 0.0]
        self.calibrated = False
        self._cal = None  # (min (3,), max (3,), [sum x, sum y, sum z, count])
        self.g_ref = None
        self.g = float(g)
        self.vertical = fs.VerticalEstimator()
        self.samples = 0

    def hold(self, on=True):
        """During a descent (``on``): freeze the gravity reference, stop the velocity leak."""
        self.vertical.hold(on)

    def _calibrate(self, gyro):
        lo, hi, total = self._cal or ([1e9] * 3, [-1e9] * 3, [0.0, 0.0, 0.0, 0])
        for k in range(3):
            v = gyro[k]
            lo[k] = min(lo[k], v)
            hi[k] = max(hi[k], v)
            if hi[k] - lo[k] > STILL_SPREAD:  # moving: start again from this sample
                self._cal = None
                self._calibrate(gyro)
                return
            total[k] += v
        total[3] += 1
        self._cal = (lo, hi, total)
        if total[3] >= CALIBRATION_SAMPLES:
            self.bias = [total[k] / total[3] for k in range(3)]
            self.calibrated = True
            self._cal = None

    def update(self, dt, gyro, accel):
        """One sample ``dt`` s after the previous: gyro (3,) rad/s, specific force (3,) m/s^2."""
        self.samples += 1
        if not self.calibrated:
            self._calibrate(gyro)
        w = [gyro[k] - self.bias[k] for k in range(3)]
        self.omega = w
        anorm = math.sqrt(accel[0] ** 2 + accel[1] ** 2 + accel[2] ** 2)
        if self.quat is None:
            if anorm <= 0.0:
                return
            roll = math.atan2(accel[1], accel[2])
            pitch = math.atan2(-accel[0], math.sqrt(accel[1] ** 2 + accel[2] ** 2))
            cr, sr = math.cos(0.5 * roll), math.sin(0.5 * roll)
            cp, sp = math.cos(0.5 * pitch), math.sin(0.5 * pitch)
            self.quat = (sr * cp, cr * sp, -sr * sp, cr * cp)  # R = Ry(pitch) Rx(roll)
            self.g_ref = anorm if self.g_ref is None else self.g_ref
            return
        if dt <= 0.0:
            return
        _, up = fs.tilt_of(self.quat)  # world up in the body frame, as estimated
        wc = list(w)
        if abs(anorm - self.g) <= ACCEL_TRUST * self.g:
            ex = (accel[1] * up[2] - accel[2] * up[1]) / anorm
            ey = (accel[2] * up[0] - accel[0] * up[2]) / anorm
            ez = (accel[0] * up[1] - accel[1] * up[0]) / anorm
            wc = [w[0] + ACCEL_GAIN * ex, w[1] + ACCEL_GAIN * ey, w[2] + ACCEL_GAIN * ez]
        h = 0.5 * dt
        dq = _quat_mul(self.quat, (wc[0] * h, wc[1] * h, wc[2] * h, 0.0))
        q = [a + b for a, b in zip(self.quat, dq)]  # noqa: B905 (MicroPython's zip has no strict)
        norm = math.sqrt(q[0] ** 2 + q[1] ** 2 + q[2] ** 2 + q[3] ** 2)
        self.quat = (q[0] / norm, q[1] / norm, q[2] / norm, q[3] / norm)
        _, up = fs.tilt_of(self.quat)
        a_up = up[0] * accel[0] + up[1] * accel[1] + up[2] * accel[2]  # world-vertical, m/s^2
        if self.vertical.leak:
            self.g_ref += (a_up - self.g_ref) * (1.0 - math.exp(-dt / GRAVITY_FILTER))
        self.vertical.update(dt, (a_up - self.g_ref) * dt)
