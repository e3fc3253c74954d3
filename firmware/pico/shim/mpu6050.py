"""An MPU-6050 for the ``machine`` shim's I2C bus: its registers, filled from a motion model.

``Mpu6050Device(sample)``: ``sample(t_us)`` gives (gyro (3,) rad/s, specific force (3,) m/s^2)
in the sensor frame at shim time ``t_us`` (``utime.now_us``); a read of ACCEL_XOUT_H … GYRO_ZOUT_L
encodes them with the full-scale ranges the firmware wrote (GYRO_CONFIG, ACCEL_CONFIG bits 3-4),
saturating at the int16 range as the chip does. WHO_AM_I reads 0x68. ``still(tilt)`` is a board
lying still, tilted by ``tilt`` rad about x (0: level).
"""

from __future__ import annotations

import math
import struct
from collections.abc import Callable, Sequence

import utime

G0 = 9.80665
WHO_AM_I = 0x75
GYRO_CONFIG = 0x1B
ACCEL_CONFIG = 0x1C
ACCEL_XOUT_H = 0x3B

Sample = Callable[[int], tuple[Sequence[float], Sequence[float]]]


def still(tilt: float = 0.0) -> Sample:
    """A board at rest, rolled by ``tilt`` rad: no rotation, +g along its tilted up axis."""
    acc = (0.0, G0 * math.sin(tilt), G0 * math.cos(tilt))
    return lambda t_us: ((0.0, 0.0, 0.0), acc)


class Mpu6050Device:
    """The chip (module docstring). ``reads`` counts the data reads."""

    def __init__(self, sample: Sample | None = None) -> None:
        self.sample = sample or still()
        self.regs = bytearray(128)
        self.regs[WHO_AM_I] = 0x68
        self.reads = 0

    def write(self, reg: int, data: bytes) -> None:
        for k, b in enumerate(data):
            self.regs[(reg + k) & 0x7F] = b

    def read(self, reg: int, n: int) -> bytes:
        if reg <= ACCEL_XOUT_H < reg + n:
            self.reads += 1
            gyro, acc = self.sample(utime.now_us())
            g_lsb = 131.0 / (1 << ((self.regs[GYRO_CONFIG] >> 3) & 3)) * 180.0 / math.pi
            a_lsb = 16384.0 / (1 << ((self.regs[ACCEL_CONFIG] >> 3) & 3)) / G0

            def raw(v: float, lsb: float) -> int:
                return max(-32768, min(32767, round(v * lsb)))

            data = struct.pack(">hhhhhhh", *(raw(v, a_lsb) for v in acc), 0,
                               *(raw(v, g_lsb) for v in gyro))
            self.regs[ACCEL_XOUT_H:ACCEL_XOUT_H + 14] = data
        return bytes(self.regs[reg:reg + n])
