"""A broker-free local virtual CAN bus for python-can (interface ``press_ipc``).

``can.Bus(interface="press_ipc", channel=NAME)`` (``-i press_ipc -c NAME`` in
every python-can tool) joins the virtual bus NAME on this host; every frame
sent by one node is delivered to every other node on NAME, no hub process.

Contract
--------
* Channel directory ``<base>/<NAME>/`` (NAME: ``[A-Za-z0-9_.-]``, not
  starting with ``.``, at most 64 characters; none given: ``can0``; a bad
  one or a bad ``queue_frames``: ``IpcArgumentError``, a ValueError and a
  ``CanInitializationError``), base = the ``ipc_dir``
  argument, else ``$PRESS_IPC_DIR``, else ``$XDG_RUNTIME_DIR/press_ipc``,
  else ``/dev/shm/press_ipc-<uid>``, else ``<tmp>/press_ipc-<uid>``.  Each
  node owns one listening AF_UNIX ``SOCK_SEQPACKET`` socket there, named
  ``<pid>-<n>``; ``.gen`` holds a u32 join counter (mmap'd).
* Join (under ``flock`` of the directory): bind and listen, connect to every
  socket already in the directory (a refused one is a dead node's file:
  removed) from a socket bound to the abstract address
  ``\0press_ipc/<uid>/<our name>><its name>/<x>`` (so ``accept`` names us at
  once), send each a HELLO with our name (the name for a peer that cannot
  bind so), bump ``.gen``.  So every pair of
  nodes shares exactly ONE connection, used both ways; an older node accepts
  it when its listener is readable (in ``recv``) or, in ``send``, when
  ``.gen`` changed (one memory read per send, no directory listing or
  ``stat``).  A node receives the frames sent after its connection is
  accepted; frames it sent before are queued, not lost.
* Datagram = 8-byte header ``<HHI`` (version 1, kind 0 classic / 1 FD /
  2 HELLO, u32 sequence number) + SocketCAN's ``struct can_frame`` (16
  bytes: u32 can_id with EFF 0x80000000 / RTR 0x40000000 / ERR 0x20000000,
  u8 len, u8 pad, u8 res0, u8 len8_dlc = 0, 8 data) or ``struct canfd_frame``
  (72 bytes: u8 flags BRS 0x01 / ESI 0x02 / FDF 0x04 instead of pad, 64
  data), little-endian (host order on x86).  A remote frame carries its DLC
  in len and no data (a len above 8 reads as 8; the RTR bit on an FD or an
  error frame is ignored: neither can be remote); an error frame keeps its
  29-bit class bits.
* The sequence number counts the sender's ``send`` calls (one number for all
  its peers); a receiver counts a jump as ``rx_dropped`` (the first frame on
  a connection sets the start).
* Sending never blocks: one ``send(MSG_DONTWAIT)`` per peer; a full peer
  queue (EAGAIN) drops that frame for that peer and counts it
  (``tx_dropped_full``, per peer and total); a dead peer (EPIPE, ECONNRESET,
  ECONNREFUSED, ENOTCONN) is closed and dropped; ``send``'s timeout is
  accepted and ignored.
* Queue depth: per direction of each pair, bounded by the sender's SO_SNDBUF
  (a queued skb is charged to it until read; seqpacket pairs are not subject
  to ``net.unix.max_dgram_qlen``).  ``queue_frames`` (default 256) sets
  SO_SNDBUF to ``queue_frames * 768 / 2`` (the kernel doubles it; a small
  datagram's skb costs ~768 bytes): 256 frames here for classic and FD frames
  (tests/bus/test_ipc_bus.py measures it), 77 ms at 3,333 frames/s.  The
  kernel caps SO_SNDBUF at 2 x ``net.core.wmem_max``; ``stats["queue_frames"]``
  is the depth after that cap.
* Receive: one ``epoll`` over the listener and the connections
  (level-triggered, one event per call: the kernel rotates ready
  connections, so senders are served round robin), one ``recv``.  With a
  single connection (two nodes, the closed loop) one system call per frame:
  timeout 0 is a ``recv(MSG_DONTWAIT)``; None or >= 50 ms a blocking
  ``recv`` bounded by SO_RCVTIMEO in 50 ms slices (a node joining meanwhile
  is accepted within a slice; shorter timeouts use epoll's precise ones).  The
  timestamp is ``time.time()`` on arrival; ``is_rx`` False for our own
  frames (``receive_own_messages=True`` loops them through a connection to
  ourselves, so they wake ``fileno()`` like any other).  Filters: python-can's
  software filtering (BusABC).  ``fileno()`` is the epoll fd (readable when a
  frame or a connection is pending), for ``can.Notifier`` and selectors.
* ``stats``: dict tx, rx, rx_dropped, rx_invalid, tx_dropped_full,
  tx_dropped_full_per_peer {name: n}, peers (other live nodes), peers_dead
  (peers dropped: closed or died; a dead one's file is removed),
  queue_frames; ``unread_bytes()``: per peer, bytes sent it has not read.
* ``shutdown()`` closes everything and removes our socket file; the last node
  removes dead nodes' files, ``.gen`` and the directory (in a forked child the
  inherited bus only closes its copies of the descriptors).
  ``_detect_available_configs()`` lists channels with at least one node file.
"""

from __future__ import annotations

import errno
import fcntl
import mmap
import os
import re
import select
import socket
import stat
import struct
import sys
import tempfile
import termios
import time
from itertools import count
from pathlib import Path
from typing import Any

import can

__all__ = ["IpcArgumentError", "PressIpcBus", "channel_dir", "ipc_base"]

VERSION = 1
DEFAULT_CHANNEL = "can0"             # the project's default channel name (bus/transport.py)
KIND_CLASSIC, KIND_FD, KIND_HELLO = 0, 1, 2
CAN_EFF_FLAG, CAN_RTR_FLAG, CAN_ERR_FLAG = 0x80000000, 0x40000000, 0x20000000
CAN_EFF_MASK, CAN_SFF_MASK = 0x1FFFFFFF, 0x7FF
CANFD_BRS, CANFD_ESI, CANFD_FDF = 0x01, 0x02, 0x04
SKB_BYTES = 768                      # kernel memory charged per queued small datagram (measured)

_HDR = struct.Struct("<HHI")
_CLASSIC = struct.Struct("<HHIIBBBB8s")       # header + struct can_frame: 24 bytes
_FD = struct.Struct("<HHIIBBBB64s")           # header + struct canfd_frame: 80 bytes
_HEAD = struct.Struct("<HHIIBB")              # header + can_id, len, flags
_FD_LEN = tuple(next(v for v in (0, 1, 2, 3, 4, 5, 6, 7, 8, 12, 16, 20, 24, 32, 48, 64) if v >= n)
                for n in range(65))
_SEND_FLAGS = socket.MSG_DONTWAIT | socket.MSG_NOSIGNAL
_DONTWAIT = socket.MSG_DONTWAIT
_EMPTY, _CLOSED = object(), object()    # _read: nothing to read; the peer closed (dropped)
_DEAD = frozenset({errno.EPIPE, errno.ECONNRESET, errno.ECONNREFUSED, errno.ENOTCONN, errno.ENOENT})
_CHANNEL = re.compile(r"[A-Za-z0-9_-][A-Za-z0-9_.-]{0,63}")
_GEN_FILE = ".gen"
_SUN_PATH_MAX = 107
_instances = count()
_Message = can.Message
_new_message = object.__new__
_SLICE_S = 0.05                      # the single-connection blocking receive checks for joins this often
_SLICE_TIMEVAL = struct.pack("@ll", 0, int(_SLICE_S * 1e6))


class IpcArgumentError(can.CanInitializationError, ValueError):
    """A bad argument (channel name, queue_frames): a configuration error, not a run-time one."""


def ipc_base(ipc_dir: str | os.PathLike | None = None) -> Path:
    """The directory holding the channel directories (see the module docstring)."""
    if ipc_dir:
        return Path(ipc_dir)
    if os.environ.get("PRESS_IPC_DIR"):
        return Path(os.environ["PRESS_IPC_DIR"])
    if os.environ.get("XDG_RUNTIME_DIR"):
        return Path(os.environ["XDG_RUNTIME_DIR"]) / "press_ipc"
    if os.path.isdir("/dev/shm") and os.access("/dev/shm", os.W_OK):
        return Path(f"/dev/shm/press_ipc-{os.getuid()}")
    return Path(tempfile.gettempdir()) / f"press_ipc-{os.getuid()}"


def channel_dir(channel: Any, ipc_dir: str | os.PathLike | None = None) -> Path:
    """The directory of channel ``channel``; ValueError for a bad name."""
    name = str(channel)
    if not _CHANNEL.fullmatch(name):
        raise ValueError(f"press_ipc channel {name!r}: allowed are 1-64 of A-Z a-z 0-9 _ . - "
                         f"(not starting with '.')")
    return ipc_base(ipc_dir) / name


class _Peer:
    __slots__ = ("name", "sock", "fd", "dropped", "last_seq", "own", "timed")

    def __init__(self, name: str, sock: socket.socket, own: bool = False) -> None:
        self.name = name
        self.sock = sock
        self.fd = sock.fileno()
        self.dropped = 0
        self.last_seq = -1
        self.own = own
        self.timed = False                      # SO_RCVTIMEO set (the single-connection receive path)


def _probe_dead(path: str) -> bool:
    """True if nobody listens on the socket file ``path`` (a dead node's file)."""
    s = socket.socket(socket.AF_UNIX, socket.SOCK_SEQPACKET)
    s.setblocking(False)
    try:
        s.connect(path)
    except (ConnectionRefusedError, FileNotFoundError):
        return True
    except OSError:
        return False                 # e.g. EAGAIN: alive, its backlog full
    finally:
        s.close()
    return False


class PressIpcBus(can.BusABC):
    """A node on a broker-free local virtual CAN bus (see the module docstring)."""

    def __init__(self, channel: Any = DEFAULT_CHANNEL, can_filters=None, receive_own_messages: bool = False,
                 fd: bool = False, queue_frames: int = 256, ipc_dir: str | None = None, **kwargs: Any) -> None:
        if channel is None:
            channel = DEFAULT_CHANNEL
        try:
            self._dir = channel_dir(channel, ipc_dir)
        except ValueError as exc:
            raise IpcArgumentError(str(exc)) from None
        try:
            queue_frames = int(queue_frames)
            if queue_frames < 1:
                raise ValueError
        except (TypeError, ValueError):
            raise IpcArgumentError(f"press_ipc queue_frames={queue_frames!r}: allowed is an integer >= 1") from None
        self.channel = str(channel)
        self.channel_info = f"press_ipc virtual bus {self.channel} ({self._dir})"
        self._can_protocol = can.CanProtocol.CAN_FD if fd else can.CanProtocol.CAN_20
        self._sndbuf = max(2048, queue_frames * SKB_BYTES // 2)
        probe = socket.socket(socket.AF_UNIX, socket.SOCK_SEQPACKET)
        try:                                    # the kernel caps SO_SNDBUF at net.core.wmem_max (x2)
            probe.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, self._sndbuf)
            self._queue_frames = min(queue_frames, -(-probe.getsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF)
                                                     // SKB_BYTES))
        finally:
            probe.close()
        self._receive_own = bool(receive_own_messages)
        self._seq = 0xFFFFFFFF
        self._peers: list[_Peer] = []            # send targets (incl. our own loop when receive_own)
        self._by_fd: dict[int, _Peer] = {}
        self._tx = self._rx = self._rx_dropped = self._rx_invalid = self._dropped_full = self._dead = 0
        self._closed_drops: dict[str, int] = {}
        self._ep = select.epoll()
        self._gen_mm: mmap.mmap | None = None
        self._gen_view = None
        self._gen = 0
        self._listener: socket.socket | None = None
        self._path = ""
        self._pid = os.getpid()
        try:
            self._join()
        except OSError as exc:
            self._close_all()
            raise can.CanInitializationError(f"press_ipc: cannot join channel {self.channel} in {self._dir}: "
                                             f"{exc}") from None
        super().__init__(channel=channel, can_filters=can_filters, **kwargs)

    # -- membership ---------------------------------------------------------------
    def _lock_dir(self) -> int:
        """Create and flock the channel directory; return its fd (a removed directory is retried)."""
        while True:
            self._dir.mkdir(mode=0o700, parents=True, exist_ok=True)
            try:
                dfd = os.open(self._dir, os.O_RDONLY | os.O_DIRECTORY)
            except FileNotFoundError:
                continue
            fcntl.flock(dfd, fcntl.LOCK_EX)
            if os.fstat(dfd).st_nlink > 0:
                return dfd
            os.close(dfd)                       # the last node removed it meanwhile

    def _join(self) -> None:
        dfd = self._lock_dir()
        try:
            gfd = os.open(self._dir / _GEN_FILE, os.O_RDWR | os.O_CREAT, 0o600)
            try:
                if os.fstat(gfd).st_size < mmap.PAGESIZE:
                    os.ftruncate(gfd, mmap.PAGESIZE)
                self._gen_mm = mmap.mmap(gfd, mmap.PAGESIZE)
            finally:
                os.close(gfd)
            self._gen_view = memoryview(self._gen_mm).cast("I")
            self._bind()
            for entry in os.scandir(self._dir):
                if entry.name == self._name or entry.name.startswith("."):
                    continue
                try:
                    if not stat.S_ISSOCK(entry.stat(follow_symlinks=False).st_mode):
                        continue
                except FileNotFoundError:
                    continue
                self._connect(entry.name)
            if self._receive_own:
                self._connect(self._name, own=True)
            self._gen = self._gen_view[0] = (self._gen_view[0] + 1) & 0xFFFFFFFF
        finally:
            os.close(dfd)                       # releases the lock
        self._accept_pending()                  # our own loop connection, if any

    def _bind(self) -> None:
        pid = os.getpid()
        while True:
            name = f"{pid}-{next(_instances)}"
            path = str(self._dir / name)
            if len(os.fsencode(path)) > _SUN_PATH_MAX:
                raise OSError(errno.ENAMETOOLONG, f"socket path {path!r} longer than {_SUN_PATH_MAX} bytes "
                                                  f"(choose a shorter ipc_dir / PRESS_IPC_DIR or channel name)")
            lst = socket.socket(socket.AF_UNIX, socket.SOCK_SEQPACKET)
            try:
                lst.bind(path)
            except OSError as exc:
                lst.close()
                if exc.errno == errno.EADDRINUSE and _probe_dead(path):
                    os.unlink(path)             # a dead process of the same pid left it
                    continue
                if exc.errno == errno.EADDRINUSE:
                    continue
                raise
            lst.listen(socket.SOMAXCONN)
            lst.setblocking(False)
            self._listener, self._path, self._name = lst, path, name
            self._ep.register(lst.fileno(), select.EPOLLIN)
            return

    def _connect(self, name: str, own: bool = False) -> None:
        path = str(self._dir / name)
        s = socket.socket(socket.AF_UNIX, socket.SOCK_SEQPACKET)
        s.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, self._sndbuf)
        s.setblocking(False)
        try:                                    # our name, for accept() to return: see _accept_pending
            s.bind(b"\0press_ipc/%d/%s>%s/%x" % (os.getuid(), self._name.encode(), name.encode(), id(s)))
        except OSError:
            pass                                # then the HELLO names us
        try:
            s.connect(path)
        except (ConnectionRefusedError, FileNotFoundError):
            s.close()
            try:
                os.unlink(path)                 # a dead node's file (we hold the directory lock)
                self._dead += 1
            except FileNotFoundError:
                pass
            return
        except OSError:                         # backlog full: a node that never reads; skip it
            s.close()
            return
        s.setblocking(True)                     # all I/O passes MSG_DONTWAIT
        s.send(_HDR.pack(VERSION, KIND_HELLO, 0) + self._name.encode(), _SEND_FLAGS)
        self._add(_Peer(name, s, own))

    def _add(self, p: _Peer) -> None:
        self._peers.append(p)
        self._by_fd[p.fd] = p
        self._ep.register(p.fd, select.EPOLLIN)

    def _accept_pending(self) -> None:
        lst = self._listener
        if lst is None:
            return
        self._gen = self._gen_view[0]
        while True:
            try:
                s, addr = lst.accept()
            except (BlockingIOError, InterruptedError):
                return
            except OSError:
                return
            s.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, self._sndbuf)
            p = _Peer("?", s)
            if isinstance(addr, bytes) and addr.startswith(b"\0press_ipc/"):
                # the connector's abstract address names it at once (its HELLO may still be on the way)
                p.name = addr.split(b"/")[2].split(b">")[0].decode(errors="replace")
                p.own = p.name == self._name
            try:
                first = s.recv(128, _DONTWAIT)  # the connector sent HELLO right after connecting
            except (BlockingIOError, InterruptedError):
                first = None
            except OSError:
                first = b""
            if first == b"":                    # a liveness probe (_probe_dead) or a node gone already
                s.close()
                continue
            if first and len(first) >= _HDR.size and _HDR.unpack_from(first)[1] == KIND_HELLO:
                p.name = first[_HDR.size:].decode(errors="replace")
                p.own = p.name == self._name
            if p.own:                            # the receiving end of our own loop: never a send target
                self._by_fd[p.fd] = p
                self._ep.register(p.fd, select.EPOLLIN)
            else:
                self._add(p)

    def _drop(self, p: _Peer) -> None:
        if self._by_fd.pop(p.fd, None) is None:
            return
        try:
            self._peers.remove(p)
        except ValueError:
            pass
        try:
            self._ep.unregister(p.fd)
        except (OSError, ValueError):
            pass
        if p.dropped:
            self._closed_drops[p.name] = self._closed_drops.get(p.name, 0) + p.dropped
        p.sock.close()
        self._dead += 1
        if p.own or not _CHANNEL.fullmatch(p.name):
            return
        path = str(self._dir / p.name)            # a node killed without shutdown leaves its file
        if os.path.exists(path) and _probe_dead(path):
            try:
                dfd = self._lock_dir()
            except OSError:
                return
            try:
                if _probe_dead(path):
                    os.unlink(path)
            except FileNotFoundError:
                pass
            finally:
                os.close(dfd)

    # -- sending ------------------------------------------------------------------
    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        """Send ``msg`` to every other node; never blocks (see the module docstring)."""
        if self._gen_view[0] != self._gen:
            self._accept_pending()
        seq = self._seq = (self._seq + 1) & 0xFFFFFFFF
        can_id = msg.arbitration_id
        if msg.is_error_frame:
            can_id = (can_id & CAN_EFF_MASK) | CAN_ERR_FLAG | (CAN_EFF_FLAG if msg.is_extended_id else 0)
        elif msg.is_extended_id:
            can_id = (can_id & CAN_EFF_MASK) | CAN_EFF_FLAG
        else:
            can_id &= CAN_SFF_MASK
        if msg.is_remote_frame:
            can_id |= CAN_RTR_FLAG
        data = msg.data
        if msg.is_fd:
            flags = CANFD_FDF | (CANFD_BRS if msg.bitrate_switch else 0) | (CANFD_ESI if msg.error_state_indicator
                                                                             else 0)
            if len(data) > 64:
                raise ValueError(f"press_ipc: CAN FD frame with {len(data)} data bytes (at most 64)")
            buf = _FD.pack(VERSION, KIND_FD, seq, can_id, _FD_LEN[len(data)], flags, 0, 0, data)
        elif msg.is_remote_frame:
            buf = _CLASSIC.pack(VERSION, KIND_CLASSIC, seq, can_id, msg.dlc & 0xF, 0, 0, 0, b"")
        elif len(data) <= 8:
            buf = _CLASSIC.pack(VERSION, KIND_CLASSIC, seq, can_id, len(data), 0, 0, 0, data)
        else:
            raise ValueError(f"press_ipc: classic CAN frame with {len(data)} data bytes (at most 8; is_fd?)")
        self._tx += 1
        dead = None
        for p in self._peers:
            try:
                p.sock.send(buf, _SEND_FLAGS)
            except (BlockingIOError, InterruptedError):
                p.dropped += 1
                self._dropped_full += 1
            except OSError as exc:
                if exc.errno not in _DEAD:
                    raise can.CanOperationError(f"press_ipc send to {p.name} failed: {exc}") from exc
                dead = [p] if dead is None else dead + [p]
        if dead:
            for p in dead:
                self._drop(p)

    # -- receiving ----------------------------------------------------------------
    def _take(self, p: _Peer, d: bytes) -> can.Message | None:
        """Decode datagram ``d`` from peer ``p`` (None for a HELLO or an invalid one).

        The Message is made with ``object.__new__`` and its slots set directly: every
        attribute ``Message.__init__`` sets, a third of its cost (its keyword handling)."""
        now = time.time()
        if len(d) >= 16:
            ver, kind, seq, can_id, n, flags = _HEAD.unpack_from(d)
            if kind <= KIND_FD and ver == VERSION and len(d) == (80 if kind else 24):
                last = p.last_seq
                if last >= 0 and seq != (last + 1) & 0xFFFFFFFF:
                    self._rx_dropped += (seq - last - 1) & 0xFFFFFFFF
                p.last_seq = seq
                self._rx += 1
                m = _new_message(_Message)
                m.timestamp = now
                m.channel = self.channel
                m.is_rx = not p.own
                m.is_extended_id = ext = can_id >= CAN_EFF_FLAG
                m.is_error_frame = err = bool(can_id & CAN_ERR_FLAG)
                m.arbitration_id = can_id & CAN_EFF_MASK if ext or err else can_id & CAN_SFF_MASK
                if can_id & CAN_RTR_FLAG and not (err or kind):    # classic only; an error frame is none
                    m.is_remote_frame = True
                    m.data = bytearray()
                    m.dlc = n if n <= 8 else 8
                else:
                    m.is_remote_frame = False
                    if n > 8 and not kind:
                        n = 8
                    m.data = bytearray(d[16:16 + n])
                    m.dlc = len(m.data)
                if kind:
                    m.is_fd = True
                    m.bitrate_switch = bool(flags & CANFD_BRS)
                    m.error_state_indicator = bool(flags & CANFD_ESI)
                else:
                    m.is_fd = m.bitrate_switch = m.error_state_indicator = False
                return m
        if len(d) >= _HDR.size and _HDR.unpack_from(d)[1] == KIND_HELLO:
            p.name = d[_HDR.size:].decode(errors="replace")
        else:
            self._rx_invalid += 1
        return None

    def recv(self, timeout: float | None = None) -> can.Message | None:
        """``BusABC.recv``; without filters straight to the frame (no per-frame log call)."""
        if self._filters is None:
            return self._recv_internal(timeout)[0]
        return super().recv(timeout)

    def _read(self, p: "_Peer", flags: int = 0):
        """One datagram from ``p``: its frame (a ``can.Message``), ``None``
        (a HELLO or an invalid datagram, counted), ``_EMPTY`` (nothing there:
        it would block, or the receive timeout passed) or ``_CLOSED`` (end of
        stream: the peer closed or died; dropped)."""
        try:
            d = p.sock.recv(128, flags)
        except (BlockingIOError, InterruptedError):
            return _EMPTY
        except OSError:
            d = b""
        if d:
            return self._take(p, d)
        self._drop(p)
        return _CLOSED

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        if timeout == 0 and len(self._by_fd) == 1 and self._gen_view[0] == self._gen:
            p = next(iter(self._by_fd.values()))      # one connection, a look without waiting: one recv
            msg = self._read(p, _DONTWAIT)
            if msg is _EMPTY:
                return None, False
            if msg is not None and msg is not _CLOSED:
                return msg, False
        end = None if timeout is None else time.monotonic() + timeout
        if (timeout is None or timeout >= _SLICE_S) and len(self._by_fd) == 1:
            # One connection and nothing else to watch: a blocking recv bounded by SO_RCVTIMEO
            # (one system call per frame, no epoll_wait).  A join shows in .gen, checked per slice.
            p = next(iter(self._by_fd.values()))
            if not p.timed:
                p.sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVTIMEO, _SLICE_TIMEVAL)
                p.timed = True
            while self._gen_view[0] == self._gen and self._by_fd.get(p.fd) is p:
                msg = self._read(p)                 # _EMPTY: a slice passed
                if msg is _CLOSED:
                    break
                if msg is not None and msg is not _EMPTY:
                    return msg, False
                if end is not None and end - time.monotonic() < _SLICE_S:
                    break
        poll = self._ep.poll
        left = -1 if end is None else max(0.0, end - time.monotonic())
        while True:
            events = poll(left, 1)
            if events:
                p = self._by_fd.get(events[0][0])
                if p is None:
                    self._accept_pending()
                else:
                    msg = self._read(p, _DONTWAIT)
                    if msg is not None and msg is not _EMPTY and msg is not _CLOSED:
                        return msg, False
            if end is None:
                continue
            left = end - time.monotonic()
            if left <= 0:
                if not events:
                    return None, False
                left = 0                            # something was read (a HELLO, a closed peer): look once more

    # -- the rest -----------------------------------------------------------------
    @property
    def stats(self) -> dict[str, Any]:
        """Counters (see the module docstring); accepts pending connections first."""
        if self._listener is not None:
            self._accept_pending()
        per = dict(self._closed_drops)
        for p in self._peers:
            if p.dropped:
                per[p.name] = per.get(p.name, 0) + p.dropped
        return {"tx": self._tx, "rx": self._rx, "rx_dropped": self._rx_dropped, "rx_invalid": self._rx_invalid,
                "tx_dropped_full": self._dropped_full, "tx_dropped_full_per_peer": per,
                "peers": sum(1 for p in self._peers if not p.own), "peers_dead": self._dead,
                "queue_frames": self._queue_frames}

    @property
    def peer_names(self) -> list[str]:
        """Names (socket file names) of the other nodes this one sends to."""
        if self._listener is not None:
            self._accept_pending()
        return [p.name for p in self._peers if not p.own]

    def unread_bytes(self) -> dict[str, int]:
        """Per peer: bytes we sent that it has not read yet (SIOCOUTQ; ~768 per queued frame)."""
        out = {}
        for p in self._peers:
            if not p.own:
                buf = fcntl.ioctl(p.fd, termios.TIOCOUTQ, b"\0\0\0\0")
                out[p.name] = int.from_bytes(buf, sys.byteorder, signed=True)
        return out

    @property
    def node_name(self) -> str:
        return self._name

    def fileno(self) -> int:
        return self._ep.fileno()

    def _close_all(self) -> None:
        for p in list(self._by_fd.values()):
            p.sock.close()
        self._peers.clear()
        self._by_fd.clear()
        if self._listener is not None:
            self._listener.close()
            self._listener = None
        if self._gen_view is not None:
            self._gen_view.release()
            self._gen_view = None
        if self._gen_mm is not None:
            self._gen_mm.close()
            self._gen_mm = None
        self._ep.close()

    def shutdown(self) -> None:
        if self._is_shutdown:
            return
        super().shutdown()
        if os.getpid() != self._pid:            # a forked child's copy: the files are the parent's
            self._close_all()
            return
        try:
            dfd = self._lock_dir()
        except OSError:
            dfd = -1
        try:
            if self._path:
                try:
                    os.unlink(self._path)
                except FileNotFoundError:
                    pass
            self._close_all()
            if dfd >= 0:
                self._remove_if_last()
        finally:
            if dfd >= 0:
                os.close(dfd)

    def _remove_if_last(self) -> None:
        """Under the directory lock: remove dead nodes' files; if none is left, the directory."""
        live = False
        for entry in os.scandir(self._dir):
            if entry.name.startswith("."):
                continue
            if _probe_dead(entry.path):
                try:
                    os.unlink(entry.path)
                except FileNotFoundError:
                    pass
            else:
                live = True
        if not live:
            try:
                os.unlink(self._dir / _GEN_FILE)
            except FileNotFoundError:
                pass
            try:
                os.rmdir(self._dir)
            except OSError:
                pass

    @staticmethod
    def _detect_available_configs() -> list[dict[str, Any]]:
        base = ipc_base()
        try:
            entries = sorted(os.scandir(base), key=lambda e: e.name)
        except OSError:
            return []
        out = []
        for e in entries:
            if e.is_dir(follow_symlinks=False) and _CHANNEL.fullmatch(e.name):
                try:
                    if any(not f.name.startswith(".") for f in os.scandir(e.path)):
                        out.append({"interface": "press_ipc", "channel": e.name})
                except OSError:
                    pass
        return out
