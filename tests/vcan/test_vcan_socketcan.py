"""python-can's socketcan interface: what the loopback hub does not exercise.

* Kernel timestamps: the kernel stamps a frame once, when it arrives; every
  socket reads the same stamp (python-can via SO_TIMESTAMPNS), whenever it
  reads it, on the wall clock.
* Receive filters: python-can hands ``can_filters`` to the kernel
  (CAN_RAW_FILTER): the filter appears in /proc/net/can, its match counter
  counts, and standard and extended identifiers are told apart.
* Error frames: python-can asks for every error class (CAN_RAW_ERR_FILTER)
  unless ``ignore_rx_error_frames``; id filters do not stop them.
* Direction: a frame another socket of this host sent arrives with
  ``is_rx=False`` (the kernel's MSG_DONTROUTE: made on this host), so the
  nodes cannot tell their own echoes by it; the firmware latches a
  ServoCommand that cansend sends (a spoof from another process).
"""

from __future__ import annotations

import time
from pathlib import Path

import can
import pytest

from vcan_tools import CHANNEL, run_tool


def _bus(**kw) -> can.BusABC:
    return can.Bus(interface="socketcan", channel=CHANNEL, **kw)


def _drain(bus: can.BusABC, timeout: float = 0.5) -> list[can.Message]:
    out = []
    while (m := bus.recv(timeout)) is not None:
        out.append(m)
        timeout = 0.2
    return out


@pytest.fixture
def buses():
    opened: list[can.BusABC] = []

    def make(**kw):
        b = _bus(**kw)
        opened.append(b)
        return b

    yield make
    for b in opened:
        b.shutdown()


def test_kernel_timestamps_are_taken_on_arrival_and_shared_by_every_socket(buses):
    tx, a, b = buses(), buses(), buses()
    t0 = time.time()
    for i in range(50):
        tx.send(can.Message(arbitration_id=0x5A0, is_extended_id=False, data=bytes([i])))
    t1 = time.time()
    time.sleep(0.5)                       # read well after arrival: the stamp must not move
    ra, rb = _drain(a), _drain(b)
    assert [bytes(m.data) for m in ra] == [bytes([i]) for i in range(50)] == [bytes(m.data) for m in rb]
    assert [m.timestamp for m in ra] == [m.timestamp for m in rb]          # one stamp per skb
    stamps = [m.timestamp for m in ra]
    assert stamps == sorted(stamps)
    assert t0 - 0.001 <= stamps[0] and stamps[-1] <= t1 + 0.001             # wall clock, at arrival
    assert time.time() - stamps[-1] >= 0.45                                  # not when read


def test_receive_filters_run_in_the_kernel(buses):
    tx = buses()
    std = buses(can_filters=[{"can_id": 0x010, "can_mask": 0x7FF, "extended": False}])
    ext = buses(can_filters=[{"can_id": 0x010, "can_mask": 0x1FFFFFFF, "extended": True}])
    lists = "".join(Path(f"/proc/net/can/{n}").read_text() for n in ("rcvlist_fil", "rcvlist_sff", "rcvlist_eff")
                    if Path(f"/proc/net/can/{n}").exists())
    mine = [line.split() for line in lists.splitlines() if line.split()[:1] == [CHANNEL]]
    assert any(f[1].lstrip("0") == "10" for f in mine), lists                # the kernel holds our filter
    frames = [(0x010, False), (0x010, True), (0x011, False), (0x7E5, False), (0x210, False), (0x010, False)]
    for i, (fid, x) in enumerate(frames):
        tx.send(can.Message(arbitration_id=fid, is_extended_id=x, data=bytes([i])))
    assert [(m.arbitration_id, m.is_extended_id, m.data[0]) for m in _drain(std)] == [(0x010, False, 0),
                                                                                     (0x010, False, 5)]
    assert [(m.arbitration_id, m.is_extended_id, m.data[0]) for m in _drain(ext)] == [(0x010, True, 1)]
    std.set_filters(None)                                                    # at run time: everything again
    tx.send(can.Message(arbitration_id=0x7E5, is_extended_id=False, data=b"\x07"))
    assert [m.arbitration_id for m in _drain(std)] == [0x7E5]


def test_error_frames_reach_sockets_unless_ignored_and_pass_id_filters(buses, can_utils):
    every = buses()
    filtered = buses(can_filters=[{"can_id": 0x010, "can_mask": 0x7FF, "extended": False}])
    deaf = buses(ignore_rx_error_frames=True)
    run_tool("cansend", CHANNEL, "20000080#0000000000000000")                # CAN_ERR_BUSERROR
    run_tool("cansend", CHANNEL, "20000004#0004000000000000")                # CAN_ERR_CRTL, RX warning
    for bus in (every, filtered):
        got = _drain(bus)
        assert [(m.is_error_frame, m.arbitration_id, bytes(m.data)) for m in got] == [
            (True, 0x080, bytes(8)), (True, 0x004, bytes([0, 4, 0, 0, 0, 0, 0, 0]))]
    assert _drain(deaf, 0.3) == []


def test_frames_from_another_process_arrive_with_is_rx_false(buses, can_utils):
    rx = buses()
    run_tool("cansend", CHANNEL, "123#01")
    (m,) = _drain(rx)
    assert m.arbitration_id == 0x123 and m.is_rx is False       # MSG_DONTROUTE: made on this host


def test_firmware_latches_a_spoofed_command_from_another_process(buses, can_utils):
    from bus.dbc import load_database
    from firmware import faults as F
    from firmware.config import load_params
    from firmware.node import FirmwareNode
    from firmware.synthetic import synthetic_image

    node = FirmwareNode(buses(), synthetic_image(), load_params(), load_database(), lockstep=True, measure=False)
    node.poll()
    assert not node.isr.faults.active(F.COMMAND_SPOOF)
    run_tool("cansend", CHANNEL, "020#1122")                    # our identifier, another sender, short
    deadline = time.monotonic() + 10
    while not node.isr.faults.active(F.COMMAND_SPOOF) and time.monotonic() < deadline:
        node.poll()
        time.sleep(0.01)
    assert node.isr.faults.active(F.COMMAND_SPOOF)
