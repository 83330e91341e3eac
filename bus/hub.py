"""Loopback CAN hub speaking the socketcand protocol (``press hub``).

For machines without SocketCAN: a TCP server (127.0.0.1:29536 by default)
that python-can's stock ``socketcand`` client connects to, and that fans
every frame a client sends out to all OTHER clients on the same channel
name (never echoed back), in one global order, without loss.

Protocol, as python-can 4.6.1's client speaks it
(can/interfaces/socketcand/socketcand.py):

    hub -> client  ``< hi >``
    client -> hub  ``< open CHANNEL >``       hub -> ``< ok >``
    client -> hub  ``< rawmode >``            hub -> ``< ok >``
    client -> hub  ``< send ID LEN B0 B1 ... >``   (ID 3 hex digits standard,
                   8 extended; LEN and bytes hex, bytes 1-2 digits)
    hub -> client  ``< frame ID SECS.USECS DATA >`` (DATA uppercase hex, no
                   spaces; an empty frame keeps the double space)

plus ``< echo >`` (answered ``< echo >``).  ``send`` is also accepted in
BCM mode (before ``rawmode``), as socketcand does; frames are delivered only
to clients in raw mode.  Anything else -- bytes outside ``< >``, a command
the hub does not know, a malformed ``send``, a line longer than
``MAX_LINE`` bytes -- drops that client (logged with the reason); a client
that disconnects with half a frame in flight is dropped and the fragment is
discarded.  Other clients never notice.

Why the settle delay: python-can's client reads the answer to ``rawmode``
with one ``recv(256)`` and compares it with ``"< ok >"``.  Frames that
other clients send right then could land in the same read and fail the
handshake, so the hub holds a new raw-mode client's frames for ``settle_s``
(default 0.1 s) after its ``< ok >``; they are queued, not lost.

Loop (one thread, ``selectors``/epoll, non-blocking sockets, TCP_NODELAY):

1. wait for readable sockets (timeout: the next scheduled event, e.g. a
   client whose settle delay ends);
2. per readable client: one ``recv`` (64 KiB), parse every complete
   ``< ... >`` message, answer commands at once, collect its frames with a
   single receive timestamp for the batch;
3. fan the batch out: append the formatted lines to every other raw-mode
   client of the channel, at most ``queue_frames`` waiting per client
   beyond what its socket accepts (a full queue is first offered to the
   kernel); the surplus is dropped and counted on that client
   (``dropped``) -- a stuck reader loses frames (like a CAN controller's
   receive overrun) instead of stalling the bus;
4. after all reads, write each client's pending lines with one ``send``;
   what the kernel does not take stays queued (write interest on).

Step 3 is the only place that decides WHEN a frame reaches the others.

Wire emulation (``Hub(bitrate=...)``, ``press hub --bitrate 1000000``)
replaces step 3 with one emulated classic CAN bus per channel, so that a
timing run sees the latency a real bus would add:

a. a received frame is *pending* on its channel's wire from the moment the
   hub read it (its release);
b. whenever the wire is idle, the pending frame with the highest priority
   wins arbitration: the lowest identifier, a standard frame before an
   extended one with the same 11-bit base (``bus.busload`` ordering), equal
   identifiers in arrival order.  Only frames pending at the moment the wire
   went idle compete; a frame arriving at an idle wire starts at once;
c. the winner occupies the wire for its transmission time, the worst-case
   stuffed length of ``bus.busload.frame_bits`` (incl. the 3-bit
   interframe space) divided by the bitrate -- the same lengths the
   response-time analysis uses, so measured and analysed response times
   compare like with like (exact stuffing of the actual bits would be
   shorter by up to ~20 %);
d. at the end of its transmission the frame is fanned out (as in step 3)
   with that moment as its timestamp, and the wire goes idle (b again).

The wire keeps its own timeline (release, start, end in ``time.monotonic``
seconds): the loop wakes for the next end of transmission (``select`` with
microsecond timeouts, timer slack 1 ns in the hub thread), and when it wakes
late it still schedules the frames at their exact virtual times; how late
the frames actually left (wake-up lag) is measured separately.
``wire_stats()`` gives per identifier the response times (release to end of
transmission), the wire's busy time and the lag.  The default path
(``bitrate=None``) is untouched.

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

__all__ = ["Hub", "HubStats", "ClientStats", "DEFAULT_HOST", "DEFAULT_PORT", "MAX_LINE", "arbitration_key"]

log = logging.getLogger("bus.hub")

DEFAULT_HOST = "127.0.0.1"
DEFAULT_PORT = 29536
#: Longest accepted message between '<' and '>' (a CAN FD send is < 220 bytes).
MAX_LINE = 512
RECV_SIZE = 65536
#: Lines joined per send() when flushing a backlog (~50 KiB of frames).
FLUSH_LINES = 1024

_NEW, _BCM, _RAW = "new", "bcm", "raw"
_HEXDIGITS = b"0123456789abcdefABCDEF"
_LEN = {b"%X" % n: n for n in range(9)}
_CHANNEL_OK = frozenset(b"abcdefghijklmnopqrstuvwxyzABCDEFGHIJKLMNOPQRSTUVWXYZ0123456789_.-")


def _hex_table() -> dict[bytes, bytes]:
    """Every accepted spelling of a data byte token -> its 2-digit uppercase form."""
    t: dict[bytes, bytes] = {}
    for i in range(256):
        up = b"%02X" % i
        t[b"%X" % i] = up
        t[b"%x" % i] = up
        lo, hi = b"%02x" % i, up
        for a in (lo[:1], hi[:1]):
            for b in (lo[1:], hi[1:]):
                t[a + b] = up
    return t


_HEX = _hex_table()


class ProtocolError(Exception):
    """A client broke the protocol; it is dropped with this reason."""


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


def arbitration_key(can_id: int, ext: bool) -> tuple[int, int, int]:
    """CAN arbitration order (smaller wins): base id, standard before extended, full id."""
    return (can_id >> 18, 1, can_id) if ext else (can_id, 0, 0)


class _Wire:
    """One emulated bus (a channel): pending frames, the frame on the wire, statistics."""

    __slots__ = ("pending", "current", "free_at", "seq", "busy_s", "first_s", "last_s", "response",
                 "lag", "frames", "dropped")

    def __init__(self) -> None:
        # pending item: (arbitration key, seq, release, src, can_id, ext, hexdata, tx_s)
        self.pending: list[tuple] = []
        self.current: tuple | None = None     # (end, item) of the frame on the wire
        self.free_at = 0.0                    # when the wire went / goes idle (virtual time)
        self.seq = 0
        self.busy_s = 0.0
        self.first_s: float | None = None
        self.last_s = 0.0
        self.response: dict[tuple[int, bool], list[float]] = {}   # release -> end, s
        self.lag: list[float] = []            # actual fan-out time - virtual end, s
        self.frames = 0
        self.dropped = 0


def _set_thread_timer_slack(ns: int) -> bool:
    """prctl(PR_SET_TIMERSLACK) for the calling thread (Linux); False where unavailable."""
    try:
        libc = ctypes.CDLL(None, use_errno=True)
        return libc.prctl(29, ctypes.c_ulong(ns), 0, 0, 0) == 0
    except (OSError, AttributeError):
        return False


def _pct(sorted_v: list[float], q: float) -> float:
    return sorted_v[min(len(sorted_v) - 1, int(q * len(sorted_v)))]


class Hub:
    """The socketcand-protocol fan-out hub (see the module docstring)."""

    def __init__(self, host: str = DEFAULT_HOST, port: int = DEFAULT_PORT, *, queue_frames: int = 65536,
                 settle_s: float = 0.1, max_line: int = MAX_LINE, clock: Callable[[], float] = time.time,
                 keep_closed: int = 100, bitrate: int | None = None):
        if not 0 <= port <= 65535:
            raise ValueError(f"hub port {port} is out of range (allowed 0 .. 65535)")
        if queue_frames < 1:
            raise ValueError(f"queue_frames {queue_frames} must be >= 1")
        if bitrate is not None and not (isinstance(bitrate, int) and 1_000 <= bitrate <= 1_000_000):
            raise ValueError(f"wire emulation bitrate {bitrate!r} is out of range (allowed 1000 .. 1000000 "
                             f"bit/s, classic CAN)")
        self.bitrate = bitrate
        self._wires: dict[str, _Wire] = {}
        if bitrate is not None:
            from .busload import frame_bits

            self._tx_s = {(n, ext): frame_bits(n, ext) / bitrate for n in range(9) for ext in (False, True)}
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

    # -- the loop ------------------------------------------------------------
    def _loop(self) -> None:
        sel = self._sel
        assert sel is not None
        wires = self._wires
        if self.bitrate:
            _set_thread_timer_slack(1)
        while not self._stopping:
            timeout = None
            if self._settling:
                timeout = max(0.0, min(c.ready_at for c in self._settling) - time.monotonic())
            if wires:
                ends = [w.current[0] for w in wires.values() if w.current is not None]
                if ends:
                    t = max(0.0, min(ends) - time.monotonic())
                    timeout = t if timeout is None else min(timeout, t)
            for key, mask in sel.select(timeout):
                obj = key.data
                if obj == "listener":
                    self._accept()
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
            if wires:
                now = time.monotonic()
                for ch, w in wires.items():
                    if w.current is not None or w.pending:
                        self._wire_run(ch, w, now)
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
            self._send_control(c, b"< hi >")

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
        n = len(buf)
        pos = 0
        find = buf.find
        max_line = self.max_line
        while pos < n:
            start = find(b"<", pos)
            if start < 0:
                if buf[pos:].strip():
                    raise ProtocolError(f"garbage outside < >: {buf[pos:pos + 40]!r}")
                return n
            if start > pos and buf[pos:start].strip():
                raise ProtocolError(f"garbage outside < >: {buf[pos:start][:40]!r}")
            end = find(b">", start + 1)
            if end < 0:
                if n - start > max_line:
                    raise ProtocolError(f"line longer than {max_line} bytes")
                return start
            if end - start > max_line:
                raise ProtocolError(f"line longer than {max_line} bytes")
            body = buf[start + 1:end]
            if b"<" in body:
                raise ProtocolError(f"'<' inside a message: {body[:40]!r}")
            parts = body.split()
            if parts and parts[0] == b"send":
                frames.append(self._parse_send(c, parts))
            else:
                self._command(c, parts, body)
            pos = end + 1
        return pos

    def _parse_send(self, c: _Client, parts: list[bytes]) -> tuple[int, bool, bytes]:
        if c.state is _NEW:
            raise ProtocolError("send before open")
        if len(parts) < 3:
            raise ProtocolError(f"malformed send: {b' '.join(parts)[:60]!r}")
        idt = parts[1]
        if idt.translate(None, _HEXDIGITS) or not (len(idt) <= 3 or len(idt) == 8):
            raise ProtocolError(f"bad CAN identifier {idt[:12]!r}")
        can_id = int(idt, 16)
        ext = len(idt) == 8
        if can_id > (0x1FFFFFFF if ext else 0x7FF):
            raise ProtocolError(f"CAN identifier {idt!r} out of range")
        dlc = _LEN.get(parts[2].upper())
        if dlc is None:
            raise ProtocolError(f"bad length {parts[2][:8]!r} (allowed 0 .. 8)")
        toks = parts[3:]
        if len(toks) != dlc:
            raise ProtocolError(f"length {dlc} but {len(toks)} data bytes")
        try:
            hexdata = b"".join([_HEX[t] for t in toks])
        except KeyError:
            raise ProtocolError(f"bad data byte in {b' '.join(toks)[:40]!r}") from None
        c.frames_in += 1
        return can_id, ext, hexdata

    def _command(self, c: _Client, parts: list[bytes], body: bytes) -> None:
        if not parts:
            raise ProtocolError("empty message")
        cmd = parts[0]
        if cmd == b"open" and c.state is _NEW and len(parts) == 2:
            name = parts[1]
            if not (1 <= len(name) <= 32 and all(ch in _CHANNEL_OK for ch in name)):
                raise ProtocolError(f"bad channel name {name[:40]!r}")
            c.channel = name.decode("ascii")
            c.state = _BCM
            self._send_control(c, b"< ok >")
            log.info("client %d opened channel %s", c.cid, c.channel)
        elif cmd == b"rawmode" and c.state is _BCM and len(parts) == 1:
            c.state = _RAW
            self._send_control(c, b"< ok >")
            assert c.channel is not None
            self._channels.setdefault(c.channel, []).append(c)
            if self.settle_s > 0:
                c.ready_at = time.monotonic() + self.settle_s
                self._settling.add(c)
        elif cmd == b"echo" and len(parts) == 1:
            self._send_control(c, b"< echo >")
        else:
            raise ProtocolError(f"unsupported command in state {c.state}: {body[:40]!r}")

    def _deliver(self, src: _Client, frames: list[tuple[int, bool, bytes]]) -> None:
        """Step 3: fan a batch out to the channel's other raw-mode clients."""
        self.frames_in += len(frames)
        receivers = self._channels.get(src.channel or "", ())
        if not receivers or (len(receivers) == 1 and receivers[0] is src):
            return
        ts = b"%.6f" % self.clock()
        lines = [(b"< frame %08X %s %s >" if ext else b"< frame %03X %s %s >") % (can_id, ts, hexdata)
                 for can_id, ext, hexdata in frames]
        self._fan_out(src, receivers, lines)

    # -- wire emulation (module docstring, a-d) ---------------------------------
    def _wire_enqueue(self, src: _Client, frames: list[tuple[int, bool, bytes]]) -> None:
        """Step a: the batch becomes pending on its channel's wire."""
        self.frames_in += len(frames)
        ch = src.channel or ""
        w = self._wires.get(ch)
        if w is None:
            w = self._wires[ch] = _Wire()
        now = time.monotonic()
        if w.first_s is None:
            w.first_s = now
        tx = self._tx_s
        for can_id, ext, hexdata in frames:
            if len(w.pending) >= self.queue_frames:   # offered load above the bus capacity for too long
                w.dropped += 1
                self.dropped += 1
                if w.dropped == 1 or w.dropped % 10000 == 0:
                    log.warning("wire %s: %d frames pending, dropped %d so far", ch, len(w.pending), w.dropped)
                continue
            w.seq += 1
            w.pending.append((arbitration_key(can_id, ext), w.seq, now, src, can_id, ext, hexdata,
                              tx[len(hexdata) >> 1, ext]))
        self._wire_run(ch, w, now)

    def _wire_run(self, ch: str, w: _Wire, now: float) -> None:
        """Steps b-d up to ``now`` on the wire's own timeline."""
        while True:
            cur = w.current
            if cur is not None:
                end, item = cur
                if end > now:
                    return
                w.current = None
                self._wire_done(ch, w, item, end, now)
                t_idle = end
            else:
                t_idle = w.free_at
            pend = w.pending
            if not pend:
                return
            first = min(x[2] for x in pend)
            start = t_idle if t_idle >= first else first       # an idle wire starts the first arrival
            win = min(x for x in pend if x[2] <= start)        # (key, seq): arbitration, then arrival
            pend.remove(win)
            end = start + win[7]
            w.current = (end, win)
            w.free_at = end
            w.busy_s += win[7]

    def _wire_done(self, ch: str, w: _Wire, item: tuple, end: float, now: float) -> None:
        """Step d: the frame has left the wire; fan it out stamped with its end."""
        _key, _seq, release, src, can_id, ext, hexdata, _tx = item
        w.frames += 1
        w.last_s = end
        w.response.setdefault((can_id, ext), []).append(end - release)
        w.lag.append(now - end)
        receivers = self._channels.get(ch, ())
        if not receivers or (len(receivers) == 1 and receivers[0] is src):
            return
        ts = b"%.6f" % (self.clock() - (time.monotonic() - end))   # the end, on the receive clock
        line = (b"< frame %08X %s %s >" if ext else b"< frame %03X %s %s >") % (can_id, ts, hexdata)
        self._fan_out(src, receivers, [line])

    def wire_stats(self) -> dict:
        """Per channel: frames, busy share, response times per identifier and wake-up lag (µs).
        Call after ``stop()`` (or accept a racy snapshot)."""
        out = {}
        for ch, w in list(self._wires.items()):
            span = (w.last_s - w.first_s) if w.first_s is not None else 0.0

            def summ(v: list[float]) -> dict:
                v = sorted(v)
                return {"n": len(v), "median_us": _pct(v, 0.5) * 1e6, "p99_us": _pct(v, 0.99) * 1e6,
                        "p999_us": _pct(v, 0.999) * 1e6, "max_us": v[-1] * 1e6} if v else {"n": 0}

            out[ch] = {
                "bitrate": self.bitrate, "frames": w.frames, "dropped": w.dropped, "span_s": span,
                "busy_s": w.busy_s, "utilisation": (w.busy_s / span) if span > 0 else None,
                "response": {(f"0x{i:08X}" if e else f"0x{i:03X}"): summ(v)
                             for (i, e), v in sorted(w.response.items(), key=lambda kv: arbitration_key(*kv[0]))},
                "lag": summ(w.lag),
            }
        return out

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
