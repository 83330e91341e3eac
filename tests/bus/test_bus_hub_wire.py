"""Wire emulation in the hub: arbitration by identifier, one frame on the wire at a time.

Ordering only (no timing assertions): at 1,000 bit/s a frame occupies the
emulated wire for 47 .. 135 ms, so frames sent while the first one is on the
wire are all pending when it goes idle, however loaded the machine is.
"""

from __future__ import annotations


import pytest

from bus.busload import frame_bits
from bus.hub import Hub
from bus.wire import arbitration_key

from tests.bus.test_bus_hub import raw_client, recv_until, wait_for
from tests.helpers import hub_ready

BITRATE = 1_000


def _ids(buf: bytes) -> list[str]:
    return [line.split()[2].decode() for line in buf.replace(b"><", b">\n<").split(b"\n") if line.strip()]


def _stamps(buf: bytes) -> list[float]:
    return [float(line.split()[3]) for line in buf.replace(b"><", b">\n<").split(b"\n") if line.strip()]


def test_arbitration_key_orders_like_the_analysis():
    ids = [(0x123 << 18 | 5, True), (0x123, False), (0x010, False), (0x7FF, False), (0x00000001, True)]
    got = sorted(ids, key=lambda x: arbitration_key(*x))
    # 0x00000001 ext has base id 0: it beats every standard id but 0x000
    assert got == [(0x00000001, True), (0x010, False), (0x123, False), (0x123 << 18 | 5, True), (0x7FF, False)]


def test_pending_frames_go_by_identifier_when_the_wire_goes_idle():
    with Hub(port=0, settle_s=0.0, bitrate=BITRATE) as hub:
        rx = raw_client(hub.port)
        a, b = raw_client(hub.port), raw_client(hub.port)
        hub_ready(hub, 3)
        a.sendall(b"< send 300 8 0 0 0 0 0 0 0 0 >")          # starts on the idle wire at once
        assert wait_for(lambda: hub.frames_in == 1)
        # while 0x300 is on the wire (135 ms): a burst from b and two from a
        b.sendall(b"< send 250 1 1 >< send 200 2 1 2 >< send 12345678 0  >")
        a.sendall(b"< send 100 0  >< send 048D159E 0  >")   # ext id with base 0x123 vs std 0x123 below
        b.sendall(b"< send 123 0  >")
        got = recv_until(rx, 7, timeout=10.0)
        st = hub.wire_stats()["can0"]
    ids = _ids(got)
    # 0x300 first (it was alone); then by arbitration; 0x12345678 has base id 0x48D
    assert ids == ["300", "100", "123", "048D159E", "200", "250", "12345678"]
    assert st["frames"] == 7 and st["dropped"] == 0
    assert st["response"]["0x300"]["n"] == 1
    # the wire's own timeline: each frame ends one transmission time after the previous
    stamps = _stamps(got)
    bits = [frame_bits(8), frame_bits(0), frame_bits(0), frame_bits(0, True), frame_bits(2), frame_bits(1),
            frame_bits(0, True)]
    for i in range(1, 7):
        assert stamps[i] - stamps[i - 1] == pytest.approx(bits[i] / BITRATE, abs=1e-3)


def test_equal_identifiers_keep_their_order_and_receivers_all_see_one_order():
    with Hub(port=0, settle_s=0.0, bitrate=BITRATE * 10) as hub:
        rx1, rx2 = raw_client(hub.port), raw_client(hub.port)
        tx = raw_client(hub.port)
        hub_ready(hub, 3)
        tx.sendall(b"".join(b"< send 010 1 %x >" % i for i in range(12)) + b"< send 00F 1 ff >")
        g1, g2 = recv_until(rx1, 13, timeout=10.0), recv_until(rx2, 13, timeout=10.0)
    d1 = [line.split()[-2] for line in g1.replace(b"><", b">\n<").split(b"\n")]
    d2 = [line.split()[-2] for line in g2.replace(b"><", b">\n<").split(b"\n")]
    assert d1 == d2
    # one batch: all pending at once; 0x00F wins, then the 0x010s in the order sent
    assert d1 == [b"FF"] + [b"%02X" % i for i in range(12)]


def test_bitrate_out_of_range_is_refused():
    with pytest.raises(ValueError, match="1000 .. 1000000"):
        Hub(port=0, bitrate=2_000_000)
