"""WorkerService: a long callback holds no executor thread, and destroy() lets the answer it is
working on go out before the server is freed."""

import threading

import pytest

pytest.importorskip("rclpy")

from rclpy.experimental import EventsExecutor
from rclpy.node import Node
from std_srvs.srv import Trigger

from halo_ros.nodes.worker_service import WorkerService

NAME = "mission/start"  # a public Trigger service (its QoS from the interface table)


class Server:
    """A node on its own EventsExecutor thread (as :func:`halo_ros.nodes.common.spin` runs
    one) with a WorkerService whose callback waits for :attr:`release`, and a 100 Hz timer."""

    def __init__(self, ros):
        self.release, self.started = threading.Event(), threading.Event()
        self.ticks = 0
        self.node = Node("ws_server", context=ros.context)
        self.service = WorkerService(self.node, NAME, self._slow)
        self.node.create_timer(0.01, self._tick)
        self.executor = EventsExecutor(context=ros.context)
        self.executor.add_node(self.node)
        self._run = True
        self._thread = threading.Thread(target=self._spin, daemon=True)
        self._thread.start()
        ros.on_close(self.close)

    def _slow(self, request, response):
        self.started.set()
        assert self.release.wait(30.0)
        response.success, response.message = True, "done"
        return response

    def _tick(self):
        self.ticks += 1

    def _spin(self):
        while self._run:
            self.executor.spin_once(timeout_sec=0.05)

    def close(self):
        self.release.set()
        self._run = False
        self._thread.join(5.0)
        self.executor.shutdown()
        self.executor = None  # gone before the server is freed, as at the end of spin()
        self.service.destroy()
        self.node.destroy_node()


def call_held(ros):
    """A server and the future of a request whose callback has started and waits for
    ``server.release``."""
    server = Server(ros)
    cli = ros.node("ws_client").create_client(Trigger, NAME)
    assert ros.spin_until(cli.service_is_ready, 30.0)
    future = cli.call_async(Trigger.Request())
    assert ros.spin_until(server.started.is_set, 30.0)
    return server, future


def test_a_long_callback_holds_no_executor_thread(ros):
    server, future = call_held(ros)
    n = server.ticks
    assert ros.spin_until(lambda: server.ticks >= n + 10, 30.0)  # the one thread still runs
    assert not future.done()
    server.release.set()
    assert ros.spin_until(future.done, 30.0)
    assert future.result().success and future.result().message == "done"


def test_destroy_waits_for_the_answer_being_worked_on(ros):
    server, future = call_held(ros)
    ended = {}
    destroyer = threading.Thread(target=lambda: ended.setdefault("ok", server.service.destroy()))
    destroyer.start()
    destroyer.join(0.3)
    assert destroyer.is_alive()  # the callback still runs: the server is not freed under it
    server.release.set()
    destroyer.join(10.0)
    assert ended == {"ok": True}
    assert ros.spin_until(future.done, 30.0)  # sent before the handle was freed
    assert future.result().message == "done"
