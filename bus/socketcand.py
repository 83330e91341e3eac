"""A lean socketcand client for python-can (interface ``press_socketcand``).

The same protocol and options as python-can's ``socketcand`` interface
(``channel``, ``host``, ``port``, ``tcp_tune``; raw mode), registered as a
python-can interface through the ``can.interface`` entry point, so every
python-can tool takes ``-i press_socketcand``.  Why: in the closed loop at
20 r/min (a SensorFrame and a ServoCommand every 300 µs) python-can 4.6.1's
client costs about 40 µs per frame operation on this machine -- a ``str``
receive buffer re-sliced per message, per-frame f-string debug messages, a
generator join per sent frame, a ``TCP_QUICKACK`` system call after every
read and write -- and a bare python-can ping-pong over the hub takes ~300 µs
per round trip, of which the hub and the kernel take ~125 µs
(benchmarks/bench_loop.py measures both clients).  This one:

* ``send``: one ``%``-formatted bytes line (bus/socketcand_protocol.py's
  ``format_send``: a 256-entry table of hex tokens), one ``sendall``;
* receive: one ``recv`` of up to 64 KiB (non-blocking first, ``select``
  only when the socket is empty and a timeout asks to wait), every complete
  ``< frame ID SECS.USECS DATA >`` in the bytes buffer parsed at once
  (``split_messages``, lenient: bytes outside messages skipped) into
  ``can.Message`` objects (``is_rx``, the channel, the server's timestamp),
  the incomplete tail kept for the next read; ``< error ... >`` becomes an
  error frame as in python-can; other messages (``< ok >``, ``< echo >``)
  are skipped;
* ``peer_closed``: True once the server closed the stream (python-can's
  client cannot tell; ``bus.transport.peer_closed`` asks this).

TCP_NODELAY is set with ``tcp_tune`` (default True here, as bus.transport
sets it for ``socketcand``); with Nagle off no delayed ACK holds data back,
so no ``TCP_QUICKACK`` per call.
"""

from __future__ import annotations

import select
import socket
import time
from collections import deque
from typing import Any

import can

from .socketcand_protocol import (DEFAULT_HOST, DEFAULT_PORT, HI, OK, RAWMODE, format_send, open_line, parse_error_frame,
                                  parse_frame, split_messages)

__all__ = ["PressSocketcandBus"]

_DONTWAIT = socket.MSG_DONTWAIT
_CONNECT_S = 10.0


class PressSocketcandBus(can.BusABC):
    """python-can bus for a socketcand server in raw mode (see the module docstring)."""

    def __init__(self, channel: str = "can0", host: str = DEFAULT_HOST, port: int = DEFAULT_PORT, tcp_tune: bool = True,
                 can_filters=None, **kwargs: Any) -> None:
        self.channel = channel
        self.channel_info = f"press socketcand client on {channel}@{host}:{port}"
        self._buf = b""
        self._rx: deque[can.Message] = deque()
        self._eof = False
        deadline = time.monotonic() + _CONNECT_S
        while True:
            try:
                self.socket = socket.create_connection((host, int(port)), timeout=2.0)
                break
            except OSError as exc:
                if time.monotonic() > deadline:
                    raise TimeoutError(f"cannot connect to socketcand at {host}:{port}: {exc}") from None
                time.sleep(0.05)
        if tcp_tune:
            self.socket.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        self._expect(HI)
        self.socket.sendall(open_line(channel))
        self._expect(OK)
        self.socket.sendall(RAWMODE)
        self._expect(OK)
        self.socket.settimeout(None)        # blocking sends; receives ask for MSG_DONTWAIT
        super().__init__(channel=channel, can_filters=can_filters, **kwargs)

    def _expect(self, answer: bytes) -> None:
        """Read up to and including the next ``< ... >``; it must be ``answer``
        (anything after it stays in the buffer: frames may follow at once)."""
        end = self._buf.find(b">")
        while end < 0:
            chunk = self.socket.recv(4096)
            if not chunk:
                raise can.CanInitializationError(f"socketcand closed the connection (expected {answer!r})")
            self._buf += chunk
            end = self._buf.find(b">")
        got, self._buf = self._buf[:end + 1].strip(), self._buf[end + 1:]
        if got != answer:
            raise can.CanInitializationError(f"socketcand: expected {answer!r}, got {got[:60]!r}")

    # -- receiving ----------------------------------------------------------
    def _fill(self, timeout: float | None) -> None:
        sock = self.socket
        try:
            data = sock.recv(65536, _DONTWAIT)
        except (BlockingIOError, InterruptedError):
            if timeout == 0 or self._eof:
                return
            try:
                ready, _, _ = select.select([sock], [], [], timeout)
            except (OSError, ValueError) as exc:
                raise can.CanOperationError(f"socketcand receive failed: {exc}") from exc
            if not ready:
                return
            try:
                data = sock.recv(65536, _DONTWAIT)
            except (BlockingIOError, InterruptedError):
                return
        except OSError as exc:
            raise can.CanOperationError(f"socketcand receive failed: {exc}") from exc
        if not data:
            self._eof = True
            return
        self._parse(self._buf + data if self._buf else data)

    def _parse(self, buf: bytes) -> None:
        bodies, pos, _ = split_messages(buf, strict=False)
        rx = self._rx
        ch = self.channel
        for body in bodies:
            parts = body.split()
            if not parts:
                continue
            kind = parts[0]
            if kind == b"frame" and len(parts) >= 3:
                ts, can_id, ext, data = parse_frame(parts)
                rx.append(can.Message(timestamp=ts, arbitration_id=can_id, is_extended_id=ext, data=data,
                                      dlc=len(data), channel=ch, is_rx=True))
            elif kind == b"error" and len(parts) >= 3:
                ts, can_id = parse_error_frame(parts)
                rx.append(can.Message(timestamp=ts, arbitration_id=can_id, is_error_frame=True, data=bytearray(1),
                                      dlc=1, is_extended_id=True, channel=ch, is_rx=True))
        self._buf = buf[pos:]

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        rx = self._rx
        if not rx:
            self._fill(timeout)
        return (rx.popleft(), False) if rx else (None, False)

    def recv(self, timeout: float | None = None) -> can.Message | None:
        """``BusABC.recv`` with a fast path for frames already read (no filters)."""
        rx = self._rx
        if rx and not self._filters:
            return rx.popleft()
        return super().recv(timeout)

    # -- sending --------------------------------------------------------------
    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        line = format_send(msg.arbitration_id, msg.is_extended_id, msg.data, msg.dlc)
        try:
            self.socket.sendall(line)           # blocking: a full socket buffer waits, the order is kept
        except OSError as exc:
            raise can.CanOperationError(f"socketcand send failed: {exc}") from exc

    # -- the rest -----------------------------------------------------------------
    def peer_closed(self) -> bool:
        """True once the server closed the connection (all frames before it delivered)."""
        if not self._eof and not self._rx:
            try:
                if self.socket.recv(1, socket.MSG_PEEK | _DONTWAIT) == b"":
                    self._eof = True
            except (BlockingIOError, InterruptedError):
                pass
            except OSError:
                self._eof = True
        return self._eof and not self._rx

    def fileno(self) -> int:
        return self.socket.fileno()

    def shutdown(self) -> None:
        super().shutdown()
        try:
            self.socket.close()
        except OSError:
            pass
