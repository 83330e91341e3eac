"""Loopback CAN hub speaking the socketcand protocol (``press hub``).

For machines without SocketCAN: a TCP server (127.0.0.1:29536 by default)
that python-can's stock ``socketcand`` client connects to, and that fans
every frame a client sends out to all OTHER clients on the same channel
name (never echoed back), in one global order, without loss.  The protocol
(handshake, ``send``, ``frame``, the stream scanner) is
bus/socketcand_protocol.py.  ``send`` is also accepted in BCM mode (before
``rawmode``), as socketcand does; frames are delivered only to clients in
raw mode.  Anything else -- bytes outside ``< >``, a command the hub does
not know, a malformed ``send``, a line longer than ``MAX_LINE`` bytes --
drops that client (logged with the reason); a client that disconnects with
half a frame in flight is dropped and the fragment discarded.

Settle delay: python-can's client reads the answer to ``rawmode`` with one
``recv(256)`` and compares it with ``"< ok >"``, so the hub holds a new
raw-mode client's frames for ``settle_s`` (default 0.1 s) after its
``< ok >``; they are queued, not lost.

Loop (one thread, ``selectors``/epoll, non-blocking sockets, TCP_NODELAY):

1. wait for readable sockets (timeout: the next scheduled event);
2. per readable client: one ``recv`` (64 KiB), parse every complete
   message, answer commands at once, collect its frames with a single
   receive timestamp for the batch;
3. fan the batch out to every other raw-mode client of the channel, at most
   ``queue_frames`` waiting per client beyond what its socket accepts; the
   surplus is dropped and counted on that client (``dropped``) -- a stuck
   reader loses frames (like a CAN controller's receive overrun) instead of
   stalling the bus;
4. after all reads, write each client's pending lines with one ``send``;
   what the kernel does not take stays queued (write interest on).

Step 3 is the only place that decides WHEN a frame reaches the others.
``Hub(bitrate=...)`` (``press hub --bitrate 1000000``) replaces it with the
emulated wire of bus/wire.py (arbitration, transmission times;
``wire_stats()``); the default path (``bitrate=None``) is untouched.

Bridges: ``Hub(bridges={hub_channel: bus})`` joins a python-can bus (a
``press_ipc`` channel: ``press hub --bridge NAME[=HUB_CHANNEL]``) to a hub
channel: the loop waits on the bus's ``fileno()`` beside the sockets, and
the frames it reads are fanned out like a client's (to every raw-mode
client of the channel), while every frame a client of the channel sends
goes to the bus too (one non-blocking ``send`` each).  So stock socketcand
clients and remote tools see a broker-free run.  The bus belongs to the
caller (shut it down after ``stop()``).

Use in-process (``with Hub(port=0) as hub: hub.port``) or as a process
(``press hub``).  The listening socket uses SO_REUSEADDR and is closed on
``stop()``, so the port is free again at exit.
"""

from __future__ import annotations

import ctypes
import errno
import logging
import selectors
import socket
import threading
import time
from collections import deque
from dataclasses import dataclass, field
from typing import Callable

import can

from .socketcand_protocol import (DEFAULT_HOST, DEFAULT_PORT, ECHO, HI, MAX_LINE, OK, ProtocolError, format_frame,
                                  parse_send, split_messages, valid_channel)
from .wire import WireEmulator

__all__ = ["Hub", "HubStats", "ClientStats", "DEFAULT_HOST", "DEFAULT_PORT", "MAX_LINE"]

log = logging.getLogger("bus.hub")

RECV_SIZE = 65536
#: Lines joined per send() when flushing a backlog (~50 KiB of frames).
FLUSH_LINES = 1024

_NEW, _BCM, _RAW = "new", "bcm", "raw"


@dataclass
class ClientStats:
    cid: int
    peer: str
    channel: str | None
    state: str
    frames_in: int
    frames_out: int
    dropped: int
    queued: int
    connected_s: float
    closed_reason: str | None = None


@dataclass
class HubStats:
    host: str
    port: int
    clients: list[ClientStats] = field(default_factory=list)   # connected now
    closed: list[ClientStats] = field(default_factory=list)    # most recent disconnections
    frames_in: int = 0        # frames received from clients
    frames_out: int = 0       # frame copies queued to receivers
    dropped: int = 0          # frame copies dropped on full queues (all clients)
    clients_total: int = 0    # connections accepted
    clients_rejected: int = 0  # clients dropped for protocol errors

    def summary(self) -> str:
        return (f"{len(self.clients)} client(s) connected, {self.clients_total} seen, "
                f"{self.clients_rejected} dropped for protocol errors; frames in {self.frames_in:,}, "
                f"out {self.frames_out:,}, dropped {self.dropped:,}")


class _Client:
    __slots__ = ("sock", "cid", "peer", "state", "channel", "inbuf", "out", "partial", "ready_at",
                 "dropped", "frames_in", "frames_out", "want_write", "closed", "t0", "reason")

    def __init__(self, sock: socket.socket, cid: int, peer: str):
        self.sock = sock
        self.cid = cid
        self.peer = peer
        self.state = _NEW
        self.channel: str | None = None
        self.inbuf = b""
        self.out: deque[bytes] = deque()  # whole lines waiting for the socket (len() = backlog)
        self.partial = b""            # rest of a line the socket took only in part (goes first)
        self.ready_at = 0.0          # monotonic time before which frames are held (settle)
        self.dropped = 0
        self.frames_in = 0
        self.frames_out = 0
        self.want_write = False
        self.closed = False
        self.t0 = time.monotonic()
        self.reason: str | None = None

    def stats(self) -> ClientStats:
        return ClientStats(self.cid, self.peer, self.channel, self.state, self.frames_in, self.frames_out,
                           self.dropped, len(self.out), time.monotonic() - self.t0, self.reason)


class _Bridge:
    """A python-can bus joined to a hub channel (see the module docstring)."""
    __slots__ = ("bus", "channel", "frames_in", "frames_out", "errors", "closed")

    def __init__(self, bus, channel: str):
        self.bus = bus
        self.channel = channel
        self.frames_in = 0          # frames read from the bus (fanned out to the clients)
        self.frames_out = 0         # client frames sent on the bus
        self.errors = 0             # sends the bus refused
        self.closed = False

    def stats(self) -> dict:
        return {"channel": self.channel, "bus": str(getattr(self.bus, "channel_info", self.bus)),
                "frames_in": self.frames_in, "frames_out": self.frames_out, "errors": self.errors}


def _set_thread_timer_slack(ns: int) -> bool:
    """prctl(PR_SET_TIMERSLACK) for the calling thread (Linux); False where unavailable."""
    try:
        libc = ctypes.CDLL(None, use_errno=True)
        return libc.prctl(29, ctypes.c_ulong(ns), 0, 0, 0) == 0
    except (OSError, AttributeError):
        return False


class Hub:
    """The socketcand-protocol fan-out hub (see the module docstring)."""

    def __init__(self, host: str = DEFAULT_HOST, port: int = DEFAULT_PORT, *, queue_frames: int = 65536,
                 settle_s: float = 0.1, max_line: int = MAX_LINE, clock: Callable[[], float] = time.time,
                 keep_closed: int = 100, bitrate: int | None = None, bridges: dict | None = None):
        if not 0 <= port <= 65535:
            raise ValueError(f"hub port {port} is out of range (allowed 0 .. 65535)")
        if queue_frames < 1:
            raise ValueError(f"queue_frames {queue_frames} must be >= 1")
        if bitrate is not None and not (isinstance(bitrate, int) and 1_000 <= bitrate <= 1_000_000):
            raise ValueError(f"wire emulation bitrate {bitrate!r} is out of range (allowed 1000 .. 1000000 "
                             f"bit/s, classic CAN)")
        self.bitrate = bitrate
        self._wire = None
        if bitrate is not None:
            self._wire = WireEmulator(bitrate, queue_frames, self._wire_done)
            self._deliver = self._wire_enqueue      # step 3 becomes the emulated wire
        self.host = host
        self._port = port
        self.queue_frames = queue_frames
        self.settle_s = settle_s
        self.max_line = max_line
        self.clock = clock          # receive timestamps (wall clock, like socketcand)
        self.keep_closed = keep_closed
        self._listener: socket.socket | None = None
        self._sel: selectors.BaseSelector | None = None
        self._wake_r: socket.socket | None = None
        self._wake_w: socket.socket | None = None
        self._thread: threading.Thread | None = None
        self._stopping = False
        self._running = threading.Event()
        self._clients: dict[int, _Client] = {}
        self._channels: dict[str, list[_Client]] = {}   # raw-mode receivers per channel
        self._dirty: set[_Client] = set()
        self._settling: set[_Client] = set()
        self._closed: list[ClientStats] = []
        self._next_cid = 1
        self.frames_in = 0
        self.frames_out = 0
        self.dropped = 0
        self.clients_total = 0
        self.clients_rejected = 0
        self.error: BaseException | None = None
        for ch in bridges or {}:
            if not valid_channel(ch.encode("ascii", "replace")):
                raise ValueError(f"bridge hub channel {ch!r} is not a valid socketcand channel name")
        self._bridges: dict[str, _Bridge] = {ch: _Bridge(b, ch) for ch, b in (bridges or {}).items()}

    # -- life cycle ---------------------------------------------------------
    @property
    def port(self) -> int:
        """The bound port (the real one when constructed with port 0)."""
        return self._port

    def bind(self) -> int:
        if self._listener is not None:
            return self._port
        ls = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        ls.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            ls.bind((self.host, self._port))
            ls.listen(128)
        except OSError:
            ls.close()
            raise
        ls.setblocking(False)
        self._listener = ls
        self._port = ls.getsockname()[1]
        # the wire needs sub-millisecond timeouts (epoll's are whole milliseconds)
        self._sel = selectors.SelectSelector() if self.bitrate else selectors.DefaultSelector()
        self._wake_r, self._wake_w = socket.socketpair()
        self._wake_r.setblocking(False)
        self._wake_w.setblocking(False)
        self._sel.register(ls, selectors.EVENT_READ, "listener")
        self._sel.register(self._wake_r, selectors.EVENT_READ, "wake")
        for br in self._bridges.values():
            self._sel.register(br.bus.fileno(), selectors.EVENT_READ, br)
        return self._port

    def start(self) -> int:
        """Bind and serve in a background thread; returns the bound port."""
        port = self.bind()
        self._thread = threading.Thread(target=self.serve_forever, name=f"press-hub:{port}", daemon=True)
        self._thread.start()
        self._running.wait(5.0)
        return port

    def serve_forever(self) -> None:
        """Run the loop in the calling thread until ``stop()``."""
        self.bind()
        self._running.set()
        try:
            self._loop()
        except BaseException as exc:  # keep the reason for stop()/the CLI
            self.error = exc
            log.exception("hub loop failed")
            raise
        finally:
            self._close_all()

    def stop(self, timeout: float = 5.0) -> None:
        """Stop the loop, close every socket (the port is free afterwards)."""
        self._stopping = True
        if self._wake_w is not None:
            try:
                self._wake_w.send(b"x")
            except OSError:
                pass
        if self._thread is not None and self._thread is not threading.current_thread():
            self._thread.join(timeout)
            self._thread = None
        elif not self._running.is_set():
            self._close_all()

    def __enter__(self) -> "Hub":
        self.start()
        return self

    def __exit__(self, *exc) -> None:
        self.stop()

    def _close_all(self) -> None:
        for c in list(self._clients.values()):
            self._drop(c, "hub stopped", error=False)
        for s in (self._listener, self._wake_r, self._wake_w):
            if s is not None:
                try:
                    s.close()
                except OSError:
                    pass
        if self._sel is not None:
            self._sel.close()
        self._listener = self._wake_r = self._wake_w = None
        self._sel = None
        self._running.clear()

    # -- statistics ----------------------------------------------------------
    def stats(self) -> HubStats:
        return HubStats(self.host, self._port, [c.stats() for c in list(self._clients.values())],
                        list(self._closed), self.frames_in, self.frames_out, self.dropped, self.clients_total,
                        self.clients_rejected)

    def ready_clients(self, channel: str | None = None) -> int:
        """Raw-mode clients (of ``channel``, or of any) past their settle delay:
        frames sent now reach them at once."""
        chans = [channel] if channel is not None else list(self._channels)
        return sum(1 for ch in chans for c in list(self._channels.get(ch, ())) if not c.ready_at and not c.closed)

    # -- the loop ------------------------------------------------------------
    def _loop(self) -> None:
        sel = self._sel
        assert sel is not None
        wire = self._wire
        if self.bitrate:
            _set_thread_timer_slack(1)
        while not self._stopping:
            timeout = None
            if self._settling:
                timeout = max(0.0, min(c.ready_at for c in self._settling) - time.monotonic())
            if wire is not None:
                end = wire.next_end()
                if end is not None:
                    t = max(0.0, end - time.monotonic())
                    timeout = t if timeout is None else min(timeout, t)
            for key, mask in sel.select(timeout):
                obj = key.data
                if obj == "listener":
                    self._accept()
                elif obj.__class__ is _Bridge:
                    self._read_bridge(obj)
                elif obj == "wake":
                    try:
                        self._wake_r.recv(4096)  # type: ignore[union-attr]
                    except OSError:
                        pass
                elif not obj.closed:
                    if mask & selectors.EVENT_READ:
                        self._read(obj)
                    if mask & selectors.EVENT_WRITE and not obj.closed:
                        self._dirty.add(obj)
            if self._settling:
                now = time.monotonic()
                for c in [c for c in self._settling if c.ready_at <= now]:
                    self._settling.discard(c)
                    c.ready_at = 0.0
                    if c.out or c.partial:
                        self._dirty.add(c)
            if wire is not None and wire.wires:
                wire.run(time.monotonic())
            if self._dirty:
                dirty, self._dirty = self._dirty, set()
                for c in dirty:
                    if not c.closed and not c.ready_at:
                        self._flush(c)

    def _accept(self) -> None:
        assert self._listener is not None and self._sel is not None
        while True:
            try:
                sock, addr = self._listener.accept()
            except (BlockingIOError, InterruptedError):
                return
            except OSError as exc:  # e.g. EMFILE: keep serving the others
                log.warning("accept failed: %s", exc)
                return
            sock.setblocking(False)
            sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            c = _Client(sock, self._next_cid, f"{addr[0]}:{addr[1]}")
            self._next_cid += 1
            self.clients_total += 1
            self._clients[c.cid] = c
            self._sel.register(sock, selectors.EVENT_READ, c)
            log.info("client %d connected from %s", c.cid, c.peer)
            self._send_control(c, HI)

    def _read(self, c: _Client) -> None:
        try:
            data = c.sock.recv(RECV_SIZE)
        except (BlockingIOError, InterruptedError):
            return
        except OSError as exc:
            self._drop(c, f"receive failed: {exc.strerror or exc}", error=True)
            return
        if not data:
            rest = c.inbuf.strip()
            if rest:
                self._drop(c, f"disconnected mid-message ({len(rest)} bytes discarded)", error=True)
            else:
                self._drop(c, "disconnected", error=False)
            return
        buf = c.inbuf + data if c.inbuf else data
        frames: list[tuple[int, bool, bytes]] = []
        try:
            pos = self._parse(c, buf, frames)
        except ProtocolError as exc:
            if frames:
                self._deliver(c, frames)
            self._drop(c, str(exc), error=True)
            return
        c.inbuf = buf[pos:]
        if frames:
            self._deliver(c, frames)

    def _parse(self, c: _Client, buf: bytes, frames: list) -> int:
        """Handle every complete message in ``buf``; return where the rest starts."""
        bodies, pos, err = split_messages(buf, True, self.max_line)
        for body in bodies:
            parts = body.split()
            if parts and parts[0] == b"send":
                if c.state is _NEW:
                    raise ProtocolError("send before open")
                frames.append(parse_send(parts))
                c.frames_in += 1
            else:
                self._command(c, parts, body)
        if err is not None:
            raise err
        return pos

    def _command(self, c: _Client, parts: list[bytes], body: bytes) -> None:
        if not parts:
            raise ProtocolError("empty message")
        cmd = parts[0]
        if cmd == b"open" and c.state is _NEW and len(parts) == 2:
            name = parts[1]
            if not valid_channel(name):
                raise ProtocolError(f"bad channel name {name[:40]!r}")
            c.channel = name.decode("ascii")
            c.state = _BCM
            self._send_control(c, OK)
            log.info("client %d opened channel %s", c.cid, c.channel)
        elif cmd == b"rawmode" and c.state is _BCM and len(parts) == 1:
            c.state = _RAW
            self._send_control(c, OK)
            assert c.channel is not None
            self._channels.setdefault(c.channel, []).append(c)
            if self.settle_s > 0:
                c.ready_at = time.monotonic() + self.settle_s
                self._settling.add(c)
        elif cmd == b"echo" and len(parts) == 1:
            self._send_control(c, ECHO)
        else:
            raise ProtocolError(f"unsupported command in state {c.state}: {body[:40]!r}")

    def bridge_stats(self) -> list[dict]:
        return [b.stats() for b in self._bridges.values()]

    def _read_bridge(self, br: _Bridge) -> None:
        """What the bridged bus has now (at most 256 frames a turn), fanned out as a client's batch."""
        frames = []
        recv = br.bus.recv
        for _ in range(256):
            m = recv(0)
            if m is None:
                break
            if m.is_error_frame or m.is_remote_frame or m.is_fd or m.dlc > 8:
                continue                   # the socketcand text protocol carries classic data frames
            frames.append((m.arbitration_id, m.is_extended_id, bytes(m.data).hex().upper().encode("ascii")))
        if frames:
            br.frames_in += len(frames)
            self._deliver(br, frames)

    def _to_bridge(self, ch: str, src, frames) -> None:
        br = self._bridges.get(ch)
        if br is None or br is src:
            return
        send = br.bus.send
        for can_id, ext, hexdata in frames:
            try:
                send(can.Message(arbitration_id=can_id, is_extended_id=ext, data=bytes.fromhex(hexdata.decode())))
                br.frames_out += 1
            except can.CanError as exc:
                if br.errors == 0:
                    log.warning("bridge %s: send failed: %s", ch, exc)
                br.errors += 1

    def _deliver(self, src: _Client, frames: list[tuple[int, bool, bytes]]) -> None:
        """Step 3: fan a batch out to the channel's other raw-mode clients."""
        self.frames_in += len(frames)
        if self._bridges:
            self._to_bridge(src.channel or "", src, frames)
        receivers = self._channels.get(src.channel or "", ())
        if not receivers or (len(receivers) == 1 and receivers[0] is src):
            return
        ts = b"%.6f" % self.clock()
        lines = [format_frame(can_id, ext, ts, hexdata) for can_id, ext, hexdata in frames]
        self._fan_out(src, receivers, lines)

    # -- wire emulation (bus/wire.py) -------------------------------------------
    def _wire_enqueue(self, src: _Client, frames: list[tuple[int, bool, bytes]]) -> None:
        """Step 3 with the wire: the batch becomes pending on its channel's wire."""
        self.frames_in += len(frames)
        self.dropped += self._wire.enqueue(src.channel or "", src, frames, time.monotonic())

    def _wire_done(self, ch: str, src: _Client, can_id: int, ext: bool, hexdata: bytes, end: float) -> None:
        """The frame has left the wire; fan it out stamped with its end."""
        if self._bridges:
            self._to_bridge(ch, src, [(can_id, ext, hexdata)])
        receivers = self._channels.get(ch, ())
        if not receivers or (len(receivers) == 1 and receivers[0] is src):
            return
        ts = b"%.6f" % (self.clock() - (time.monotonic() - end))   # the end, on the receive clock
        self._fan_out(src, receivers, [format_frame(can_id, ext, ts, hexdata)])

    def wire_stats(self) -> dict:
        """bus/wire.py's statistics per channel ({} without wire emulation).
        Call after ``stop()`` (or accept a racy snapshot)."""
        return self._wire.stats() if self._wire is not None else {}

    def _fan_out(self, src: _Client, receivers, lines: list[bytes]) -> None:
        k = len(lines)
        limit = self.queue_frames
        dirty = self._dirty
        for r in receivers:
            if r is src:
                continue
            out = r.out
            out.extend(lines)
            if len(out) > limit:
                if not r.ready_at:
                    self._flush(r)  # let the kernel take what it can before counting a drop
                    if r.closed:
                        continue
                excess = len(out) - limit
                if excess > 0:  # drop the newest, keep the order of what stays
                    for _ in range(excess):
                        out.pop()
                    if r.dropped == 0 or (r.dropped + excess) // 10000 > r.dropped // 10000:  # 1st, every 10k
                        log.warning("client %d (%s): queue full (%d frames), dropped %d so far", r.cid, r.peer,
                                    limit, r.dropped + excess)
                    r.dropped += excess
                    self.dropped += excess
                    r.frames_out += k - excess
                    self.frames_out += k - excess
                    dirty.add(r)
                    continue
            r.frames_out += k
            self.frames_out += k
            dirty.add(r)

    def _flush(self, c: _Client) -> None:
        """Write as much of the backlog as the socket takes, in chunks of FLUSH_LINES lines."""
        sock = c.sock
        out = c.out
        try:
            if c.partial:
                sent = sock.send(c.partial)
                c.partial = c.partial[sent:]
                if c.partial:
                    self._want_write(c, True)
                    return
            while out:
                n = min(len(out), FLUSH_LINES)
                chunk = out[0] if n == 1 else b"".join([out[i] for i in range(n)])
                sent = sock.send(chunk)
                if sent == len(chunk):
                    for _ in range(n):
                        out.popleft()
                    continue
                while sent >= len(out[0]):  # whole lines taken
                    sent -= len(out.popleft())
                if sent:
                    c.partial = out.popleft()[sent:]
                self._want_write(c, True)
                return
        except (BlockingIOError, InterruptedError):
            self._want_write(c, True)
            return
        except OSError as exc:
            self._drop(c, f"send failed: {exc.strerror or exc}",
                       error=exc.errno not in (errno.EPIPE, errno.ECONNRESET))
            return
        self._want_write(c, False)

    def _want_write(self, c: _Client, on: bool) -> None:
        if c.want_write != on and self._sel is not None:
            ev = selectors.EVENT_READ | (selectors.EVENT_WRITE if on else 0)
            self._sel.modify(c.sock, ev, c)
            c.want_write = on

    def _send_control(self, c: _Client, msg: bytes) -> None:
        """Protocol answers go out at once and alone (never batched with frames),
        unless lines are pending: then they queue behind them (never inside one)."""
        if c.partial or c.out:
            c.out.append(msg)
            self._dirty.add(c)
            return
        try:
            sent = c.sock.send(msg)
        except (BlockingIOError, InterruptedError):
            sent = 0
        except OSError as exc:
            self._drop(c, f"send failed: {exc.strerror or exc}", error=False)
            return
        if sent != len(msg):  # practically impossible on a fresh socket; keep it ordered
            c.partial = msg[sent:]
            self._dirty.add(c)

    def _drop(self, c: _Client, reason: str, *, error: bool) -> None:
        if c.closed:
            return
        c.closed = True
        c.reason = reason
        self._clients.pop(c.cid, None)
        self._settling.discard(c)
        if c.channel is not None:
            lst = self._channels.get(c.channel)
            if lst and c in lst:
                lst.remove(c)
        if self._sel is not None:
            try:
                self._sel.unregister(c.sock)
            except (KeyError, ValueError):
                pass
        try:
            c.sock.close()
        except OSError:
            pass
        if error:
            self.clients_rejected += 1
            log.warning("client %d (%s) dropped: %s", c.cid, c.peer, reason)
        else:
            log.info("client %d (%s) %s (in %d, out %d, dropped %d)", c.cid, c.peer, reason, c.frames_in,
                     c.frames_out, c.dropped)
        self._closed.append(c.stats())
        del self._closed[:-self.keep_closed]
