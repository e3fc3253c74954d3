"""``run_node`` (every node executable but the bag nodes) stops cleanly on SIGINT: one landing
inside a callback that then publishes, and a second one while the node is destroyed
(``ros2 launch`` without a terminal on stdin sends each process a SIGINT after the one Ctrl-C
gives the process group). Exit 0, no traceback, no FATAL "Exception in ... callback" from the
executor."""

from __future__ import annotations

import selectors
import signal
import subprocess
import sys
import textwrap
import time

import pytest

pytestmark = pytest.mark.xdist_group("processes")

pytest.importorskip("rclpy")

from harness import ros_env

#: A node whose 100 Hz timer callback runs Python for 50 ms, then publishes (always due: the
#: main thread is in the callback nearly all the time, so a signal's Python handler runs there,
#: and a context shut down by a signal handler's thread meanwhile fails the publish) and whose
#: ``destroy_node`` runs Python for ``argv[1]`` s; it prints "spinning" at the first tick and
#: "destroying" when destroy_node starts.
BUSY_NODE = textwrap.dedent("""
    import sys
    import time

    from rclpy.node import Node
    from std_msgs.msg import UInt32

    from halo_ros.nodes.common import run_node


    def busy(seconds):
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            pass


    class Busy(Node):
        def __init__(self):
            super().__init__("busy_sigint")
            self.ticks = 0
            self.pub = self.create_publisher(UInt32, "busy_ticks", 10)
            self.timer = self.create_timer(0.01, self.tick)

        def tick(self):
            self.ticks += 1
            if self.ticks == 1:
                print("spinning", flush=True)
            busy(0.05)
            self.pub.publish(UInt32(data=self.ticks))

        def destroy_node(self):
            print("destroying", flush=True)
            busy(float(sys.argv[1]))
            super().destroy_node()


    sys.exit(run_node(Busy, sys.argv[:1]))
""")


def _wait_line(proc: subprocess.Popen, text: str, timeout: float = 60.0) -> None:
    """Read the process's stdout until a line is ``text`` (fail after ``timeout`` s)."""
    sel = selectors.DefaultSelector()
    sel.register(proc.stdout, selectors.EVENT_READ)
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if sel.select(timeout=end - time.monotonic()):
            line = proc.stdout.readline()
            assert line, f"exited before {text!r}: {proc.wait()} {proc.stderr.read()}"
            if line.strip() == text:
                return
    raise AssertionError(f"no {text!r} within {timeout} s")


def _start(destroy_seconds: float) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-c", BUSY_NODE, str(destroy_seconds)],
                            env=ros_env(), stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True)


def _finish(proc: subprocess.Popen) -> tuple[int, str]:
    try:
        _out, err = proc.communicate(timeout=30)
    except subprocess.TimeoutExpired:
        proc.kill()
        _out, err = proc.communicate()
    return proc.returncode, err


def _interrupt(destroy_time: float, second_sigint: bool) -> tuple[int, str]:
    """SIGINT a spinning busy node (``destroy_time`` s in its destroy_node), and again while
    it is destroyed if ``second_sigint``: (exit code, stderr)."""
    proc = _start(destroy_time)
    try:
        _wait_line(proc, "spinning")
        proc.send_signal(signal.SIGINT)
        _wait_line(proc, "destroying")
        if second_sigint:
            proc.send_signal(signal.SIGINT)  # within destroy_node's time
    finally:
        code, err = _finish(proc)
    return code, err


def test_a_sigint_inside_a_callback_is_a_clean_stop():
    code, err = _interrupt(0.0, second_sigint=False)
    assert code == 0, err
    assert "Exception in" not in err and "Traceback" not in err, err


def test_a_second_sigint_while_the_node_is_destroyed_is_ignored():
    code, err = _interrupt(2.0, second_sigint=True)
    assert code == 0, err
    assert "KeyboardInterrupt" not in err and "Traceback" not in err, err
