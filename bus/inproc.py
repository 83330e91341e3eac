"""In-process CAN bus without deep copies (``InProcBus``): the nodes of one process on one channel.

python-can's ``virtual`` interface deep-copies every frame for every
receiver (``copy.deepcopy`` of a ``can.Message``: ~15 µs) and passes it
through a ``queue.Queue`` (two locks per frame); in the in-process lockstep
benchmark that is a third of the time per crank pulse.  This bus keeps
python-can's ``BusABC`` interface (``send``, ``recv``, filters, ``shutdown``)
and delivers each frame to every other member of its channel as a new
``can.Message`` (``is_rx`` set, the channel, a receive timestamp) that
shares nothing mutable with the sender's: the payload is copied (one
``bytearray`` of at most 64 bytes), the object's slots are set as
``Message``'s own constructor sets them (``_copy``), and it goes into a ``collections.deque`` (append/popleft are
atomic in CPython).  ``recv(timeout)`` waits on a condition variable when
the deque is empty, so several threads may share a channel; the lockstep
benchmark drives both nodes from one thread with ``recv(0)``.

Semantics as python-can's virtual bus: no echo of one's own frames unless
``receive_own_messages``; frames sent before a member joined are not
delivered to it; ``timestamp`` is the send time (``time.time()``) unless
``preserve_timestamps``.

``CaptureBus`` stands in for a node's bus where one node is fed frame by
frame (replay, random feeds, tests): it keeps ``(identifier, payload)`` of
what the node sends and never delivers anything.
"""

from __future__ import annotations

import threading
import time
from collections import deque
from typing import Any

import can

__all__ = ["InProcBus", "CaptureBus"]

_channels: dict[Any, list["InProcBus"]] = {}
_lock = threading.Lock()
_time = time.time
_new = can.Message.__new__


def _copy(msg: can.Message, ts: float, channel: Any, is_rx: bool) -> can.Message:
    """The received copy of ``msg``: what ``can.Message(timestamp=ts, ...,
    data=bytearray(msg.data), channel=channel, is_rx=is_rx)`` makes (python-can's
    constructor with ``check=False`` only assigns its slots; the keyword call
    costs ~1.8 µs of the ~2.6 µs per frame), slot for slot."""
    c = _new(can.Message)
    c.timestamp = ts
    c.arbitration_id = msg.arbitration_id
    c.is_extended_id = msg.is_extended_id
    c.is_remote_frame = msg.is_remote_frame
    c.is_error_frame = msg.is_error_frame
    c.channel = channel
    c.dlc = msg.dlc
    data = msg.data
    c.data = bytearray() if data is None or msg.is_remote_frame else bytearray(data)
    c.is_fd = msg.is_fd
    c.is_rx = is_rx
    c.bitrate_switch = msg.bitrate_switch
    c.error_state_indicator = msg.error_state_indicator
    return c


class InProcBus(can.BusABC):
    """A light in-process bus (see the module docstring)."""

    def __init__(self, channel: Any = "inproc", *, receive_own_messages: bool = False,
                 preserve_timestamps: bool = False, can_filters=None, **kwargs: Any) -> None:
        self.channel_id = channel
        self.channel_info = f"in-process bus on channel {channel!r}"
        self.receive_own_messages = receive_own_messages
        self.preserve_timestamps = preserve_timestamps
        self._rx: deque[can.Message] = deque()
        self._cond = threading.Condition(threading.Lock())
        self._open = True
        with _lock:
            self._peers = _channels.setdefault(channel, [])
            self._peers.append(self)
        super().__init__(channel=channel, can_filters=can_filters, **kwargs)

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        if not self._open:
            raise can.CanOperationError("the bus is shut down")
        ts = msg.timestamp if self.preserve_timestamps else _time()
        for peer in self._peers:
            if peer is self and not self.receive_own_messages:
                continue
            peer._rx.append(_copy(msg, ts, self.channel_id, peer is not self))
            if peer._waiting:
                with peer._cond:
                    peer._cond.notify()

    _waiting = 0

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        rx = self._rx
        if rx:
            return rx.popleft(), False
        if timeout == 0:
            return None, False
        with self._cond:
            self._waiting += 1
            try:
                end = None if timeout is None else time.monotonic() + timeout
                while not rx and self._open:
                    left = None if end is None else end - time.monotonic()
                    if left is not None and left <= 0:
                        break
                    self._cond.wait(left)
            finally:
                self._waiting -= 1
        return (rx.popleft(), False) if rx else (None, False)

    def recv(self, timeout: float | None = None) -> can.Message | None:
        """``BusABC.recv`` with a fast path for queued frames: every queued
        frame that the filters reject is skipped, whatever the timeout
        (``BusABC.recv(0)`` would give up after the first rejected one)."""
        rx = self._rx
        while rx:
            msg = rx.popleft()
            if not self._filters or self._matches_filters(msg):
                return msg
        if timeout == 0:
            return None
        return super().recv(timeout)

    def shutdown(self) -> None:
        if not self._open:
            return
        self._open = False
        with _lock:
            if self in self._peers:
                self._peers.remove(self)
            if not self._peers:
                _channels.pop(self.channel_id, None)
        with self._cond:
            self._cond.notify_all()
        super().shutdown()


class CaptureBus:
    """A node's bus that keeps what the node sends and delivers nothing (module docstring)."""

    def __init__(self) -> None:
        self.sent: list[tuple[int, bytes]] = []

    def send(self, msg: can.Message, timeout: float | None = None) -> None:  # noqa: ARG002
        self.sent.append((msg.arbitration_id, bytes(msg.data)))

    def recv(self, timeout: float | None = None) -> None:  # noqa: ARG002
        return None

    def shutdown(self) -> None:
        pass
