"""bus.inproc.InProcBus: python-can virtual-bus semantics without deep copies."""

from __future__ import annotations

import threading
import uuid

import can

from bus.inproc import InProcBus, _copy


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


def test_the_received_copy_is_what_the_message_constructor_makes():
    slots = [s for s in can.Message.__slots__ if s != "__weakref__"]
    for kw in ({"arbitration_id": 0x10, "is_extended_id": False, "data": bytes(range(8))},
               {"arbitration_id": 0x1ABCDE, "is_extended_id": True, "data": b"\x01", "is_fd": True,
                "bitrate_switch": True, "error_state_indicator": True},
               {"arbitration_id": 0x20, "is_remote_frame": True, "dlc": 4},
               {"arbitration_id": 0x7FF, "is_error_frame": True}):
        m = can.Message(timestamp=5.0, channel="a", is_rx=False, **kw)
        got = _copy(m, 12.5, "chan", True)
        want = can.Message(timestamp=12.5, arbitration_id=m.arbitration_id, is_extended_id=m.is_extended_id,
                           is_remote_frame=m.is_remote_frame, is_error_frame=m.is_error_frame, channel="chan",
                           dlc=m.dlc, data=bytearray(m.data), is_fd=m.is_fd, is_rx=True,
                           bitrate_switch=m.bitrate_switch, error_state_indicator=m.error_state_indicator)
        assert [getattr(got, s) for s in slots] == [getattr(want, s) for s in slots]
        assert type(got.data) is bytearray and got.data is not m.data
