"""Run the Pico firmware unchanged on CPython, on a pty, with the ``machine`` shim.

``FirmwareHost(symlink)`` makes a pty (the board's USB serial port: the bridge opens
``slave_path`` or the symlink, as it opens /dev/ttyACM0), runs ``halo_main.run`` in a thread
and a supervisor thread that checks the hardware watchdog every millisecond. A watchdog reset
boots the firmware again (``boots`` counts the boots), as the RP2040 would. ``stall(s)``
injects a stall into the firmware loop (the next read blocks for ``s`` s of shim time without
feeding the watchdog). ``imu``: the chip on the configuration's IMU bus (default an MPU-6050
lying still and level, :mod:`mpu6050`; None: no IMU chip, the failsafe cannot fly).

Command line: ``python firmware/pico/shim/host.py [--pty /tmp/halo_board]`` runs the firmware
for a bridge with ``transport: serial`` until SIGINT/SIGTERM.
"""

from __future__ import annotations

import argparse
import contextlib
import os
import select
import signal
import sys
import termios
import threading
import time
import tty
from pathlib import Path
from typing import Self

HERE = Path(__file__).resolve().parent
for _p in (HERE, HERE.parent):  # the shim modules first, then the firmware's
    if str(_p) not in sys.path:
        sys.path.insert(0, str(_p))

import halo_config
import halo_main
import machine  # the shim
import mpu6050
import utime

_DEFAULT = object()


def _raw(fd: int) -> None:
    tty.setraw(fd)
    attrs = termios.tcgetattr(fd)
    attrs[3] &= ~(termios.ECHO | termios.ICANON | termios.ISIG | termios.IEXTEN)
    termios.tcsetattr(fd, termios.TCSANOW, attrs)


class PtyPort:
    """The board's end of a pty (the master); the slave stays open so a bridge that closes or
    dies never makes the master fail. Writes that do not fit are dropped (as USB CDC drops
    them when no host reads)."""

    def __init__(self, symlink: str | None = None) -> None:
        self.master, self.slave = os.openpty()
        _raw(self.slave)
        _raw(self.master)
        os.set_blocking(self.master, False)
        self.slave_path = os.ttyname(self.slave)
        self.symlink = symlink
        if symlink:
            link = Path(symlink)
            if link.is_symlink() or link.exists():
                link.unlink()
            link.symlink_to(self.slave_path)
        self.stall_until: int | None = None   # shim µs
        self.stalls = 0
        self.tx_dropped = 0
        self.closed = False

    def read(self, wait_ms: int, budget: int) -> bytes:
        if self.stall_until is not None:
            until, self.stall_until = self.stall_until, None
            gen = machine.generation()
            while utime.now_us() < until:
                machine.check_alive(gen)  # a reset ends the stalled boot
                time.sleep(0.0005)
        if self.closed:
            return b""
        try:
            ready, _, _ = select.select([self.master], [], [], wait_ms / 1000.0)
        except (OSError, ValueError):
            return b""
        if not ready:
            return b""
        try:
            return os.read(self.master, budget)
        except (BlockingIOError, InterruptedError, OSError):
            return b""

    def write(self, data: bytes) -> None:
        view = memoryview(bytes(data))
        while view and not self.closed:
            try:
                view = view[os.write(self.master, view):]
            except (BlockingIOError, OSError):
                self.tx_dropped += len(view)
                return

    def close(self) -> None:
        self.closed = True
        for fd in (self.master, self.slave):
            with contextlib.suppress(OSError):
                os.close(fd)
        if self.symlink:
            with contextlib.suppress(OSError):
                if os.readlink(self.symlink) == self.slave_path:
                    os.unlink(self.symlink)


class FirmwareHost:
    """The firmware on a pty in this process (see the module docstring)."""

    def __init__(self, symlink: str | None = None, cfg=halo_config, imu=_DEFAULT) -> None:
        machine.power_on()
        spec = getattr(cfg, "IMU", None)
        self.imu = mpu6050.Mpu6050Device() if imu is _DEFAULT else imu
        machine.i2c_devices.clear()
        if spec is not None and self.imu is not None:
            machine.i2c_devices[(spec["i2c"], spec["address"])] = self.imu
        self.port = PtyPort(symlink)
        self.cfg = cfg
        self.boots = 0
        self.board = None            # the running boot's halo_board.Board
        self.errors: list[BaseException] = []
        self._stop = threading.Event()
        self._threads: list[threading.Thread] = []
        self.boards: list = []

    @property
    def slave_path(self) -> str:
        return self.port.slave_path

    def stall(self, seconds: float) -> None:
        """The firmware loop's next read blocks for ``seconds`` of shim time."""
        self.port.stalls += 1
        self.port.stall_until = utime.now_us() + int(seconds * 1e6)

    def start(self) -> FirmwareHost:
        for target, name in ((self._firmware, "pico-firmware"), (self._supervise, "pico-wdt")):
            t = threading.Thread(target=target, name=name, daemon=True)
            t.start()
            self._threads.append(t)
        return self

    def stop(self) -> None:
        self._stop.set()
        machine.power_on()  # the running boot stops at its next machine call
        for t in self._threads:
            t.join(timeout=2.0)
        self._threads.clear()
        self.port.close()

    def __enter__(self) -> Self:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()

    def _firmware(self) -> None:
        while not self._stop.is_set():
            self.boots += 1
            try:
                halo_main.run(link=self.port, cfg=self.cfg, booted=self._booted)
            except machine.ResetError:
                continue
            except Exception as exc:  # noqa: BLE001 - reported to the test
                self.errors.append(exc)
                return

    def _booted(self, board) -> None:
        self.board = board
        self.boards.append(board)

    def _supervise(self) -> None:
        while not self._stop.is_set():
            machine.check_watchdog()
            time.sleep(0.001)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description="HALO Pico firmware on CPython over a pty")
    ap.add_argument("--pty", default="/tmp/halo_board", help="symlink to the pty's slave")
    args = ap.parse_args(argv)
    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    host = FirmwareHost(args.pty).start()
    print(f"pico firmware on pty {host.slave_path} (link {args.pty})", flush=True)
    try:
        while not stop.wait(0.2):
            pass
    finally:
        host.stop()
        b = host.board
        if b is not None:
            print(f"pico firmware: boots {host.boots} accepted {b.accepted} rejected "
                  f"{b.rejected} watchdog trips {b.watchdog_trips}", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
