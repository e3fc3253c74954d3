"""The firmware's main loop: pins, hardware watchdog, link, :class:`halo_board.Board`.

``run()`` never returns on the board. At boot: the IMU (``IMU``; one that does not answer
leaves the board without it: the command watchdog then cuts the motors). Each iteration: read
what arrived (at most ``READ_BUDGET`` bytes, waiting at most ``LOOP_WAIT_MS``), step the board
(IMU samples, failsafe), write its frames, feed the hardware watchdog. A loop stalled for
``WDT_TIMEOUT_MS`` resets the RP2040, which leaves every pin an input (no ESC pulses, magnets
off) until the new boot; an exception in the loop turns the outputs off and resets at once.
"""

import halo_board
import halo_config
import halo_imu
import machine

try:
    import utime as time
except ImportError:  # a MicroPython build without the u-aliases
    import time

#: µs without input after which a partial frame is dropped (the bridge's serial idle flush).
IDLE_FLUSH_US = 50000


class UsbLink:
    """The USB CDC serial port (the REPL's): raw bytes, Ctrl-C does not interrupt."""

    def __init__(self):
        import select
        import sys

        import micropython
        micropython.kbd_intr(-1)  # 0x03 is a data byte here, not KeyboardInterrupt
        self.inp = sys.stdin.buffer
        self.outp = sys.stdout.buffer
        self.poll = select.poll()
        self.poll.register(sys.stdin, select.POLLIN)

    def read(self, wait_ms, budget):
        if not self.poll.poll(wait_ms):
            return b""
        buf = bytearray()
        while len(buf) < budget and self.poll.poll(0):
            buf += self.inp.read(1)
        return bytes(buf)

    def write(self, data):
        self.outp.write(data)


class UartLink:
    """A hardware UART: ``spec`` = (id, tx pin, rx pin, baud)."""

    def __init__(self, spec):
        uid, tx, rx, baud = spec
        self.uart = machine.UART(uid, baudrate=baud, tx=machine.Pin(tx), rx=machine.Pin(rx),
                                 rxbuf=1024)

    def read(self, wait_ms, budget):
        if not self.uart.any():
            time.sleep_ms(wait_ms)
            if not self.uart.any():
                return b""
        return self.uart.read(min(self.uart.any(), budget)) or b""

    def write(self, data):
        self.uart.write(data)


def maintenance_requested(cfg):
    """Is the maintenance jumper (``MAINTENANCE_PIN`` to ground) fitted?"""
    if cfg.MAINTENANCE_PIN is None:
        return False
    pin = machine.Pin(cfg.MAINTENANCE_PIN, machine.Pin.IN, machine.Pin.PULL_UP)
    return pin.value() == 0


def open_imu(cfg):
    """The IMU of ``cfg.IMU`` (:class:`halo_imu.Mpu6050`), or None: none configured or none
    answering."""
    spec = getattr(cfg, "IMU", None)
    if spec is None:
        return None
    try:
        i2c = machine.I2C(spec["i2c"], sda=machine.Pin(spec["sda"]),
                          scl=machine.Pin(spec["scl"]), freq=spec["freq"])
        return halo_imu.Mpu6050(i2c, spec["address"], spec["axes"], cfg.PARAMS["imu_rate"])
    except OSError:
        return None


def run(link=None, cfg=halo_config, booted=None):
    """Boot the board and loop forever. ``link``: an object with read(wait_ms, budget) and
    write(bytes), default the ``cfg.LINK`` port; ``booted``: called with the new Board."""
    wdt_reset = machine.reset_cause() == machine.WDT_RESET
    outputs = halo_board.PicoOutputs(machine, cfg)
    wdt = machine.WDT(timeout=cfg.WDT_TIMEOUT_MS)
    if link is None:
        link = UsbLink() if cfg.LINK == "usb" else UartLink(cfg.LINK)
    imu = open_imu(cfg)
    board = halo_board.Board(cfg.PARAMS, outputs, time.ticks_us(), time.ticks_diff,
                             joint_start=cfg.JOINT_START, wdt_reset=wdt_reset, imu=imu,
                             robot=getattr(cfg, "ROBOT", None),
                             curve=getattr(cfg, "THRUST_CURVE", None))
    if booted is not None:
        booted(board)
    wait, budget = cfg.LOOP_WAIT_MS, cfg.READ_BUDGET
    last_rx = 0
    try:
        while True:
            data = link.read(wait, budget)
            out = board.step(data, time.ticks_us())
            if out:
                link.write(out)
            wdt.feed()
            if data:
                last_rx = board.now_us
            elif board.now_us - last_rx >= IDLE_FLUSH_US:
                board.idle()  # the line went quiet: a partial frame is dropped
                last_rx = board.now_us
    except Exception:  # noqa: BLE001 - a bug must not leave the PWM running
        outputs.off()
        machine.reset()
