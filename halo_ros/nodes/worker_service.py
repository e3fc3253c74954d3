"""A service server whose callback runs on a thread of its own, off the node's executor.

rclpy runs a service callback in the executor and sends its return value as the response, so
a callback that takes long holds an executor thread for as long. :class:`WorkerService` is the
same server (name, type and QoS of the public service, through rcl) as a
:class:`~rclpy.waitable.Waitable` of the node: the executor only takes each request and queues
it; one worker thread answers the requests in turn (``callback(request, response) ->
response``) and sends each response itself. A node with a long callback can then run on one
executor thread (the single-threaded EventsExecutor of :func:`halo_ros.nodes.common.spin`)
and keep serving its subscriptions and timers while the callback runs.

:meth:`WorkerService.destroy` (call it before the node is destroyed, after telling the callback
to finish) stops taking requests, waits for the worker to send the answer it is working on,
then frees the server: no response is sent through a destroyed handle.
"""

from __future__ import annotations

import queue
import threading
from collections.abc import Callable
from typing import Any

from rclpy.exceptions import InvalidHandle
from rclpy.impl.implementation_singleton import rclpy_implementation as _rclpy
from rclpy.type_support import check_is_valid_srv_type
from rclpy.waitable import NumberOfEntities, Waitable

from halo_ros.nodes import interfaces as itf

#: s :meth:`WorkerService.destroy` waits for the worker by default.
JOIN_TIMEOUT = 5.0


class WorkerService(Waitable):
    """Server of the public service ``name`` (type and QoS from
    :data:`halo_ros.nodes.interfaces.SERVICES`); ``callback(request, response)`` runs on the
    worker thread and returns the response. An exception it raises is logged and that request
    gets no answer."""

    def __init__(self, node: Any, name: str, callback: Callable[[Any, Any], Any],
                 callback_group: Any = None) -> None:
        super().__init__(callback_group or node.default_callback_group)
        s = itf.SERVICES[name]
        check_is_valid_srv_type(s.type)
        self.srv_type = s.type
        self.callback = callback
        self._logger = node.get_logger()
        with node.handle:
            self._handle: Any = _rclpy.Service(node.handle, s.type, name,
                                               s.qos().get_c_qos_profile())
        self._srv: Any = self._handle  # None once destroyed
        self._index: int | None = None
        self._requests: queue.SimpleQueue[tuple[Any, Any] | None] = queue.SimpleQueue()
        self._lock = threading.Lock()  # send vs destroy
        self._closed = False
        self._worker = threading.Thread(target=self._work, name=f"service {name}", daemon=True)
        self._worker.start()
        self._node = node
        node.add_waitable(self)

    @property
    def service_name(self) -> str:
        """The resolved service name."""
        with self._handle:
            return str(self._handle.name)

    # ------------------------------------------------------------------ worker
    def _work(self) -> None:
        while (item := self._requests.get()) is not None:
            request, header = item
            try:
                response = self.callback(request, self.srv_type.Response())
            except Exception as exc:  # noqa: BLE001 - the worker serves the next request
                self._logger.error(f"service callback failed, no answer sent: {exc!r}")
                continue
            self._send(response, header)

    def _send(self, response: Any, header: Any) -> None:
        request_id = getattr(header, "request_id", header)  # rmw_service_info_t or the id
        with self._lock:
            if self._srv is None:
                return
            try:
                with self._srv:
                    self._srv.service_send_response(response, request_id)
            except (InvalidHandle, _rclpy.RCLError) as exc:  # the context is shutting down
                self._logger.debug(f"response not sent: {exc}")

    # ------------------------------------------------------------------ Waitable
    def __enter__(self) -> None:
        self._handle.__enter__()

    def __exit__(self, t: object, v: object, tb: object) -> None:
        self._handle.__exit__(t, v, tb)

    def add_to_wait_set(self, wait_set: Any) -> None:
        self._index = wait_set.add_service(self._handle)

    def is_ready(self, wait_set: Any) -> bool:
        return self._index is not None and wait_set.is_ready("service", self._index)

    def take_data(self) -> tuple[Any, Any] | None:
        with self._lock:
            if self._srv is None:
                return None
            with self._srv:
                request, header = self._srv.service_take_request(self.srv_type.Request)
        return None if request is None else (request, header)

    async def execute(self, taken_data: tuple[Any, Any] | None) -> None:
        if taken_data is not None and not self._closed:
            self._requests.put(taken_data)

    def get_num_entities(self) -> NumberOfEntities:
        return NumberOfEntities(num_services=1)

    # ------------------------------------------------------------------ teardown
    def destroy(self, timeout: float = JOIN_TIMEOUT) -> bool:
        """Leave the node's wait sets, let the worker finish the request it is answering (at
        most ``timeout`` s; queued ones are dropped), free the server. True if the worker
        ended in time."""
        if self._closed:
            return not self._worker.is_alive()
        self._closed = True
        self._node.remove_waitable(self)
        while True:  # drop the queued requests: only the running one is answered
            try:
                self._requests.get_nowait()
            except queue.Empty:
                break
        self._requests.put(None)
        self._worker.join(timeout)
        with self._lock:
            self._srv.destroy_when_not_in_use()
            self._srv = None
        return not self._worker.is_alive()
