"""The loopback hub in-process: protocol strings, fan-out, isolation, queues, misbehaving clients, shutdown."""

from __future__ import annotations

import socket
import threading
import time
from pathlib import Path

import can
import pytest

from bus.hub import Hub
from bus.transport import open_bus
from tests.helpers import hub_ready, poll

REPO = Path(__file__).resolve().parents[2]


def raw_client(port: int, channel: str | None = "can0", raw: bool = True, rcvbuf: int | None = None
               ) -> socket.socket:
    s = socket.socket()
    if rcvbuf:
        s.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, rcvbuf)
    s.connect(("127.0.0.1", port))
    s.settimeout(5)
    assert s.recv(64) == b"< hi >"
    if channel is not None:
        s.sendall(b"< open %s >" % channel.encode())
        assert s.recv(64) == b"< ok >"
        if raw:
            s.sendall(b"< rawmode >")
            assert s.recv(64) == b"< ok >"
    return s


def recv_until(s: socket.socket, n_frames: int, timeout: float = 5.0) -> bytes:
    buf = b""
    deadline = time.monotonic() + timeout
    while buf.count(b">") < n_frames and time.monotonic() < deadline:
        s.settimeout(max(0.01, deadline - time.monotonic()))
        try:
            chunk = s.recv(65536)
        except socket.timeout:
            break
        if not chunk:
            break
        buf += chunk
    return buf


def wait_for(cond, timeout=5.0) -> bool:
    return bool(poll(cond, timeout))


@pytest.fixture
def hub():
    with Hub(port=0, settle_s=0.05) as h:
        yield h


def msg(can_id, data=b"", ext=False):
    return can.Message(arbitration_id=can_id, data=data, is_extended_id=ext)


def test_protocol_strings_exactly(hub):
    rx = raw_client(hub.port)
    tx = raw_client(hub.port, raw=False)  # BCM mode may send too
    hub_ready(hub, 1)
    tx.sendall(b"< send 010 8 0 1 2 a b c D ff >< send 12345678 0  >< send 7FF 1 5 >")
    got = recv_until(rx, 3)
    parts = got.replace(b"><", b">\n<").split(b"\n")
    assert len(parts) == 3
    f0 = parts[0].decode()
    assert f0.startswith("< frame 010 ") and f0.endswith(" 0001020A0B0C0DFF >")
    secs = f0.split()[3]
    assert secs.count(".") == 1 and len(secs.split(".")[1]) == 6
    assert parts[1].decode().startswith("< frame 12345678 ") and parts[1].endswith(b"  >")  # empty: double space
    assert parts[2].decode().endswith(" 05 >")
    tx.sendall(b"< echo >")
    assert tx.recv(64) == b"< echo >"
    assert recv_until(tx, 1, timeout=0.2) == b""  # a BCM-mode client receives no frames
    rx.close()
    tx.close()


def test_python_can_clients_fan_out_to_others_not_echoed(hub):
    buses = [open_bus("socketcand", port=hub.port) for _ in range(3)]
    try:
        hub_ready(hub, 3)
        buses[0].send(msg(0x10, b"\x01\x02"))
        buses[1].send(msg(0x1ABCDEF, b"", ext=True))
        buses[2].send(msg(0x7FF, bytes(range(8))))
        seen = {}
        for i, b in enumerate(buses):
            frames = []
            while True:
                m = b.recv(0.3)
                if m is None:
                    break
                frames.append((m.arbitration_id, m.is_extended_id, bytes(m.data)))
            seen[i] = frames
        all3 = [(0x10, False, b"\x01\x02"), (0x1ABCDEF, True, b""), (0x7FF, False, bytes(range(8)))]
        for i in range(3):
            assert seen[i] == [f for j, f in enumerate(all3) if j != i]  # others only, in hub order
    finally:
        for b in buses:
            b.shutdown()
    assert wait_for(lambda: not hub.stats().clients)
    st = hub.stats()
    assert st.frames_in == 3 and st.frames_out == 6 and st.dropped == 0


def test_channels_are_separate_buses(hub):
    a0 = raw_client(hub.port, "can0")
    b0 = raw_client(hub.port, "can0")
    c1 = raw_client(hub.port, "vcan1")
    hub_ready(hub, 3)
    a0.sendall(b"< send 001 1 1 >")
    assert b"< frame 001" in recv_until(b0, 1)
    assert recv_until(c1, 1, timeout=0.3) == b""
    for s in (a0, b0, c1):
        s.close()


def test_ordered_lossless_burst_between_python_can_clients(hub):
    a = open_bus("socketcand", port=hub.port)
    b = open_bus("socketcand", port=hub.port)
    try:
        hub_ready(hub, 2)
        n = 5000
        for k in range(n):
            a.send(msg(k % 0x800, k.to_bytes(4, "little")))
        got = []
        while len(got) < n:
            m = b.recv(2.0)
            if m is None:
                break
            got.append(int.from_bytes(m.data, "little"))
        assert got == list(range(n))
    finally:
        a.shutdown()
        b.shutdown()


def test_bounded_queue_drops_and_counts_for_a_stuck_reader_only():
    with Hub(port=0, queue_frames=200, settle_s=0.0) as hub:
        stuck = raw_client(hub.port, rcvbuf=4096)  # never reads
        good = raw_client(hub.port)
        good.settimeout(0.2)
        tx = raw_client(hub.port, raw=False)
        n = 60000
        line = b"< send 123 8 1 2 3 4 5 6 7 8 >"
        received = bytearray()
        stop = threading.Event()

        def reader():
            while not stop.is_set():
                try:
                    chunk = good.recv(1 << 16)
                except socket.timeout:
                    continue
                if not chunk:
                    return
                received.extend(chunk)

        t = threading.Thread(target=reader, daemon=True)
        t.start()
        for i in range(0, n, 500):
            tx.sendall(line * 500)
        assert wait_for(lambda: received.count(b">") >= n, 30)
        stop.set()
        t.join(10)
        st = hub.stats()
        per = {c.cid: c for c in st.clients}
        s_stuck, s_good = per[1], per[2]
        assert s_good.dropped == 0 and s_good.frames_out == n
        assert s_stuck.dropped > 0
        assert s_stuck.frames_out + s_stuck.dropped == n
        assert s_stuck.queued <= 200
        assert st.dropped == s_stuck.dropped
        for s in (stuck, good, tx):
            s.close()


@pytest.mark.parametrize("payload,reason", [
    (b"hello", "garbage"),
    (b"< open can0 >< rawmode >< send 0x1 1 1 >", "identifier"),
    (b"< open can0 >< send 010 9 1 2 3 4 5 6 7 8 9 >", "length"),
    (b"< open can0 >< send 010 2 1 >", "data bytes"),
    (b"< open can0 >< send 010 1 100 >", "data byte"),
    (b"< open can0 >< send 800 1 1 >", "out of range"),
    (b"< send 010 1 1 >", "before open"),
    (b"< open can0 >< frobnicate >", "unsupported"),
    (b"< open can0 >< send 010 1 " + b"1" * 600, "longer than"),
    (b"< open can0 >< send <010> 1 1 >", "inside"),
    (b"< open bad/name >", "channel name"),
])
def test_misbehaving_client_is_dropped_others_unaffected(hub, caplog, payload, reason):
    a = open_bus("socketcand", port=hub.port)
    b = open_bus("socketcand", port=hub.port)
    try:
        bad = socket.create_connection(("127.0.0.1", hub.port))
        bad.settimeout(5)
        assert bad.recv(64) == b"< hi >"
        bad.sendall(payload)
        tail = b""
        while True:  # the hub answers what was valid, then closes
            chunk = bad.recv(4096)
            if not chunk:
                break
            tail += chunk
        bad.close()
        assert wait_for(lambda: any(reason in (c.closed_reason or "") for c in hub.stats().closed))
        a.send(msg(0x55, b"\xAA"))
        m = b.recv(2.0)
        assert m is not None and m.arbitration_id == 0x55 and bytes(m.data) == b"\xAA"
        assert hub.stats().clients_rejected == 1
    finally:
        a.shutdown()
        b.shutdown()


def test_disconnect_mid_frame_discards_the_fragment(hub):
    rx = raw_client(hub.port)
    tx = raw_client(hub.port, raw=False)
    tx.sendall(b"< send 010 1 1 >< send 020 2 1")
    tx.close()
    got = recv_until(rx, 2, timeout=0.5)
    assert got.count(b"< frame") == 1 and b"< frame 010" in got
    assert wait_for(lambda: any("mid-message" in (c.closed_reason or "") for c in hub.stats().closed))
    rx.close()


def test_handshake_survives_traffic_during_connect(hub):
    """A client opening while frames stream must still read '< ok >' alone."""
    tx = open_bus("socketcand", port=hub.port)
    stop = threading.Event()
    sent = [0]

    def blast():
        while not stop.is_set():
            tx.send(msg(0x100, b"\x01"))
            sent[0] += 1

    t = threading.Thread(target=blast, daemon=True)
    t.start()
    try:
        for _ in range(15):
            b = open_bus("socketcand", port=hub.port)  # raises CanError on a mixed read
            m = b.recv(2.0)
            assert m is not None and m.arbitration_id == 0x100
            b.shutdown()
    finally:
        stop.set()
        t.join(5)
        tx.shutdown()
    assert sent[0] > 0


def test_stop_closes_clients_and_frees_the_port():
    hub = Hub(port=0)
    port = hub.start()
    c = raw_client(port)
    hub.stop()
    assert c.recv(64) == b""  # the hub closed the connection
    c.close()
    with pytest.raises(ConnectionRefusedError):
        socket.create_connection(("127.0.0.1", port), timeout=2)
    again = Hub(port=port)  # SO_REUSEADDR: rebinding right away works
    assert again.start() == port
    again.stop()
