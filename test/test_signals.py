"""StopFlag: a process's stop on SIGINT / SIGTERM whose handler takes no lock."""

from __future__ import annotations

import os
import signal
import threading

from halo_ros.core.signals import StopFlag


def test_a_signal_sets_the_flag_and_ends_a_wait_in_another_thread():
    stop = StopFlag()
    old = {sig: signal.getsignal(sig) for sig in (signal.SIGINT, signal.SIGTERM)}
    got: list[bool] = []
    try:
        stop.install()
        waiter = threading.Thread(target=lambda: got.append(stop.wait(30.0)))
        waiter.start()
        assert not stop.is_set and not stop.wait(0.0)
        os.kill(os.getpid(), signal.SIGTERM)
        waiter.join(10.0)
        assert got == [True] and stop.is_set and stop.signal == signal.SIGTERM
        assert stop.wait(30.0)   # stays set: returns at once
    finally:
        for sig, handler in old.items():
            signal.signal(sig, handler)


def test_the_handler_sets_the_flag_while_its_own_thread_is_inside_wait():
    """The handler runs on the main thread, here while that thread is in ``wait`` (what a
    ``threading.Event`` handler could deadlock on): it returns, and the wait ends set."""
    stop = StopFlag()
    fired = threading.Timer(0.05, lambda: os.kill(os.getpid(), signal.SIGINT))
    old = {sig: signal.getsignal(sig) for sig in (signal.SIGINT, signal.SIGTERM)}
    try:
        stop.install()
        fired.start()
        assert stop.wait(30.0) and stop.signal == signal.SIGINT
    finally:
        fired.cancel()
        for sig, handler in old.items():
            signal.signal(sig, handler)


def test_set_without_a_signal():
    stop = StopFlag()
    stop.set()
    assert stop.is_set and stop.wait(0.0) and stop.signal is None
