"""bus.inproc.InProcBus: python-can virtual-bus semantics without deep copies."""

from __future__ import annotations

import threading
import uuid

import can

from bus.inproc import InProcBus


def _pair(**kw):
    ch = uuid.uuid4().hex
    return InProcBus(ch, **kw), InProcBus(ch, **kw)


def test_frames_reach_the_others_as_independent_rx_messages():
    a, b = _pair()
    try:
        payload = bytearray(b"\x01\x02\x03")
        sent = can.Message(arbitration_id=0x123, data=payload, is_extended_id=False)
        a.send(sent)
        payload[0] = 0xFF                       # the sender reuses its buffer
        got = b.recv(0)
        assert got is not sent and got.is_rx
        assert (got.arbitration_id, bytes(got.data), got.dlc, got.is_extended_id) == (0x123, b"\x01\x02\x03", 3, False)
        assert got.timestamp > 0 and got.channel == a.channel_id
        assert a.recv(0) is None                # no echo of one's own frames
        assert b.recv(0) is None
    finally:
        a.shutdown()
        b.shutdown()


def test_own_messages_filters_and_order():
    a, b = _pair(receive_own_messages=True)
    try:
        b.set_filters([{"can_id": 0x10, "can_mask": 0x7FF}])
        for i in (0x10, 0x20, 0x10):
            a.send(can.Message(arbitration_id=i, data=bytes([i]), is_extended_id=False))
        assert [m.arbitration_id for m in iter(lambda: a.recv(0), None)] == [0x10, 0x20, 0x10]
        assert [bytes(m.data) for m in iter(lambda: b.recv(0), None)] == [b"\x10", b"\x10"]
    finally:
        a.shutdown()
        b.shutdown()


def test_blocking_recv_wakes_on_a_frame_from_another_thread():
    a, b = _pair()
    try:
        t = threading.Timer(0.05, lambda: a.send(can.Message(arbitration_id=1, data=b"x", is_extended_id=False)))
        t.start()
        got = b.recv(5.0)
        t.join()
        assert got is not None and bytes(got.data) == b"x"
        assert b.recv(0.01) is None
    finally:
        a.shutdown()
        b.shutdown()
