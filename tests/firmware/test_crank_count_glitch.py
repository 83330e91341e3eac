"""A crank-count glitch is rejected and latched, and the sensor path recovers.

The defect (found by the soak and the random feed): one in-sequence
SensorFrame (valid CRC and alive counter) whose CrankCount jumped was
rejected, but the ISR's reference count stayed where it was, so every later
frame -- one pulse further than the reference expected, in sequence --
failed the crank-count check too.  The sensor path was dead: a FaultReset
re-armed and the sensor timeout tripped at once, for good.

Checked through the FirmwareNode (frames in, ServoCommands out):

* the glitch frame is not used, latches SensorPlausibility (RUNNING ->
  FAULT) and is never the reference: the frame after it is used;
* FaultReset then re-arms, Start closes the loop again;
* a count that really moved (the sensor re-referenced) is taken only after
  RESYNC_FRAMES consecutive frames that agree with each other; a chain
  broken by a glitch or a lost frame starts again;
* nothing a glitch carried reaches the slider: the commands during and
  after it stay rate limited and inside the soft limits.
"""

from __future__ import annotations

import dataclasses

import can

from bus import e2e
from bus.codec import Codec
from bus.dbc import load_database
from bus.inproc import CaptureBus
from firmware import faults as F
from firmware.config import load_params
from firmware.isr import RESYNC_FRAMES
from firmware.node import FirmwareNode
from firmware.supervisor import ARMED, CMD_ARM, CMD_RESET, CMD_START, FAULT, RUNNING
from firmware.synthetic import synthetic_image
from firmware import telemetry as T
from firmware.telemetry import F_USED

DB = load_database()
CODEC = Codec(DB)
IMAGE = synthetic_image()
SENSOR = CODEC.packer("SensorFrame")
COMMAND = CODEC.packer("ServoCommand")
OPERATOR = CODEC.packer("OperatorCommand")
POSITION = CODEC.packer("ServoPosition")
ENABLE, TARGET = COMMAND.index["Enable"], COMMAND.index["TargetPosition"]
PERIOD_US = 300
K0 = 5600            # inside the working window: Start closes the loop


class Rig:
    """A FirmwareNode fed frame by frame with explicit time; the sensor
    node's count ``k`` is where the crank is, ``offset`` what its count
    carries on top (0: honest)."""

    def __init__(self) -> None:
        self.bus = CaptureBus()
        self.t = 0
        self.node = FirmwareNode(self.bus, IMAGE, dataclasses.replace(load_params(), auto_start=False), DB,
                                 lockstep=False, measure=False, clock_us=lambda: self.t)
        self.isr, self.sup = self.node.isr, self.node.sup
        self.prot = {name: e2e.protector_for(DB, name) for name in ("SensorFrame", "OperatorCommand",
                                                                     "ServoPosition")}
        self.k = K0
        self.sent_at_glitch = 0

    def frame(self, fid: int, data: bytes) -> None:
        self.node.handle(can.Message(arbitration_id=fid, is_extended_id=False, dlc=len(data), data=data), self.t)
        self.node.timers(self.t)

    def amplifier(self) -> None:
        """Heartbeat and two ServoPositions where the slider is commanded (or on the plan)."""
        self.frame(0x702, bytes([5]))
        at = self.isr.up_prev if self.isr.up_valid else IMAGE.uc[self.k]
        for _ in range(2):
            self.frame(POSITION.frame_id, self.prot["ServoPosition"].seal(POSITION.pack(0, 0, at, 0)))

    def operator(self, cmd: int) -> None:
        self.frame(OPERATOR.frame_id, self.prot["OperatorCommand"].seal(OPERATOR.pack(0, 0, cmd, 0)))

    def sensor(self, shift: int = 0, *, skip: int = 0) -> bool:
        """The crank advances one pulse (``skip`` more lost: their frames
        are never sent); the frame carries the crank's count plus ``shift``.
        Returns whether the ISR used the frame."""
        for _ in range(skip):
            self.k = (self.k + 1) % IMAGE.n
            self.prot["SensorFrame"].seal(bytes(8))    # sent and lost: the alive counter moves on
        self.k = (self.k + 1) % IMAGE.n
        self.t += PERIOD_US * (1 + skip)
        if self.t % 20_000 < PERIOD_US * (1 + skip):
            self.amplifier()
        kk = (self.k + shift) % IMAGE.n
        self.frame(SENSOR.frame_id, self.prot["SensorFrame"].seal(SENSOR.pack(0, 0, 0, 0, kk, 0, IMAGE.ref[self.k])))
        return bool(self.last_record()["flags"] & F_USED)

    def last_record(self):
        ring = self.isr.ring
        off = ring.last_offset()
        return T.to_array(bytes(ring.buf[off:off + T.SIZE]))[0]

    def run(self, frames: int) -> list[bool]:
        return [self.sensor() for _ in range(frames)]

    def commands(self) -> list[tuple]:
        return [COMMAND.unpack(d) for fid, d in self.bus.sent if fid == COMMAND.frame_id]

    def running(self) -> None:
        self.amplifier()
        self.operator(CMD_ARM)
        assert self.sup.state == ARMED
        self.run(20)
        self.operator(CMD_START)
        self.run(80)
        assert self.sup.state == RUNNING


def test_one_glitch_is_rejected_latched_and_the_next_frame_is_used():
    r = Rig()
    r.running()
    assert not r.sensor(500)            # in sequence, CRC valid, count 500 ahead
    assert r.sup.state == FAULT
    assert r.isr.faults.active(F.SENSOR_PLAUSIBILITY)
    used = r.run(50)
    assert all(used), "the frame after the glitch is checked against the crank, not against a stale count"
    assert r.isr.crank_resyncs == 0                       # nothing re-referenced: the glitch was never taken


def test_fault_reset_after_a_glitch_rearms_and_start_closes_the_loop():
    r = Rig()
    r.running()
    r.sensor(3000)
    r.run(100)
    r.amplifier()
    r.operator(CMD_RESET)
    assert r.sup.state == ARMED and r.isr.faults.flags == 0
    r.run(60)
    assert r.sup.state == ARMED and r.isr.faults.flags == 0    # no sensor timeout, no plausibility fault
    r.operator(CMD_START)
    r.run(1500)             # the slider's catch-up from the retract position, then the start interlock
    assert r.sup.state == RUNNING and r.isr.faults.flags == 0


def test_glitch_then_reset_repeated_every_few_frames_keeps_recovering():
    r = Rig()
    r.running()
    for j in range(5):
        r.sensor(7 + 977 * j)
        assert r.sup.state == FAULT
        r.run(30)
        r.amplifier()
        r.operator(CMD_RESET)
        assert r.sup.state == ARMED, j
        r.run(10)
        assert r.sup.state == ARMED, j


def test_a_count_that_really_moved_is_taken_after_a_chain_of_agreeing_frames():
    r = Rig()
    r.running()
    shift = 40                                             # the sensor's count re-referenced by 40 pulses
    used = [r.sensor(shift) for _ in range(RESYNC_FRAMES + 20)]
    assert used == [False] * RESYNC_FRAMES + [True] * 20
    assert r.isr.crank_resyncs == 1
    assert r.sup.state == FAULT                            # latched all the same: reset is the operator's


def test_a_chain_broken_by_a_glitch_or_a_lost_frame_starts_again():
    r = Rig()
    r.running()
    shift = 40
    used = [r.sensor(shift) for _ in range(RESYNC_FRAMES - 1)]
    used.append(r.sensor(2000))                # a glitch inside the chain
    used += [r.sensor(shift) for _ in range(RESYNC_FRAMES - 1)]
    used.append(r.sensor(shift, skip=1))       # a frame lost: not in sequence
    assert not any(used) and r.isr.crank_resyncs == 0
    used = [r.sensor(shift) for _ in range(RESYNC_FRAMES + 3)]
    assert used == [False] * (RESYNC_FRAMES - 1) + [True] * 4
    assert r.isr.crank_resyncs == 1


def test_nothing_a_glitch_carries_reaches_the_slider():
    r = Rig()
    r.running()
    before = len(r.commands())
    r.sensor(2500)
    r.run(40)
    r.amplifier()
    r.operator(CMD_RESET)
    r.run(200)
    cmds = r.commands()[before - 1:]
    rate = r.isr.rate
    steps = [abs(b[TARGET] - a[TARGET]) for a, b in zip(cmds, cmds[1:])]
    assert max(steps) <= rate
    assert all(IMAGE.slider_min_cu <= c[TARGET] <= IMAGE.slider_max_cu for c in cmds if c[ENABLE])
    assert len(cmds) == 242                                # every frame answered, the glitch too
