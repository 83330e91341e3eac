"""press_ipc (bus/ipc.py) in one process: the python-can bus contract, frame layout, counters, cleanup."""

from __future__ import annotations

import asyncio
import os
import selectors
import socket
import struct
import time
import uuid

import can
import pytest

from bus import ipc
from tests.helpers import wait_until


@pytest.fixture
def channel():
    name = f"t-{os.getpid()}-{uuid.uuid4().hex[:10]}"
    yield name
    # every test must leave nothing behind
    assert not ipc.channel_dir(name).exists(), f"{ipc.channel_dir(name)} left behind"


def _bus(channel, **kw) -> ipc.PressIpcBus:
    return can.Bus(interface="press_ipc", channel=channel, **kw)


def _pair(channel, **kw):
    a, b = _bus(channel), _bus(channel, **kw)
    _wait(lambda: a.stats["peers"] == 1 and b.stats["peers"] == 1)
    return a, b


def _wait(cond, timeout=10.0):
    wait_until(cond, timeout, "the condition")


def _drain(bus, timeout=0.2):
    out = []
    while (m := bus.recv(timeout)) is not None:
        out.append(m)
    return out


def test_entry_point_and_send_receive(channel):
    a, b = _pair(channel)
    try:
        assert isinstance(a, ipc.PressIpcBus)
        t0 = time.time()
        a.send(can.Message(arbitration_id=0x123, is_extended_id=False, data=b"\x01\x02\x03"))
        a.send(can.Message(arbitration_id=0x1ABCDEF0, is_extended_id=True, data=bytes(range(8))))
        a.send(can.Message(arbitration_id=0x7FF, is_extended_id=False, data=b""))
        got = [b.recv(2.0) for _ in range(3)]
        t1 = time.time()
        assert [(m.arbitration_id, m.is_extended_id, bytes(m.data), m.dlc) for m in got] == [
            (0x123, False, b"\x01\x02\x03", 3), (0x1ABCDEF0, True, bytes(range(8)), 8), (0x7FF, False, b"", 0)]
        for m in got:
            assert m.is_rx and m.channel == channel and not m.is_fd and not m.is_error_frame
            assert t0 <= m.timestamp <= t1
        assert a.recv(0.05) is None                 # not our own frames
        assert a.stats["tx"] == 3 and b.stats["rx"] == 3 and b.stats["rx_dropped"] == 0
        assert a.peer_names == [b.node_name] and b.peer_names == [a.node_name]
    finally:
        a.shutdown()
        b.shutdown()


def test_wire_layout_is_socketcan_can_frame(channel):
    """A raw peer sees header <HHI + struct can_frame / canfd_frame byte for byte."""
    a = _bus(channel)
    raw = socket.socket(socket.AF_UNIX, socket.SOCK_SEQPACKET)
    try:
        raw.connect(str(ipc.channel_dir(channel) / a.node_name))
        raw.send(struct.pack("<HHI", 1, 2, 0) + b"raw")
        _wait(lambda: a.stats["peers"] == 1)
        a.send(can.Message(arbitration_id=0x1ABCDEF0, is_extended_id=True, data=b"\xAA\xBB"))
        a.send(can.Message(arbitration_id=0x321, is_extended_id=False, is_fd=True, bitrate_switch=True,
                           data=bytes(range(9))))
        d1, d2 = raw.recv(200), raw.recv(200)
        assert d1 == struct.pack("<HHI", 1, 0, 0) + struct.pack("<IBBBB8s", 0x9ABCDEF0, 2, 0, 0, 0, b"\xAA\xBB")
        assert len(d1) == 24 and len(d2) == 80
        assert d2 == struct.pack("<HHI", 1, 1, 1) + struct.pack("<IBBBB64s", 0x321, 12, 0x05, 0, 0, bytes(range(9)))
        # and a frame a raw peer sends is decoded (seq 5: the first sets the start)
        raw.send(struct.pack("<HHI", 1, 0, 5) + struct.pack("<IBBBB8s", 0x80000042, 1, 0, 0, 0, b"\x07"))
        raw.send(struct.pack("<HHI", 1, 0, 9) + struct.pack("<IBBBB8s", 0x43, 0, 0, 0, 0, b""))
        raw.send(b"garbage")
        m1, m2 = a.recv(2.0), a.recv(2.0)
        assert (m1.arbitration_id, m1.is_extended_id, bytes(m1.data)) == (0x42, True, b"\x07")
        assert (m2.arbitration_id, m2.is_extended_id) == (0x43, False)
        assert a.recv(0.1) is None
        assert a.stats["rx_dropped"] == 3 and a.stats["rx_invalid"] == 1
    finally:
        raw.close()
        a.shutdown()


def test_a_raw_peer_cannot_make_an_invalid_message(channel):
    """A remote frame's len above 8, and the RTR bit on an error or an FD
    frame, decode to frames python-can's own validation accepts."""
    a = _bus(channel)
    raw = socket.socket(socket.AF_UNIX, socket.SOCK_SEQPACKET)
    try:
        raw.connect(str(ipc.channel_dir(channel) / a.node_name))
        raw.send(struct.pack("<HHI", 1, 2, 0) + b"raw")
        _wait(lambda: a.stats["peers"] == 1)
        raw.send(struct.pack("<HHI", 1, 0, 0) + struct.pack("<IBBBB8s", 0x40000123, 15, 0, 0, 0, b""))
        raw.send(struct.pack("<HHI", 1, 0, 1) + struct.pack("<IBBBB8s", 0x60000004, 8, 0, 0, 0, bytes(8)))
        raw.send(struct.pack("<HHI", 1, 1, 2) + struct.pack("<IBBBB64s", 0x40000321, 12, 0x04, 0, 0, bytes(64)))
        got = [a.recv(2.0) for _ in range(3)]
        assert (got[0].is_remote_frame, got[0].dlc) == (True, 8)
        assert (got[1].is_error_frame, got[1].is_remote_frame) == (True, False)
        assert (got[2].is_fd, got[2].is_remote_frame, got[2].dlc) == (True, False, 12)
        for m in got:
            can.Message(arbitration_id=m.arbitration_id, is_extended_id=m.is_extended_id,
                        is_remote_frame=m.is_remote_frame, is_error_frame=m.is_error_frame, dlc=m.dlc,
                        data=m.data, is_fd=m.is_fd, check=True)
    finally:
        raw.close()
        a.shutdown()


def test_filters_standard_and_extended(channel):
    filters = [{"can_id": 0x120, "can_mask": 0x7F0, "extended": False},
               {"can_id": 0x1ABCDE00, "can_mask": 0x1FFFFF00, "extended": True}]
    a, b = _pair(channel, can_filters=filters)
    try:
        frames = [(0x120, False), (0x12F, False), (0x130, False), (0x120, True),       # std matches 2
                  (0x1ABCDE00, True), (0x1ABCDEFF, True), (0x1ABCDF00, True), (0x0E00 & 0x7FF, False)]
        for can_id, ext in frames:
            a.send(can.Message(arbitration_id=can_id, is_extended_id=ext, data=b"\x01"))
        got = [(m.arbitration_id, m.is_extended_id) for m in _drain(b)]
        assert got == [(0x120, False), (0x12F, False), (0x1ABCDE00, True), (0x1ABCDEFF, True)]
        b.set_filters(None)
        a.send(can.Message(arbitration_id=0x130, is_extended_id=False))
        assert b.recv(2.0).arbitration_id == 0x130
    finally:
        a.shutdown()
        b.shutdown()


@pytest.mark.parametrize("own", [False, True])
def test_receive_own_messages(channel, own):
    a, b = _pair(channel, receive_own_messages=own)
    try:
        assert b.stats["peers"] == 1                 # our own loop is not a peer
        b.send(can.Message(arbitration_id=0x55, is_extended_id=False, data=b"\x09"))
        m = a.recv(2.0)
        assert m.arbitration_id == 0x55 and m.is_rx
        mine = _drain(b, 0.1)
        if own:
            assert [(x.arbitration_id, x.is_rx, bytes(x.data)) for x in mine] == [(0x55, False, b"\x09")]
        else:
            assert mine == []
    finally:
        a.shutdown()
        b.shutdown()


def test_fileno_with_selector_and_asyncio_notifier(channel):
    a, b = _pair(channel)
    try:
        sel = selectors.DefaultSelector()
        sel.register(b.fileno(), selectors.EVENT_READ)
        assert sel.select(0) == []
        a.send(can.Message(arbitration_id=1, is_extended_id=False))
        assert len(sel.select(2.0)) == 1
        assert b.recv(0).arbitration_id == 1
        sel.close()

        async def main():
            reader = can.AsyncBufferedReader()
            notifier = can.Notifier(b, [reader], loop=asyncio.get_running_loop())
            try:
                for k in range(5):
                    a.send(can.Message(arbitration_id=0x100 + k, is_extended_id=False))
                return [(await asyncio.wait_for(reader.get_message(), 5)).arbitration_id for _ in range(5)]
            finally:
                notifier.stop()

        assert asyncio.run(main()) == [0x100, 0x101, 0x102, 0x103, 0x104]

        got = []
        notifier = can.Notifier(b, [got.append], timeout=0.05)     # the threaded reader too
        try:
            a.send(can.Message(arbitration_id=0x200, is_extended_id=False))
            _wait(lambda: len(got) == 1)
        finally:
            notifier.stop()
        assert got[0].arbitration_id == 0x200
    finally:
        a.shutdown()
        b.shutdown()


def test_can_fd_round_trip(channel):
    a, b = _pair(channel, fd=True)
    try:
        assert b.protocol == can.CanProtocol.CAN_FD
        lengths = [0, 1, 8, 12, 16, 20, 24, 32, 48, 64]
        for k, n in enumerate(lengths):
            a.send(can.Message(arbitration_id=0x10 + k, is_extended_id=bool(k % 2), is_fd=True,
                               bitrate_switch=bool(k % 3 == 0), error_state_indicator=bool(k % 4 == 1),
                               data=bytes((k * 7 + i) & 0xFF for i in range(n))))
        a.send(can.Message(arbitration_id=0x99, is_extended_id=False, is_fd=True, data=bytes(range(10))))
        got = _drain(b)
        assert len(got) == len(lengths) + 1
        for k, (n, m) in enumerate(zip(lengths, got)):
            assert m.is_fd and m.arbitration_id == 0x10 + k and m.is_extended_id == bool(k % 2)
            assert m.bitrate_switch == bool(k % 3 == 0) and m.error_state_indicator == bool(k % 4 == 1)
            assert bytes(m.data) == bytes((k * 7 + i) & 0xFF for i in range(n)) and m.dlc == n
        assert bytes(got[-1].data) == bytes(range(10)) + b"\0\0" and got[-1].dlc == 12   # padded to a valid length
    finally:
        a.shutdown()
        b.shutdown()


def test_error_and_remote_frames_survive(channel):
    a, b = _pair(channel)
    try:
        a.send(can.Message(arbitration_id=0x0000004, is_error_frame=True, is_extended_id=False,
                           data=b"\x00\x10\x00\x00\x00\x00\x00\x00"))
        a.send(can.Message(arbitration_id=0x1F00_0042, is_error_frame=True, is_extended_id=True, data=b"\x01"))
        a.send(can.Message(arbitration_id=0x321, is_remote_frame=True, is_extended_id=False, dlc=6))
        a.send(can.Message(arbitration_id=0x1234567, is_remote_frame=True, is_extended_id=True, dlc=0))
        e1, e2, r1, r2 = _drain(b)
        assert e1.is_error_frame and e1.arbitration_id == 4 and bytes(e1.data) == b"\x00\x10" + bytes(6)
        assert e2.is_error_frame and e2.arbitration_id == 0x1F00_0042 and e2.is_extended_id
        assert not (e1.is_remote_frame or e2.is_remote_frame)
        assert r1.is_remote_frame and r1.arbitration_id == 0x321 and r1.dlc == 6 and r1.data == bytearray()
        assert r2.is_remote_frame and r2.is_extended_id and r2.arbitration_id == 0x1234567 and r2.dlc == 0
        assert not (r1.is_error_frame or r2.is_error_frame)
    finally:
        a.shutdown()
        b.shutdown()


@pytest.mark.parametrize("fd", [False, True])
def test_full_queue_drops_counts_and_gap_is_seen(channel, fd):
    """A peer that does not read: the sender's frames beyond the queue depth are dropped and counted,
    per peer; the other peer still gets every frame; the reader later counts the gap."""
    a = _bus(channel, queue_frames=64)
    slow, fast = _bus(channel), _bus(channel)
    try:
        _wait(lambda: a.stats["peers"] == 2 and slow.stats["peers"] == 2 and fast.stats["peers"] == 2)
        n = 500
        fast_got = []
        for k in range(n):
            a.send(can.Message(arbitration_id=0x10, is_extended_id=False, is_fd=fd, data=k.to_bytes(4, "little")))
            fast_got.extend(_drain(fast, 0))
        fast_got.extend(_drain(fast, 0.2))
        assert [int.from_bytes(m.data[:4], "little") for m in fast_got] == list(range(n))
        st = a.stats
        assert st["tx"] == n
        queued = n - st["tx_dropped_full"]
        assert queued == 64                                   # the documented depth, in frames
        assert st["tx_dropped_full_per_peer"] == {slow.node_name: n - 64}
        assert a.unread_bytes()[slow.node_name] > 0 and a.unread_bytes()[fast.node_name] == 0
        got = _drain(slow, 0.2)
        assert [int.from_bytes(m.data[:4], "little") for m in got] == list(range(64))
        a.send(can.Message(arbitration_id=0x11, is_extended_id=False, data=b"\x01"))
        assert slow.recv(2.0).arbitration_id == 0x11
        assert slow.stats["rx_dropped"] == n - 64 and slow.stats["rx"] == 65
        assert fast.stats["rx_dropped"] == 0
    finally:
        for x in (a, slow, fast):
            x.shutdown()


@pytest.mark.parametrize("fd", [False, True])
def test_default_queue_depth_is_256_frames(channel, fd):
    a, b = _pair(channel)
    try:
        for k in range(400):
            a.send(can.Message(arbitration_id=1, is_extended_id=False, is_fd=fd, data=bytes(64 if fd else 8)))
        assert a.stats["tx_dropped_full"] == 400 - 256 and a.stats["queue_frames"] == 256
        assert len(_drain(b, 0.1)) == 256
    finally:
        a.shutdown()
        b.shutdown()


def test_late_joiner_reaches_a_send_only_node(channel):
    """A node that only sends picks up a joiner from the join counter, no recv or stats needed."""
    a = _bus(channel)
    try:
        a.send(can.Message(arbitration_id=1, is_extended_id=False))          # nobody there: fine
        b = _bus(channel)
        try:
            a.send(can.Message(arbitration_id=2, is_extended_id=False))
            m = b.recv(2.0)
            assert m is not None and m.arbitration_id == 2
            b.send(can.Message(arbitration_id=3, is_extended_id=False))
            assert a.recv(2.0).arbitration_id == 3
        finally:
            b.shutdown()
        # b is gone: a notices on its next recv or send and carries on
        a.send(can.Message(arbitration_id=4, is_extended_id=False))
        a.recv(0.05)
        assert a.stats["peers"] == 0 and a.stats["peers_dead"] == 1
    finally:
        a.shutdown()


def test_shutdown_removes_files_and_detect_lists_channels(channel):
    a, b = _pair(channel)
    d = ipc.channel_dir(channel)
    assert sorted(os.listdir(d)) == sorted([".gen", a.node_name, b.node_name])
    assert {"interface": "press_ipc", "channel": channel} in can.detect_available_configs("press_ipc")
    a.shutdown()
    assert sorted(os.listdir(d)) == sorted([".gen", b.node_name])
    a.shutdown()                                             # twice is fine
    b.shutdown()
    assert not d.exists()
    assert {"interface": "press_ipc", "channel": channel} not in can.detect_available_configs("press_ipc")


def test_stale_file_of_a_dead_node_is_removed(channel):
    d = ipc.channel_dir(channel)
    d.mkdir(parents=True)
    stale = socket.socket(socket.AF_UNIX, socket.SOCK_SEQPACKET)
    stale.bind(str(d / "1-0"))                           # bound, never listening: like a dead node's file
    stale.close()
    a = _bus(channel)
    try:
        assert "1-0" not in os.listdir(d) and a.stats["peers"] == 0
    finally:
        a.shutdown()


@pytest.mark.parametrize("bad", ["", ".hidden", "a/b", "x" * 65, "sp ace"])
def test_bad_channel_names_are_refused(bad):
    with pytest.raises(can.CanInitializationError, match="press_ipc channel"):
        can.Bus(interface="press_ipc", channel=bad)


def test_oversized_data_is_refused(channel):
    a = _bus(channel)
    try:
        with pytest.raises(ValueError, match="at most 8"):
            a.send(can.Message(arbitration_id=1, is_extended_id=False, data=bytes(9)))
        with pytest.raises(ValueError, match="at most 64"):
            a.send(can.Message(arbitration_id=1, is_extended_id=False, is_fd=True, data=bytes(65)))
    finally:
        a.shutdown()


def test_forked_child_shutdown_leaves_the_parents_node(channel):
    a, b = _pair(channel)
    try:
        pid = os.fork()
        if pid == 0:                                       # the child's inherited copy: close, remove nothing
            a.shutdown()
            os._exit(0)
        assert os.waitpid(pid, 0)[1] == 0
        assert a.node_name in os.listdir(ipc.channel_dir(channel))
        b.send(can.Message(arbitration_id=0x42, is_extended_id=False))
        assert a.recv(2.0).arbitration_id == 0x42
    finally:
        a.shutdown()
        b.shutdown()


def test_node_joining_while_a_single_peer_receive_blocks(channel):
    """The one-connection blocking receive still accepts a joiner (within a 50 ms slice)."""
    import threading

    a, b = _pair(channel)
    got = []
    t = threading.Thread(target=lambda: got.append(a.recv(10.0)))
    try:
        t.start()
        c = _bus(channel)
        try:
            c.send(can.Message(arbitration_id=0x77, is_extended_id=False, data=b"\x01"))
            t.join(15)
            assert got and got[0] is not None and got[0].arbitration_id == 0x77
            assert sorted(a.peer_names) == sorted([b.node_name, c.node_name])
        finally:
            c.shutdown()
    finally:
        t.join(15)
        a.shutdown()
        b.shutdown()


def test_accept_names_a_peer_before_its_hello(channel):
    """The joiner's abstract address names it at accept time (stats may run before its HELLO arrives)."""
    a = _bus(channel)
    raw = socket.socket(socket.AF_UNIX, socket.SOCK_SEQPACKET)
    try:
        raw.bind(b"\0press_ipc/%d/999-9>%s/1" % (os.getuid(), a.node_name.encode()))
        raw.connect(str(ipc.channel_dir(channel) / a.node_name))
        assert a.peer_names == ["999-9"]
        raw.setblocking(False)
        for _ in range(300):
            a.send(can.Message(arbitration_id=1, is_extended_id=False))
        assert a.stats["tx_dropped_full_per_peer"] == {"999-9": 300 - 256}
    finally:
        raw.close()
        a.shutdown()


def test_open_bus_turns_bad_arguments_into_config_errors(channel):
    from bus.transport import open_bus
    from core.schema import ConfigError

    with pytest.raises(ConfigError, match=r"channel: press_ipc channel 'a/b': allowed are"):
        open_bus("press_ipc", "a/b")
    with pytest.raises(ConfigError, match=r"bus-kwargs: press_ipc queue_frames=0: allowed is an integer >= 1"):
        open_bus("press_ipc", channel, queue_frames=0)
    bus = open_bus("press_ipc", channel)
    try:
        assert isinstance(bus, ipc.PressIpcBus) and bus.channel == channel
    finally:
        bus.shutdown()


def test_no_channel_means_can0():
    bus = can.Bus(interface="press_ipc", channel=None, ipc_dir=str(ipc.ipc_base()) + f"-t{os.getpid()}")
    try:
        assert bus.channel == "can0"
    finally:
        bus.shutdown()
    assert not (ipc.ipc_base(str(ipc.ipc_base()) + f"-t{os.getpid()}") / "can0").exists()
    os.rmdir(str(ipc.ipc_base()) + f"-t{os.getpid()}")


def test_queue_depth_reported_after_the_kernels_cap(channel):
    cap = int(open("/proc/sys/net/core/wmem_max").read()) * 2
    want = cap // ipc.SKB_BYTES + 1000                     # more than SO_SNDBUF may hold
    a = _bus(channel, queue_frames=want)
    try:
        assert a.stats["queue_frames"] == -(-cap // ipc.SKB_BYTES) < want
    finally:
        a.shutdown()
