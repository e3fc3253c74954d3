"""Helpers for launch-free rclpy node tests: bounded spinning, collectors, clean teardown."""

from __future__ import annotations

import ast
import errno
import os
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parent.parent


def setup_executables(text: str | None = None) -> dict[str, Any]:
    """setup.py's EXECUTABLES table (node name -> (entry point, schema)), read without running
    setup.py; ``text``: another setup.py's source (a planted one)."""
    tree = ast.parse(text if text is not None else (ROOT / "setup.py").read_text())
    for node in tree.body:
        if isinstance(node, ast.Assign) and getattr(node.targets[0], "id", "") == "EXECUTABLES":
            return ast.literal_eval(node.value)
    raise AssertionError("setup.py has no EXECUTABLES")


def node_class(entry: str) -> type:
    """The rclpy Node subclass defined by the module of a ``module:main`` entry point."""
    import importlib
    import inspect

    from rclpy.node import Node

    module = importlib.import_module(entry.split(":")[0])
    classes = [c for _, c in inspect.getmembers(module, inspect.isclass)
               if issubclass(c, Node) and c.__module__ == module.__name__]
    assert len(classes) == 1, f"{module.__name__}: node classes {classes}"
    return classes[0]


def ros_available() -> bool:
    """True when rclpy imports (the ROS wheels are installed)."""
    try:
        import rclpy  # noqa: F401
    except ImportError:
        return False
    return True


class FullDisk:
    """A raw file whose writes fail with ENOSPC once ``room`` bytes were written (part of the
    failing write goes through first, as a real full disk does)."""

    def __init__(self, f, room: int) -> None:
        self.f, self.room = f, room

    def write(self, data) -> int:
        if len(data) > self.room:
            if self.room:
                n = self.f.write(data[:self.room])
                self.room -= n
                return n
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
        self.room -= len(data)
        return self.f.write(data)

    def __getattr__(self, name):
        return getattr(self.f, name)


class Collector:
    """Subscription callback that stores every message with its receive time (monotonic s)."""

    def __init__(self) -> None:
        self.msgs: list[Any] = []
        self.times: list[float] = []
        self._lock = threading.Lock()

    def __call__(self, msg: Any) -> None:
        with self._lock:
            self.msgs.append(msg)
            self.times.append(time.monotonic())

    def __len__(self) -> int:
        return len(self.msgs)

    @property
    def last(self) -> Any:
        return self.msgs[-1] if self.msgs else None


class RosHarness:
    """Nodes and an executor on one Context; spin with bounds; destroy all at close()."""

    def __init__(self, context: Any, threads: int = 2) -> None:
        from rclpy.executors import MultiThreadedExecutor

        self.context = context
        self.executor = MultiThreadedExecutor(num_threads=threads, context=context)
        self.nodes: list[Any] = []
        self._on_close: list[Callable[[], None]] = []

    def on_close(self, callback: Callable[[], None]) -> None:
        """Run ``callback`` first thing in :meth:`close` (stop a helper thread, say)."""
        self._on_close.append(callback)

    def add(self, node: Any) -> Any:
        """Add an existing node (created with context=self.context) to the executor."""
        self.nodes.append(node)
        self.executor.add_node(node)
        return node

    def node(self, name: str, **kwargs: Any) -> Any:
        """Create a plain helper node on this context."""
        from rclpy.node import Node

        return self.add(Node(name, context=self.context, **kwargs))

    def subscribe(self, node: Any, msg_type: Any, topic: str, qos: Any = 10) -> Collector:
        """Subscribe ``node`` to ``topic`` and return the collector of its messages."""
        col = Collector()
        node.create_subscription(msg_type, topic, col, qos)
        return col

    def spin_for(self, seconds: float) -> None:
        """Spin the executor for ``seconds`` of wall time."""
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            self.executor.spin_once(timeout_sec=min(0.01, max(0.0, end - time.monotonic())))

    def spin_until(self, predicate: Callable[[], bool], timeout: float) -> bool:
        """Spin until ``predicate()`` is true or ``timeout`` s pass; returns the predicate."""
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            if predicate():
                return True
            self.executor.spin_once(timeout_sec=0.01)
        return bool(predicate())

    def call(self, client: Any, request: Any, timeout: float = 10.0) -> Any:
        """Call a service and spin until the response arrives (None on timeout)."""
        if not self.spin_until(lambda: client.service_is_ready(), timeout):
            return None
        future = client.call_async(request)
        self.spin_until(future.done, timeout)
        return future.result() if future.done() else None

    def close(self, timeout: float = 5.0) -> None:
        """Stop the executor, wait (bounded) for callbacks still running in its worker threads,
        then destroy every node. (rclpy's ``shutdown`` does not wait for them: a callback that
        outlived its node failed with "cannot use Destroyable" at the end of a test.)"""
        for callback in self._on_close:
            callback()
        self.executor.shutdown(timeout_sec=timeout)
        running = list(getattr(self.executor, "_futures", []))  # MultiThreadedExecutor's tasks
        end = time.monotonic() + timeout
        while any(not f.done() for f in running) and time.monotonic() < end:
            time.sleep(0.005)  # bounded wait for worker threads (no event to wait on)
        for n in self.nodes:
            n.destroy_node()
        self.nodes.clear()


def ros_env(**extra: str) -> dict[str, str]:
    """Environment for a node subprocess on this test process's domain, localhost only."""
    env = dict(os.environ)
    env.update(extra)
    return env


def start_process(args: list[str], cwd: str | os.PathLike | None = None,
                  **extra_env: str) -> subprocess.Popen:
    """Start ``python -m <module> ...`` style process with the test's ROS environment."""
    return subprocess.Popen([sys.executable, *args], env=ros_env(**extra_env), cwd=cwd,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


@contextmanager
def node_process(args: list[str], cwd: str | os.PathLike | None = None,
                 **extra_env: str) -> Iterator[subprocess.Popen]:
    """:func:`start_process` for a ``with`` block: killed (and reaped) if still running at the
    end of the block, whatever happened inside it."""
    proc = start_process(args, cwd=cwd, **extra_env)
    try:
        yield proc
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()


def wait_process(proc: subprocess.Popen, timeout: float = 60.0) -> tuple[int, str, str]:
    """Wait for a process to exit by itself (kill after ``timeout``): (code, stdout, stderr)."""
    try:
        out, err = proc.communicate(timeout=timeout)
    except subprocess.TimeoutExpired:
        proc.kill()
        out, err = proc.communicate()
    return proc.returncode, out, err


def stop_process(proc: subprocess.Popen, timeout: float = 10.0) -> tuple[int, str, str]:
    """SIGINT a node process, wait (kill after ``timeout``), return (code, stdout, stderr)."""
    import signal

    if proc.poll() is None:
        proc.send_signal(signal.SIGINT)
    return wait_process(proc, timeout)
