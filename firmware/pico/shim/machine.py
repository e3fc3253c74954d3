"""MicroPython's ``machine`` for the RP2040 on CPython: the firmware's pins, recorded.

What the firmware uses, with the RP2040's rules where they bite:

- :class:`PWM` records every ``duty_ns`` with the shim clock (``utime.now_us``) per GPIO in
  ``pwm_log``; the frequency belongs to the PWM slice (GPIO ``(g >> 1) & 7``, channels A and
  B share it), so two pins of one slice at different rates show up in ``slice_freq``.
- :class:`Pin` records every output value in ``pin_log``; inputs read ``Pin.inputs`` (set by a
  test) or their pull.
- :class:`I2C` checks the RP2040's pin functions (bus 0 or 1, SDA and SCL pins of that bus) and
  talks to the devices a test or the host attaches in ``i2c_devices`` ({(bus, address): device},
  kept across resets like the chips on the board); a missing device raises OSError (ENODEV), as
  a bus without the chip NAKs.
- :class:`WDT` must be fed within its timeout: :func:`check_watchdog` (called by the host's
  supervisor, or a test) resets the board when it was not.
- A reset (:func:`reset`, the watchdog) turns every output off at that instant (GPIOs become
  inputs: no pulses, magnets off; logged as duty 0 / value 0), sets ``reset_cause()`` and
  raises :class:`ResetError` from any later call on an object of the old boot, so code that was
  running (e.g. stalled) when the board reset can never drive a pin again.
"""

import threading
from typing import ClassVar

import utime

PWRON_RESET = 1
WDT_RESET = 3


class ResetError(BaseException):
    """The board was reset: the code of the previous boot stops here."""


class _State:
    def __init__(self) -> None:
        self.lock = threading.RLock()
        self.generation = 0
        self.cause = PWRON_RESET
        self.resets: list[tuple[int, int]] = []       # (shim µs, cause)
        self.pwm_log: dict[int, list[tuple[int, int]]] = {}
        self.pin_log: dict[object, list[tuple[int, int]]] = {}
        self.slice_freq: dict[int, int] = {}
        self.pwms: list[PWM] = []
        self.pins: list[Pin] = []
        self.wdt: WDT | None = None


state = _State()


def power_on() -> None:
    """A fresh board: logs cleared, reset cause PWRON_RESET, objects of before dead."""
    with state.lock:
        state.generation += 1
        state.cause = PWRON_RESET
        state.resets, state.pwm_log, state.pin_log, state.slice_freq = [], {}, {}, {}
        state.pwms, state.pins, state.wdt = [], [], None


def _alive(obj) -> None:
    if obj._gen != state.generation:
        raise ResetError("board was reset")


def check_alive(generation: int) -> None:
    """ResetError unless the board is still in boot ``generation`` (a stalled loop's check)."""
    if generation != state.generation:
        raise ResetError("board was reset")


def generation() -> int:
    return state.generation


def _gpio(pin) -> object:
    return pin.id if isinstance(pin, Pin) else pin


class Pin:
    IN = 0
    OUT = 1
    OPEN_DRAIN = 2
    PULL_UP = 1
    PULL_DOWN = 2
    #: Input levels a test sets, by pin id (default: the pull's level).
    inputs: ClassVar[dict[object, int]] = {}

    def __init__(self, id, mode=-1, pull=-1, *, value=None) -> None:
        with state.lock:
            self._gen = state.generation
            self.id = id
            self.mode = self.IN if mode == -1 else mode
            self.pull = pull
            self._value = 0
            state.pins.append(self)
        if value is not None:
            self.value(value)

    def value(self, v=None):
        with state.lock:
            _alive(self)
            if v is None:
                if self.mode == self.IN:
                    return Pin.inputs.get(self.id, 1 if self.pull == self.PULL_UP else 0)
                return self._value
            self._value = 1 if v else 0
            state.pin_log.setdefault(self.id, []).append((utime.now_us(), self._value))
            return None

    def on(self) -> None:
        self.value(1)

    def off(self) -> None:
        self.value(0)


class PWM:
    """One PWM channel on a GPIO (duty in ns, frequency per slice)."""

    def __init__(self, pin, freq=None, duty_u16=None, duty_ns=None) -> None:
        with state.lock:
            self._gen = state.generation
            self.gpio = _gpio(pin)
            self.slice = (int(self.gpio) >> 1) & 7
            self._duty_ns = 0
            state.pwms.append(self)
        if freq is not None:
            self.freq(freq)
        if duty_ns is not None:
            self.duty_ns(duty_ns)

    def freq(self, f=None):
        with state.lock:
            _alive(self)
            if f is None:
                return state.slice_freq.get(self.slice, 0)
            if not 8 <= f <= 62_500_000:
                raise ValueError("freq out of range")
            state.slice_freq[self.slice] = int(f)
            return None

    def duty_ns(self, ns=None):
        with state.lock:
            _alive(self)
            if ns is None:
                return self._duty_ns
            f = state.slice_freq.get(self.slice, 0)
            if f <= 0:
                raise ValueError("PWM frequency not set")
            period = 1_000_000_000 // f
            self._duty_ns = max(0, min(int(ns), period))
            state.pwm_log.setdefault(self.gpio, []).append((utime.now_us(), self._duty_ns))
            return None

    def deinit(self) -> None:
        self.duty_ns(0)


#: RP2040 I2C pin functions: bus -> (SDA GPIOs, SCL GPIOs).
I2C_PINS = {0: ((0, 4, 8, 12, 16, 20, 28), (1, 5, 9, 13, 17, 21)),
            1: ((2, 6, 10, 14, 18, 22, 26), (3, 7, 11, 15, 19, 27))}
#: The chips on the I2C buses: (bus, 7-bit address) -> an object with read(reg, n) -> bytes and
#: write(reg, data) (shim/mpu6050.py has one).
i2c_devices: dict[tuple[int, int], object] = {}


class I2C:
    """An RP2040 hardware I2C controller (``readfrom_mem`` / ``writeto_mem`` / ``scan``)."""

    def __init__(self, id, *, scl=None, sda=None, freq=400_000, timeout=50_000) -> None:
        if id not in I2C_PINS:
            raise ValueError(f"I2C({id}) doesn't exist")
        sdas, scls = I2C_PINS[id]
        if sda is None or scl is None or _gpio(sda) not in sdas or _gpio(scl) not in scls:
            raise ValueError("bad SCL/SDA pin")
        with state.lock:
            self._gen = state.generation
        self.id = id
        self.freq = int(freq)

    def _device(self, addr: int):
        _alive(self)
        dev = i2c_devices.get((self.id, addr))
        if dev is None:
            raise OSError(19, "ENODEV")
        return dev

    def scan(self) -> list[int]:
        _alive(self)
        return sorted(a for b, a in i2c_devices if b == self.id)

    def readfrom_mem(self, addr: int, memaddr: int, nbytes: int) -> bytes:
        return bytes(self._device(addr).read(memaddr, nbytes))

    def writeto_mem(self, addr: int, memaddr: int, buf) -> None:
        self._device(addr).write(memaddr, bytes(buf))


class ADC:
    #: Raw 16-bit readings a test sets, by GPIO.
    values: ClassVar[dict[int, int]] = {}

    def __init__(self, pin) -> None:
        self._gen = state.generation
        self.gpio = _gpio(pin)

    def read_u16(self) -> int:
        _alive(self)
        return int(ADC.values.get(self.gpio, 0))


class WDT:
    """The hardware watchdog: reset unless fed every ``timeout`` ms (cannot be stopped)."""

    def __init__(self, id=0, timeout=5000) -> None:
        if not 1 <= timeout <= 8388:
            raise ValueError("timeout out of range (RP2040: 1 .. 8388 ms)")
        with state.lock:
            self._gen = state.generation
            self.timeout_us = int(timeout) * 1000
            self.last_feed = utime.now_us()
            self.feeds = 0
            state.wdt = self

    def feed(self) -> None:
        with state.lock:
            _alive(self)
            self.last_feed = utime.now_us()
            self.feeds += 1


def check_watchdog() -> bool:
    """Reset the board when its watchdog was not fed in time; True when it did."""
    with state.lock:
        wdt = state.wdt
        if wdt is None or utime.now_us() - wdt.last_feed <= wdt.timeout_us:
            return False
        _reset(WDT_RESET)
        return True


def _reset(cause: int) -> None:
    with state.lock:
        now = utime.now_us()
        state.resets.append((now, cause))
        for pwm in state.pwms:
            pwm._duty_ns = 0
            state.pwm_log.setdefault(pwm.gpio, []).append((now, 0))
        for pin in state.pins:
            if pin.mode == Pin.OUT:
                state.pin_log.setdefault(pin.id, []).append((now, 0))
        state.pwms, state.pins, state.wdt = [], [], None
        state.slice_freq = {}
        state.generation += 1
        state.cause = cause


def reset() -> None:
    """Reset the board (the RP2040 port reboots through the watchdog) and stop the caller."""
    _reset(WDT_RESET)
    raise ResetError("machine.reset()")


def reset_cause() -> int:
    return state.cause


def freq() -> int:
    return 125_000_000


def unique_id() -> bytes:
    return b"HALOSHIM"
