"""bus.socketcand (interface press_socketcand) against the hub and python-can's own socketcand client."""

from __future__ import annotations

import time

import can
import pytest

from bus.hub import Hub
from bus.peer import exchange, expected_frame
from bus.socketcand import PressSocketcandBus
from bus.transport import open_bus, peer_closed

from tests.bus.test_bus_hub import raw_client, recv_until, wait_for
from tests.helpers import hub_ready


@pytest.fixture
def hub():
    with Hub(port=0, settle_s=0.05) as h:
        yield h


def _frames():
    return [expected_frame(0, k) for k in range(60)]        # std and ext ids, every DLC 0..8


def test_registered_as_a_python_can_interface_with_the_hub_defaults(hub):
    bus = open_bus("press_socketcand", port=hub.port)
    try:
        assert isinstance(bus, PressSocketcandBus) and bus.channel == "can0"
    finally:
        bus.shutdown()


@pytest.mark.parametrize("sender,receiver", [("press_socketcand", "socketcand"), ("socketcand", "press_socketcand"),
                                             ("press_socketcand", "press_socketcand")])
def test_frames_cross_between_the_two_clients_exactly(hub, sender, receiver):
    tx, rx = open_bus(sender, port=hub.port), open_bus(receiver, port=hub.port)
    try:
        hub_ready(hub, 2)
        for can_id, ext, data in _frames():
            tx.send(can.Message(arbitration_id=can_id, is_extended_id=ext, data=data))
        got = []
        while len(got) < 60:
            m = rx.recv(2.0)
            if m is None:
                break
            got.append((m.arbitration_id, bool(m.is_extended_id), bytes(m.data), m.dlc, m.is_rx))
            assert abs(m.timestamp - time.time()) < 60
        assert got == [(i, e, d, len(d), True) for i, e, d in _frames()]
    finally:
        tx.shutdown()
        rx.shutdown()


def test_protocol_lines_and_frames_right_after_the_handshake(hub):
    raw = raw_client(hub.port)
    bus = open_bus("press_socketcand", port=hub.port)       # its own settle delay: frames queue behind < ok >
    try:
        raw.sendall(b"< send 123 3 1 a ff >< send 1ABCDEF0 0  >")
        got = [bus.recv(2.0) for _ in range(2)]
        assert [(m.arbitration_id, m.is_extended_id, bytes(m.data)) for m in got] == [
            (0x123, False, b"\x01\x0a\xff"), (0x1ABCDEF0, True, b"")]
        bus.send(can.Message(arbitration_id=0x7FF, is_extended_id=False, data=b"\x00\x10\xab"))
        assert b"< frame 7FF " in recv_until(raw, 1) and recv_until(raw, 0, timeout=0.1) == b""
    finally:
        bus.shutdown()
        raw.close()


def test_verified_exchange_and_peer_closed():
    with Hub(port=0, settle_s=0.0) as hub:
        a, b = open_bus("press_socketcand", port=hub.port), open_bus("press_socketcand", port=hub.port)
        hub_ready(hub, 2)
        import threading

        res = {}
        t = threading.Thread(target=lambda: res.setdefault("b", exchange(b, 1, 0, 5000)))
        t.start()
        res["a"] = exchange(a, 0, 1, 5000)
        t.join()
        assert res["a"]["ok"] and res["b"]["ok"], res
        assert not peer_closed(a)
    assert wait_for(lambda: a.recv(0.05) is None and peer_closed(a))
    a.shutdown()
    b.shutdown()
