"""Controller parameters over CAN (ControllerParameter 0x040 / Ack 0x041):
validation rules, staging, the swap at the first open-loop tick, acks and
counters, on python-can's virtual bus in one thread (lockstep)."""

import dataclasses
import uuid

import can
import numpy as np
import pytest

from bus import e2e
from bus.codec import Codec
from bus.dbc import load_database
from firmware import param_store as PR
from firmware.config import load_params
from firmware.node import FirmwareNode
from firmware.supervisor import ARMED, CMD_ARM, CMD_START, RUNNING
from firmware.synthetic import synthetic_image
from firmware import telemetry as T

DB = load_database()
CODEC = Codec(DB)
IMAGE = synthetic_image()          # window 5744 .. 6856, n = 10000
PARAMS = load_params()             # segments from 0 and 6300
Q16 = 1 << 16


def req(param, value, segment=0, gain_set=PR.SEGMENTS, tag=1):
    return PR.Request(gain_set=gain_set, segment=segment, parameter=param, value=value, tag=tag)


@pytest.mark.parametrize("r,expected", [
    (req(PR.KP, 3 * Q16, segment=1), PR.ACCEPTED),
    (req(PR.KP, 1000 * Q16), PR.ACCEPTED),
    (req(PR.KP, 1000 * Q16 + 1), PR.REJECTED_RANGE),
    (req(PR.KI, -1), PR.REJECTED_RANGE),
    (req(PR.EPSILON, 0), PR.REJECTED_RANGE),
    (req(PR.EPSILON, 100_000), PR.ACCEPTED),
    (req(PR.KD, Q16, segment=2), PR.REJECTED_SEGMENT),
    (req(PR.FROM_COUNT, 6000, segment=1), PR.ACCEPTED),
    (req(PR.FROM_COUNT, 0, segment=1), PR.REJECTED_ORDER),      # not above segment 0's start
    (req(PR.FROM_COUNT, 5, segment=0), PR.REJECTED_ORDER),      # segment 0 starts at the index
    (req(PR.FROM_COUNT, 10_000, segment=1), PR.REJECTED_RANGE),
    (req(PR.FROM_COUNT, 100, gain_set=PR.FIXED), PR.REJECTED_PARAMETER),
    (req(PR.KP, Q16, segment=1, gain_set=PR.FIXED), PR.REJECTED_SEGMENT),
    (req(7, 0), PR.REJECTED_PARAMETER),
])
def test_check_rules(r, expected):
    assert PR.check(PARAMS, 10_000, r) == expected


def test_store_validates_against_what_is_staged_and_counts():
    st = PR.ParameterStore(PARAMS, 10_000)
    assert st.request(req(PR.FROM_COUNT, 9000, segment=1)) == PR.ACCEPTED
    # validated against the staged 9000, not the current 6300: still fine (segment 1 is the last)
    assert st.request(req(PR.FROM_COUNT, 8000, segment=1, tag=2)) == PR.ACCEPTED
    assert st.request(req(PR.KP, -5, tag=3)) == PR.REJECTED_RANGE
    assert st.staged.segments[1].from_count == 8000 and st.current.segments[1].from_count == 6300
    done = st.swapped()
    assert [r.tag for r in done] == [1, 2]
    assert st.current.segments[1].from_count == 8000 and st.staged is None
    s = st.summary()
    assert s["received"] == 3 and s["applied"] == 2 and s["rejected"] == 1
    assert s["by_result"]["rejected_range"] == 1
    assert s["gains"]["segments"][1]["from_count"] == 8000
    for i in range(PR.MAX_PENDING):
        assert st.request(req(PR.KI, i, tag=i)) == PR.ACCEPTED
    assert st.request(req(PR.KI, 1)) == PR.REJECTED_BUSY


class Bench:
    """Test stand-in for plant and operator station on a virtual bus."""

    def __init__(self):
        ch = f"fp-{uuid.uuid4()}"
        self.bus = can.Bus(interface="virtual", channel=ch)
        self.node_bus = can.Bus(interface="virtual", channel=ch)
        self.node = FirmwareNode(self.node_bus, IMAGE, PARAMS, DB, lockstep=True)
        self.sensor = CODEC.packer("SensorFrame")
        self.sprot = e2e.protector_for(DB, "SensorFrame")
        self.oprot = e2e.protector_for(DB, "OperatorCommand")
        self.pprot = e2e.protector_for(DB, "ControllerParameter")
        self.posprot = e2e.protector_for(DB, "ServoPosition")
        self.ack = CODEC.packer("ControllerParameterAck")
        self.ack_check = e2e.checker_for(DB, "ControllerParameterAck")
        self.k = 5000
        self.ticks = 0
        self.acks = []

    def send(self, fid, data):
        self.bus.send(can.Message(arbitration_id=fid, is_extended_id=False, data=data))

    def tick(self, n=1, offset=-3):
        for _ in range(n):
            if self.ticks % 300 == 0:       # the amplifier's heartbeat and position, twice (arming needs both)
                self.send(0x702, bytes([5]))
                for _ in range(2):
                    self.send(0x282, self.posprot.seal(CODEC.packer("ServoPosition").pack(0, 0, IMAGE.uc[self.k], 0)))
            self.ticks += 1
            self.send(0x010, self.sprot.seal(self.sensor.pack(0, 0, 0, 0, self.k, 0, IMAGE.ref[self.k] + offset)))
            self.k = (self.k + 1) % IMAGE.n
            self.node.poll()
            self.collect()

    def operator(self, cmd):
        self.send(0x030, self.oprot.seal(CODEC.packer("OperatorCommand").pack(0, 0, cmd, 0)))
        self.node.poll()

    def parameter(self, r: PR.Request, raw_data=None):
        data = raw_data or self.pprot.seal(CODEC.packer("ControllerParameter").pack(
            0, 0, r.parameter, r.segment, r.gain_set, r.tag, r.value))
        self.send(0x040, data)
        self.node.poll()
        self.collect()

    def collect(self):
        while (m := self.bus.recv(0)) is not None:
            if m.arbitration_id == 0x041:
                assert self.ack_check.check(m.data) == e2e.OK
                v = dict(zip(self.ack.signals, self.ack.unpack(m.data)))
                self.acks.append(v)

    def close(self):
        summ = self.node.close()
        self.bus.shutdown()
        self.node_bus.shutdown()
        return summ


def test_change_waits_for_the_open_loop_then_applies_and_acks():
    b = Bench()
    b.tick(5)
    b.operator(CMD_ARM)
    b.tick(5)
    b.operator(CMD_START)
    b.tick(6000 - b.k)                 # into the window (5744 ..), loop closed
    assert b.node.sup.state == RUNNING
    assert b.node.isr.loop_was_on
    b.parameter(req(PR.KP, 5 * Q16, segment=1, tag=42))
    assert b.acks[-1]["ParamResult"] == PR.ACCEPTED and b.acks[-1]["AckTag"] == 42
    b.tick(6857 - b.k)                 # through the last window tick (6856): not swapped
    assert b.node.isr.gains[1][0] == 3 * Q16 and b.node.isr.shadow is not None
    assert not any(a["ParamResult"] == PR.APPLIED for a in b.acks)
    b.tick(1)                          # k = 6857, the first tick with the loop open: swapped
    assert b.node.isr.gains[1][0] == 5 * Q16 and b.node.isr.shadow is None
    applied = [a for a in b.acks if a["ParamResult"] == PR.APPLIED]
    assert [(a["AckTag"], a["AckSegment"], a["AckParameter"], a["ParamApplied"]) for a in applied] == \
        [(42, 1, PR.KP, 1)]
    assert b.node.params.segments[1].kp == 5 * Q16
    summ = b.close()
    assert summ.parameters["applied"] == 1 and summ.parameters["gains"]["segments"][1]["kp"] == 5.0


def test_new_gain_is_what_the_pid_uses_in_the_next_window():
    """P term of the incremental PID is Kp * delta e: after the change the
    segment-1 ticks use the new Kp."""
    b = Bench()
    b.tick(5)
    b.operator(CMD_ARM)
    b.tick(5)
    b.operator(CMD_START)
    b.tick(7000 - b.k)
    b.parameter(req(PR.KP, 7 * Q16, segment=1))
    b.parameter(req(PR.KI, 0, segment=1, tag=2))
    b.tick(2)
    assert [a["ParamResult"] for a in b.acks] == [PR.ACCEPTED, PR.ACCEPTED, PR.APPLIED, PR.APPLIED]
    start = b.node.isr.ring.written
    b.tick(10_000 - b.k + 6600)       # next revolution, through the segment-1 part of the window
    summ = b.close()
    recs = T.to_array(bytes(b.node.isr.ring.buf[:b.node.isr.ring.head * T.SIZE]))[start:]
    seg1 = recs[(recs["k"] >= 6300) & (recs["k"] <= 6600) & ((recs["flags"] & T.F_LOOP) != 0)]
    assert len(seg1) > 250
    assert (seg1["i"] == 0).all()                          # Ki 0 in segment 1
    de = np.diff(seg1["e"].astype(np.int64))
    assert np.array_equal(seg1["p"][1:], 7 * Q16 * de)     # Kp 7 exactly
    assert summ.state == "RUNNING"


def test_rejections_are_answered_and_counted_and_bad_e2e_is_ignored():
    b = Bench()
    b.tick(3)
    b.parameter(req(PR.KD, 2000 * Q16, tag=5))
    b.parameter(req(PR.FROM_COUNT, 100, segment=0, tag=6))
    assert [(a["ParamResult"], a["AckTag"], a["ParamRejected"]) for a in b.acks] == \
        [(PR.REJECTED_RANGE, 5, 1), (PR.REJECTED_ORDER, 6, 2)]
    good = b.pprot.seal(CODEC.packer("ControllerParameter").pack(0, 0, PR.KP, 0, 0, 7, Q16))
    bad = bytearray(good)
    bad[5] ^= 0x01                     # CRC no longer matches
    b.parameter(None, raw_data=bytes(bad))
    assert len(b.acks) == 2            # no answer to a frame that failed E2E
    b.tick(2)
    summ = b.close()
    assert summ.parameters["rejected"] == 2 and summ.parameters["e2e_rejected"] == 1
    assert b.node.isr.gains[0][0] == PARAMS.segments[0].kp


def test_from_count_change_moves_the_segment_switch():
    b = Bench()
    b.tick(2)
    b.parameter(req(PR.FROM_COUNT, 6000, segment=1))
    b.tick(1)                          # INIT: loop open, swapped at once
    assert b.node.isr.seg[5999] == 0 and b.node.isr.seg[6000] == 1
    assert b.node.isr.tab[6000][3] == 2 and b.node.isr.tab[5999][3] == 1   # 1 + segment inside the window
    assert b.node.isr.tab[100][3] == 0                                      # outside the window
    b.close()
