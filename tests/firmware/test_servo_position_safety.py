"""ServoPosition can never steer an enabled ServoCommand outside the soft limits.

The defect this guards against (found by fuzzing the node in process): in
INIT an unprotected, unchecked ServoPosition (0x282) with a garbage
ActualPosition became the held target, an E2E-valid Arm armed the
controller, the next sensor frame tripped a fault and the FAULT retract
started from -1,506,598,614 cu against soft limits of -65,536 .. 812,646.

Three layers are tested here, each on its own:

* the node: ServoPosition is E2E checked (config/press.dbc) and the ISR's
  plausibility check (soft limits, agreement with the commanded target)
  rejects and counts what fails; arming needs a fresh accepted one;
* the ISR: ``Isr.command``, the only place a ServoCommand is built, clamps
  an enabled target that got past those checks to the soft limits and
  latches SoftLimit (the invariant holds by construction);
* the property: for any sequence of frames (random identifiers of the DBC,
  lengths and payloads, half of the protected ones resealed with a valid
  CRC and counter, valid sensor frames with offsets and jumps, Arm/Start
  and other operator commands, servo positions honest and not, heartbeats,
  time passing), every ServoCommand the node sends with Enable = 1 has its
  TargetPosition inside the image's soft limits.
"""

from __future__ import annotations

import dataclasses

import can
import pytest
from hypothesis import HealthCheck, event, given, settings
from hypothesis import strategies as st

from bus import e2e
from bus.codec import Codec
from bus.dbc import e2e_data_id, load_database
from bus.inproc import CaptureBus
from firmware import faults as F
from firmware.config import load_params
from firmware.node import FirmwareNode
from firmware.supervisor import (ARMED, CMD_ARM, CMD_NONE, CMD_RESET, CMD_SETMODE, CMD_START, CMD_STOP, FAULT,
                                 INIT, RUNNING, STATE_NAMES)
from firmware.synthetic import synthetic_image

DB = load_database()
CODEC = Codec(DB)
IMAGE = synthetic_image()
SENSOR = CODEC.packer("SensorFrame")
COMMAND = CODEC.packer("ServoCommand")
OPERATOR = CODEC.packer("OperatorCommand")
POSITION = CODEC.packer("ServoPosition")
STATUS = CODEC.packer("ServoStatus")
QUICK_STOP_BIT = COMMAND.index["QuickStop"]
ENABLE, TARGET = COMMAND.index["Enable"], COMMAND.index["TargetPosition"]
IDS = sorted(m.frame_id for m in DB.messages)
PROTECTED = {m.frame_id: m.name for m in DB.messages if e2e_data_id(m) is not None}
LENGTH = {m.frame_id: m.length for m in DB.messages}
SMIN, SMAX = IMAGE.slider_min_cu, IMAGE.slider_max_cu
GARBAGE_CU = -1_506_598_614          # the fuzzer's ActualPosition
PERIOD_US = 300
K0 = 2000


class RecordingBus(CaptureBus):
    """The node's bus, with the ServoCommands it sent unpacked."""

    def commands(self) -> list[tuple]:
        return [COMMAND.unpack(d) for fid, d in self.sent if fid == COMMAND.frame_id and len(d) == 8]


class Rig:
    """A FirmwareNode fed frame by frame, with explicit time, and the
    senders' E2E protectors (one per protected message: resealed frames
    carry a valid CRC and the next alive counter)."""

    def __init__(self, impl: str = "python", **over) -> None:
        params = dataclasses.replace(load_params(), **over)
        self.bus = RecordingBus()
        self.node = FirmwareNode(self.bus, IMAGE, params, DB, lockstep=False, measure=False,
                                 clock_us=lambda: self.t, impl=impl)
        self.isr = self.node.isr
        self.sup = self.node.sup
        self.prot = {fid: e2e.protector_for(DB, name) for fid, name in PROTECTED.items()}
        self.t = 0
        self.k = K0
        self.states = {INIT}

    def frame(self, fid: int, data: bytes) -> None:
        self.node.handle(can.Message(arbitration_id=fid, is_extended_id=False, dlc=len(data), data=data), self.t)
        self.node.timers(self.t)
        self.states.add(self.sup.state)

    def sealed(self, fid: int, raw: bytes) -> None:
        self.frame(fid, self.prot[fid].seal(raw))

    def heartbeat(self, nmt: int = 5) -> None:
        self.frame(0x702, bytes([nmt]))

    def position(self, actual: int, seal: bool = True, times: int = 1) -> None:
        """ServoPosition frames reporting ``actual`` (a disabled servo's is
        confirmed by the next one: ``times=2`` before an Arm)."""
        for _ in range(times):
            raw = POSITION.pack(0, 0, actual, 0)
            if seal:
                self.sealed(POSITION.frame_id, raw)
            else:
                self.frame(POSITION.frame_id, raw)

    def status(self, fault: int = 0, code: int = 0, enabled: int = 1, quick_stop: int = 0) -> None:
        """A ServoStatus (Ready = no fault)."""
        self.sealed(STATUS.frame_id, STATUS.pack(0, 0, 0 if fault else 1, enabled, quick_stop, fault, code,
                                                 0, 0, 0))

    def operator(self, cmd: int, mode: int = 0) -> None:
        self.sealed(OPERATOR.frame_id, OPERATOR.pack(0, 0, cmd, mode))

    def sensor(self, offset: int = 0, dk: int = 1, enc_fault: int = 0, y: int | None = None) -> tuple:
        self.k = (self.k + dk) % IMAGE.n
        self.t += PERIOD_US * max(dk, 1)
        yy = IMAGE.ref[self.k] + offset if y is None else y
        self.sealed(SENSOR.frame_id, SENSOR.pack(0, 0, 0, enc_fault, self.k, 0, yy))
        return COMMAND.unpack(self.bus.sent[-1][1]) if self.bus.sent[-1][0] == COMMAND.frame_id else None

    def wait(self, us: int) -> None:
        self.t += us
        self.node.timers(self.t)
        self.states.add(self.sup.state)

    def enabled_outside(self) -> list[int]:
        return [c[TARGET] for c in self.bus.commands() if c[ENABLE] and not SMIN <= c[TARGET] <= SMAX]


# -- the reproduction ------------------------------------------------------------------------------------------------

def test_garbage_servo_position_in_init_then_arm_then_fault_sends_nothing_outside():
    """The fuzzer's sequence, through the node: garbage ActualPosition in
    INIT (as sent, and resealed with a valid CRC and counter), an E2E-valid
    Arm, a sensor frame that trips a fault."""
    r = Rig()
    r.heartbeat()
    r.sensor()
    r.position(GARBAGE_CU, seal=False)              # unprotected: fails the CRC
    r.position(GARBAGE_CU)                          # a valid CRC: fails the range check
    assert r.node.servo_position_rejected == {"e2e": 1, "range": 1, "disagree": 0}
    assert r.isr.servo_actual_valid is False
    init_cmd = r.sensor()
    assert init_cmd[ENABLE] == 0 and init_cmd[TARGET] != GARBAGE_CU
    rejected = r.sup.rejected
    r.operator(CMD_ARM)
    assert r.sup.state == INIT and r.sup.rejected == rejected + 1     # no plausible, fresh position: no arming
    summ = r.node.summary()
    assert summ.arm_refused == {"bad_image": 0, "faults": 0, "heartbeat": 0, "servo_position": 1,
                                "servo_alarm": 0}
    assert summ.arm_blocker == "servo_position"                         # the reason, in the summary
    r.sensor(offset=500)                            # a jump (would trip the fault)
    r.sensor(enc_fault=1)
    for _ in range(50):
        r.sensor()
    assert r.enabled_outside() == []
    assert all(c[ENABLE] == 0 for c in r.bus.commands())


def test_the_same_sequence_with_an_honest_position_arms_and_retracts_inside():
    """Garbage after an honest position: the honest one stays the target;
    Arm, the fault, the retract: every enabled target inside."""
    r = Rig()
    r.heartbeat()
    honest = IMAGE.uc[K0] - 3000
    r.position(honest, times=2)
    r.sensor()
    r.position(GARBAGE_CU)
    r.position(SMAX + 1)                            # just outside: the range check is the soft limits
    assert r.node.servo_position_rejected["range"] == 2
    assert r.isr.servo_actual == honest
    assert r.sensor()[TARGET] == honest             # INIT holds the honest position
    r.operator(CMD_ARM)
    assert r.sup.state == ARMED
    first = r.sensor()
    assert first[ENABLE] == 1 and abs(first[TARGET] - honest) <= r.isr.rate
    r.sensor(offset=500)                            # encoder jump: FAULT, retract
    assert r.sup.state == FAULT and r.isr.faults.active(F.ENCODER_JUMP)
    for _ in range(400):
        r.sensor()
    r.wait(20_000)                                  # frames stop: the node's own safe commands
    assert r.node.safe_commands > 0
    assert r.enabled_outside() == []
    assert r.isr.up_prev == r.isr.retract_cu


def test_isr_command_clamps_a_target_that_bypassed_the_checks_and_latches_soft_limit():
    """Defence in depth: a servo position planted past on_servo_position
    (the old defect's path) is clamped by Isr.command, SoftLimit latches,
    and the FAULT retract starts at the limit."""
    r = Rig()
    r.heartbeat()
    r.position(IMAGE.uc[K0], times=2)
    r.sensor()
    r.isr.servo_actual = GARBAGE_CU                 # planted: no check ran
    r.sensor()                                      # INIT: Enable 0 at the planted value
    r.operator(CMD_ARM)
    assert r.sup.state == ARMED
    c = r.sensor()                                  # ARMED: the rate limit starts at the planted value
    assert c[ENABLE] == 1 and c[TARGET] == SMIN
    assert r.sup.state == FAULT and r.isr.faults.active(F.SOFT_LIMIT)
    for _ in range(5):
        c = r.sensor()
        assert c[ENABLE] == 1 and SMIN <= c[TARGET] <= SMAX
    assert c[TARGET] == min(SMIN + 5 * r.isr.rate, r.isr.retract_cu)   # retracting from the limit
    assert r.enabled_outside() == []
    # and without a sensor frame (safe_command goes through the same builder)
    r2 = Rig()
    r2.heartbeat()
    r2.position(IMAGE.uc[K0], times=2)
    r2.operator(CMD_ARM)
    r2.sensor()
    r2.sensor(offset=500)
    assert r2.sup.state == FAULT
    r2.isr.up_prev = 2 * SMAX                       # planted
    r2.wait(10 * PERIOD_US)
    assert r2.node.safe_commands == 1 and r2.enabled_outside() == []
    assert r2.isr.up_prev == SMAX


def test_a_position_away_from_the_command_is_rejected_counted_and_never_a_target():
    r = Rig(servo_pos_window_cu=20_000)           # both sides of the window inside the soft limits
    r.heartbeat()
    r.position(IMAGE.uc[K0], times=2)
    r.operator(CMD_ARM)
    for _ in range(5):
        r.sensor()
    commanded = r.isr.up_prev
    w = r.isr.pos_window
    r.position(commanded + w + 1)                   # in range, too far from the command
    r.position(commanded - w - 1)
    assert r.node.servo_position_rejected == {"e2e": 0, "range": 0, "disagree": 2}
    r.position(commanded + w)                       # at the window's edge: plausible
    assert r.isr.servo_actual == commanded + w
    assert r.node.summary().servo_position.rejected["disagree"] == 2
    # in INIT (Enable 0 sent) the servo may be anywhere inside the limits
    r.sensor(offset=500)
    r.heartbeat()
    r.operator(CMD_RESET)                           # re-arms: the last position is fresh
    assert r.sup.state == ARMED
    r.sensor(offset=0)
    assert r.sup.state == ARMED


def test_arming_and_rearming_need_a_fresh_accepted_position():
    r = Rig()
    r.heartbeat()
    r.position(IMAGE.uc[K0], times=2)
    r.wait(r.sup.pos_max_age_us + 1)
    r.heartbeat()
    r.operator(CMD_ARM)
    assert r.sup.state == INIT                      # stale
    r.position(IMAGE.uc[K0])                        # confirmed by the previous one (the servo stood still)
    r.operator(CMD_ARM)
    assert r.sup.state == ARMED
    r.sensor()
    r.sensor(offset=500)
    assert r.sup.state == FAULT
    r.wait(r.sup.pos_max_age_us + 1)
    r.heartbeat()
    r.operator(CMD_RESET)
    assert r.sup.state == INIT and r.isr.faults.flags == 0           # no fresh position: no re-arm
    assert r.node.summary().arm_refused["servo_position"] == 2       # the stale Arm and the re-arm
    assert r.sensor()[ENABLE] == 0


def test_one_position_cannot_arm_a_disabled_servo_must_stand_still():
    """A single E2E-valid ServoPosition inside the soft limits but wrong (a
    corruption the CRC missed, a spoofed frame) cannot arm the controller:
    while disabled, a position is confirmed only by a next one within
    servo_pos_still_cu, and an unconfirmed one withdraws a confirmation."""
    r = Rig()
    r.heartbeat()
    r.sensor()
    plan = IMAGE.uc[K0]
    r.position(plan - 150_000)                      # in range, CRC valid, wrong
    r.operator(CMD_ARM)
    assert r.sup.state == INIT and r.node.summary().arm_blocker == "servo_position"
    r.position(plan)                                # the honest one: 150,000 cu from the last, unconfirmed too
    r.operator(CMD_ARM)
    assert r.sup.state == INIT and r.node.servo_position_unconfirmed == 2
    r.position(plan + r.isr.pos_still)              # within still_cu of the previous: confirmed
    r.operator(CMD_ARM)
    assert r.sup.state == ARMED
    first = r.sensor()
    assert first[ENABLE] == 1 and abs(first[TARGET] - (plan + r.isr.pos_still)) <= r.isr.rate
    # a confirmation is withdrawn by a wrong one before the Arm
    r2 = Rig()
    r2.heartbeat()
    r2.sensor()
    r2.position(plan, times=2)
    r2.position(plan - 150_000)
    r2.operator(CMD_ARM)
    assert r2.sup.state == INIT and r2.node.summary().arm_refused["servo_position"] == 1
    assert r2.isr.servo_actual == plan                  # the unconfirmed one is not used
    # armed on a confirmed one, a wrong one before the first enabled tick: not where it starts
    r3 = Rig()
    r3.heartbeat()
    r3.sensor()
    r3.position(plan, times=2)
    r3.operator(CMD_ARM)
    assert r3.sup.state == ARMED
    r3.position(plan - 150_000)
    first = r3.sensor()
    assert first[ENABLE] == 1 and abs(first[TARGET] - plan) <= r3.isr.rate
    assert r2.enabled_outside() == [] and r.enabled_outside() == [] and r3.enabled_outside() == []


def test_repeated_and_out_of_sequence_positions_fail_e2e():
    r = Rig()
    raw = POSITION.pack(0, 0, IMAGE.uc[K0], 0)
    a = r.prot[POSITION.frame_id].seal(raw)
    r.frame(POSITION.frame_id, a)
    r.frame(POSITION.frame_id, a)                   # the same counter again: REPEATED
    assert r.node.servo_position_rejected["e2e"] == 1
    bad = bytearray(r.prot[POSITION.frame_id].seal(raw))
    bad[3] ^= 0x10                                  # one bit of ActualPosition
    r.frame(POSITION.frame_id, bytes(bad))
    assert r.node.servo_position_rejected["e2e"] == 2


# -- the property ----------------------------------------------------------------------------------------------------

_i32 = st.integers(-(1 << 31), (1 << 31) - 1)
_raw = st.tuples(st.just("raw"), st.sampled_from(IDS + [0x7FF, 0x283]), st.integers(0, 8), st.binary(min_size=8,
                 max_size=8), st.booleans())
_sensor = st.tuples(st.just("sensor"), st.sampled_from([1] * 12 + [0, 2, 3, 7, 20]),
                    st.one_of(st.integers(-8, 8), st.integers(-8, 8), st.integers(-60, 60),
                              st.sampled_from([-5000, 400, 100_000])),
                    st.sampled_from([0] * 30 + [1]))
_operator = st.tuples(st.just("op"), st.sampled_from([CMD_ARM] * 3 + [CMD_START] * 3 + [CMD_STOP, CMD_RESET,
                                                                                       CMD_SETMODE, CMD_NONE, 9]),
                      st.integers(0, 5))
_outside = st.one_of(st.integers(-(1 << 31), SMIN - 1), st.integers(SMAX + 1, (1 << 31) - 1))
_near = st.tuples(st.just("pos"), st.sampled_from(["follow", "follow", "plan", "inside", "edge"]),
                  st.integers(-3000, 3000))
_garbage = st.tuples(st.just("pos"), st.just("garbage"), st.one_of(_outside, _i32))
_position = st.one_of(_near, _near, _garbage)
_heartbeat = st.tuples(st.just("hb"), st.sampled_from([5] * 6 + [0, 4, 127]))
_wait = st.tuples(st.just("wait"), st.integers(0, 60_000))
EVENT = st.one_of(_sensor, _sensor, _sensor, _sensor, _raw, _raw, _operator, _position, _heartbeat, _wait)
BRING_UP = [("hb", 5), ("pos", "plan", 0), ("pos", "plan", 0), ("sensor", 1, 0, 0), ("op", CMD_ARM, 0), ("sensor", 1, 0, 0),
            ("op", CMD_START, 0)] + [("sensor", 1, 0, 0)] * 200     # ends RUNNING (after the catch-up)
#: BRING_UP with its servo position and sensor frames drawn: mostly RUNNING
#: at the end, sometimes armed on a bad position or faulted right after Arm
#: (the defect's own sequence)
_bring_up = st.tuples(
    st.just(("hb", 5)),
    st.one_of(st.tuples(st.just("pos"), st.just("plan"), st.integers(-3000, 3000)), _near, _garbage),
    _sensor, st.just(("op", CMD_ARM, 0)), _sensor, st.just(("op", CMD_START, 0)), _sensor, _sensor,
).map(lambda t: [t[0], t[1], t[1], *t[2:]])     # the position twice: a disabled servo's is confirmed by the next


def run_events(events, r: Rig | None = None) -> Rig:
    r = r or Rig()
    for ev in events:
        kind = ev[0]
        if kind == "raw":
            _, fid, dlc, payload, reseal = ev
            data = payload[:dlc]
            if reseal and fid in PROTECTED and dlc == LENGTH[fid]:
                r.sealed(fid, data)
            else:
                r.frame(fid, data)
        elif kind == "sensor":
            _, dk, offset, enc_fault = ev
            r.sensor(offset=offset, dk=dk, enc_fault=enc_fault)
        elif kind == "op":
            r.operator(ev[1], ev[2])
        elif kind == "pos":
            _, how, v = ev
            small = max(-3000, min(3000, v))
            actual = {"follow": r.isr.up_prev + small, "plan": IMAGE.uc[r.k] + small,
                      "inside": SMIN + v % (SMAX - SMIN + 1), "garbage": v,
                      "edge": (SMAX + v % 2) if v >= 0 else (SMIN - v % 2)}[how]
            r.position(max(-(1 << 31), min((1 << 31) - 1, actual)))
        elif kind == "hb":
            r.heartbeat(ev[1])
        else:
            r.wait(ev[1])
    return r


@settings(max_examples=120, deadline=None, suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])
@given(bring_up=st.one_of(_bring_up, _bring_up, _bring_up, st.just([])), events=st.lists(EVENT, max_size=300),
       tail=st.lists(_sensor, max_size=200))
def test_every_enabled_command_is_inside_the_soft_limits(bring_up, events, tail):
    r = run_events(bring_up + events + tail)
    for s in sorted(r.states):
        event(f"reached {STATE_NAMES[s]}")
    assert r.enabled_outside() == []


def test_the_frame_mix_reaches_armed_running_and_fault():
    """The property's events do drive the controller through its states
    (a fixed sequence of them, so this cannot depend on the draw)."""
    r = run_events(BRING_UP)
    assert r.sup.state == RUNNING
    run_events([("sensor", 1, 2, 0)] * 60, r)
    assert r.sup.state == RUNNING
    run_events([("pos", "garbage", GARBAGE_CU), ("raw", POSITION.frame_id, 8, bytes(8), True),
                ("sensor", 1, 100_000, 0)] + [("sensor", 1, 0, 0)] * 30 + [("wait", 5000)], r)
    assert {INIT, ARMED, RUNNING, FAULT} <= r.states and r.sup.state == FAULT
    assert r.enabled_outside() == [] and r.node.safe_commands > 0


@pytest.fixture(scope="module")
def c_library():
    """The C port built once (before the fast tier's no-child-process guard)."""
    from firmware import c_isr
    c_isr.lib("host")


@pytest.mark.parametrize("impl", ["python", "c"])
def test_a_reset_under_the_amplifier_alarm_goes_to_init_and_clears_it(impl, c_library):
    """The amplifier in its quick stop with a fault (its command watchdog):
    it leaves it only on a command with Enable = 0 and QuickStop = 0.  A
    FaultReset must not re-arm under the alarm (ARMED sends Enable = 1, the
    alarm would stand for ever and latch ServoFault at every re-arm): it goes
    to INIT, whose disabled commands clear the alarm; a healthy status then
    lets Arm through."""
    r = Rig(impl)
    r.heartbeat()
    r.status()
    r.position(IMAGE.uc[K0], times=2)
    r.sensor()
    r.operator(CMD_ARM)
    assert r.sup.state == ARMED
    r.sensor()
    r.status(enabled=1)
    r.status(fault=1, code=1, enabled=0, quick_stop=1)      # CommandTimeout: the amplifier's quick stop
    assert r.sup.state == FAULT
    r.position(IMAGE.uc[K0], times=2)
    r.operator(CMD_RESET)
    assert r.sup.state == INIT                               # not re-armed under the alarm
    summ = r.node.summary()
    assert summ.arm_refused["servo_alarm"] == 1 and summ.arm_blocker == "servo_alarm"
    cmd = r.sensor()
    assert cmd[ENABLE] == 0 and cmd[QUICK_STOP_BIT] == 0       # what clears the amplifier's quick stop
    r.operator(CMD_ARM)
    assert r.sup.state == INIT                               # the alarm still reported
    r.status(enabled=0)                                      # cleared: disabled, no fault
    r.position(IMAGE.uc[K0], times=2)
    r.operator(CMD_ARM)
    assert r.sup.state == ARMED and r.node.summary().arm_blocker == "ok"
    # a quick stop without a fault code blocks arming the same way
    r.status(enabled=0, quick_stop=1)
    assert r.node.summary().arm_blocker == "servo_alarm"
