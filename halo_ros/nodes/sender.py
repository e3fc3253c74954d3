"""Subscriptions that hand each message over with the GID of the publisher that sent it.

rclpy's message info (Jazzy) carries the timestamps and sequence numbers of a message but not
its publisher's GID, which rcl's ``rmw_message_info_t`` has. The graph
(``get_publishers_info_by_topic``) cannot stand in for it: a message is taken after its
publisher matched, and possibly after it left, so the publishers in the graph at that moment
need not include the sender. :class:`SenderSubscription` takes each message itself through
rcl (``rcl_take_serialized_message``, via ctypes on the rcl library rclpy has loaded) and calls
``callback(msg, gid)``, ``gid`` the 16-byte publisher GID in hex (the form of the graph's
``endpoint_gid``; "" if the rmw reports none); ``msg`` is the view of
:data:`halo_ros.tools.cdr.VIEWS` for a type that has one (bytes that do not decode are counted
in ``undecodable`` and dropped), else the message. It is a :class:`~rclpy.waitable.Waitable` of
the node, so any executor runs it like a subscription; without a callback it is only polled
(:meth:`SenderSubscription.take`). :class:`Newest` is such a polled subscription of a public
topic, keep-last 1: an input whose newest sample is all a node needs, read when it steps,
without an executor wake-up for every message.
"""

from __future__ import annotations

import ctypes
import threading
from collections.abc import Callable
from typing import Any

from rclpy.executors import await_or_execute
from rclpy.impl.implementation_singleton import rclpy_implementation as _rclpy
from rclpy.qos import QoSProfile
from rclpy.serialization import deserialize_message
from rclpy.type_support import check_for_type_support
from rclpy.waitable import NumberOfEntities, Waitable

from halo_ros.nodes import interfaces as itf
from halo_ros.tools.cdr import VIEWS, CdrError

#: rmw's RMW_GID_STORAGE_SIZE (bytes of a GID).
GID_SIZE = 16
#: rcl's RCL_RET_OK and RCL_RET_SUBSCRIPTION_TAKE_FAILED (nothing to take).
_RET_OK, _RET_TAKE_FAILED = 0, 401
_INITIAL_CAPACITY = 64  # bytes; rmw grows the buffer for a larger message


class _Allocator(ctypes.Structure):   # rcutils_allocator_t
    _fields_ = [("allocate", ctypes.c_void_p), ("deallocate", ctypes.c_void_p),
                ("reallocate", ctypes.c_void_p), ("zero_allocate", ctypes.c_void_p),
                ("state", ctypes.c_void_p)]


class _Bytes(ctypes.Structure):       # rcutils_uint8_array_t = rmw_serialized_message_t
    _fields_ = [("buffer", ctypes.POINTER(ctypes.c_uint8)), ("buffer_length", ctypes.c_size_t),
                ("buffer_capacity", ctypes.c_size_t), ("allocator", _Allocator)]


class _Gid(ctypes.Structure):         # rmw_gid_t
    _fields_ = [("implementation_identifier", ctypes.c_char_p),
                ("data", ctypes.c_uint8 * GID_SIZE)]


class _MessageInfo(ctypes.Structure):  # rmw_message_info_t
    _fields_ = [("source_timestamp", ctypes.c_int64), ("received_timestamp", ctypes.c_int64),
                ("publication_sequence_number", ctypes.c_uint64),
                ("reception_sequence_number", ctypes.c_uint64),
                ("publisher_gid", _Gid), ("from_intra_process", ctypes.c_bool)]


def _libraries() -> tuple[Any, Any]:
    """rcl and rcutils as rclpy loaded them (dlopen of a loaded soname returns that copy)."""
    rcl, rcutils = ctypes.CDLL("librcl.so"), ctypes.CDLL("librcutils.so")
    rcl.rcl_take_serialized_message.argtypes = [
        ctypes.c_void_p, ctypes.POINTER(_Bytes), ctypes.POINTER(_MessageInfo), ctypes.c_void_p]
    rcl.rcl_take_serialized_message.restype = ctypes.c_int
    rcutils.rcutils_get_default_allocator.restype = _Allocator
    rcutils.rcutils_uint8_array_init.argtypes = [
        ctypes.POINTER(_Bytes), ctypes.c_size_t, ctypes.POINTER(_Allocator)]
    rcutils.rcutils_uint8_array_init.restype = ctypes.c_int
    rcutils.rcutils_uint8_array_fini.argtypes = [ctypes.POINTER(_Bytes)]
    rcutils.rcutils_uint8_array_fini.restype = ctypes.c_int
    return rcl, rcutils


def type_name(msg_type: type) -> str:
    """``pkg/msg/Name`` of a message class."""
    return f"{msg_type.__module__.split('.')[0]}/msg/{msg_type.__name__}"


class SenderSubscription(Waitable):
    """A subscription to ``topic`` whose callback gets ``(msg, publisher_gid_hex)``.

    ``topic`` is expanded and remapped as rclpy does; ``qos`` as for ``create_subscription``;
    ``callback`` None: not run by executors, :meth:`take` polls it. Call :meth:`destroy` before
    the node is destroyed.
    """

    def __init__(self, node: Any, msg_type: type, topic: str, qos: QoSProfile,
                 callback: Callable[[Any, str], None] | None,
                 callback_group: Any = None) -> None:
        super().__init__(callback_group or node.default_callback_group)
        check_for_type_support(msg_type)
        self.msg_type, self.callback = msg_type, callback
        self._view = VIEWS.get(type_name(msg_type))
        self.undecodable = 0  # messages whose bytes did not decode (dropped)
        self._rcl, self._rcutils = _libraries()
        with node.handle:
            self._sub: Any = _rclpy.Subscription(node.handle, msg_type, topic,
                                            qos.get_c_qos_profile())
        self._buf = _Bytes()
        allocator = self._rcutils.rcutils_get_default_allocator()
        if self._rcutils.rcutils_uint8_array_init(ctypes.byref(self._buf), _INITIAL_CAPACITY,
                                                  ctypes.byref(allocator)) != _RET_OK:
            raise MemoryError("cannot allocate a serialized-message buffer")
        self._info = _MessageInfo()
        self._lock = threading.Lock()  # take vs destroy (the buffer is shared)
        self._index: int | None = None
        self._ready = False
        self._node = node if callback is not None else None
        if self._node is not None:
            node.add_waitable(self)

    @property
    def topic_name(self) -> str:
        """The resolved topic name."""
        with self._sub:
            return self._sub.get_topic_name()

    def get_publisher_count(self) -> int:
        """How many publishers this subscription is matched with."""
        with self._sub:
            return self._sub.get_publisher_count()

    def take(self) -> tuple[Any, str] | None:
        """The next message and its publisher's GID (hex), None if there is none."""
        with self._lock:
            if self._sub is None:
                return None
            with self._sub:
                ret = self._rcl.rcl_take_serialized_message(
                    self._sub.pointer, ctypes.byref(self._buf), ctypes.byref(self._info), None)
            if ret == _RET_TAKE_FAILED:
                return None
            if ret != _RET_OK:
                raise RuntimeError(f"rcl_take_serialized_message: error {ret}")
            data = ctypes.string_at(self._buf.buffer, self._buf.buffer_length)
            gid = self._info.publisher_gid
            sender = bytes(gid.data).hex() if gid.implementation_identifier else ""
        if self._view is not None:
            try:
                return self._view(data), sender
            except CdrError:
                self.undecodable += 1
                return None
        return deserialize_message(data, self.msg_type), sender

    # ------------------------------------------------------------------ Waitable
    def __enter__(self) -> None:
        self._sub.__enter__()

    def __exit__(self, t: object, v: object, tb: object) -> None:
        self._sub.__exit__(t, v, tb)

    def add_to_wait_set(self, wait_set: Any) -> None:
        self._index = wait_set.add_subscription(self._sub)

    def is_ready(self, wait_set: Any) -> bool:
        if self._index is not None and wait_set.is_ready("subscription", self._index):
            self._ready = True
        return self._ready

    def take_data(self) -> tuple[Any, str] | None:
        self._ready = False
        return self.take()

    async def execute(self, taken_data: tuple[Any, str] | None) -> None:
        if taken_data is not None and self.callback is not None:
            await await_or_execute(self.callback, *taken_data)

    def get_num_entities(self) -> NumberOfEntities:
        return NumberOfEntities(num_subs=1)

    def destroy(self) -> None:
        """Leave the node's wait sets and free the subscription and the buffer."""
        with self._lock:
            if self._sub is None:
                return
            if self._node is not None:
                self._node.remove_waitable(self)
            self._sub.destroy_when_not_in_use()
            self._rcutils.rcutils_uint8_array_fini(ctypes.byref(self._buf))
            self._sub = None


def subscription(node: Any, name: str, callback: Callable[[Any, str], None],
                 **kw: Any) -> SenderSubscription:
    """A :class:`SenderSubscription` to the public topic ``name`` with its type and QoS
    (:mod:`halo_ros.nodes.interfaces`)."""
    t = itf.TOPICS[name]
    return SenderSubscription(node, t.type, t.spec.name, t.sub_qos(), callback, **kw)


class Newest:
    """The newest message of the public topic ``name``, polled (see the module docstring):
    keep-last 1, its type's view, taken with :meth:`take` (None when nothing came since the
    last take). Call :meth:`destroy` before the node is destroyed."""

    def __init__(self, node: Any, name: str) -> None:
        t = itf.TOPICS[name]
        qos = t.sub_qos()
        qos.depth = 1
        self._sub: SenderSubscription | None = SenderSubscription(node, t.type, t.spec.name,
                                                                  qos, None)

    def take(self) -> Any:
        """The newest message that arrived since the last take, or None."""
        newest = None
        while self._sub is not None and (got := self._sub.take()) is not None:
            newest = got[0]
        return newest

    def get_publisher_count(self) -> int:
        """How many publishers the subscription is matched with (0 once destroyed)."""
        return self._sub.get_publisher_count() if self._sub is not None else 0

    def destroy(self) -> None:
        if self._sub is not None:
            self._sub.destroy()
            self._sub = None
