"""The ISR (firmware/isr.py) per state, through its injected bus port.

The port here uses bus.codec's packers for the layout and a scripted E2E
status instead of the CRC (tests/firmware/test_firmware_golden.py runs the real
bus.e2e); this isolates the ISR's own decisions."""

import dataclasses

import pytest

from bus.codec import Codec
from bus.dbc import load_database
from firmware import faults as F
from firmware import telemetry as T
from firmware.config import load_params
from firmware.isr import Ports, make_controller
from firmware.supervisor import ARMED, CMD_ARM, CMD_RESET, CMD_SETMODE, CMD_START, CMD_STOP, FAULT, INIT, RUNNING
from firmware.synthetic import synthetic_image

from bus.e2e import CRC_ERROR, OK, OK_SOME_LOST as SOME_LOST

CODEC = Codec(load_database())
SENSOR = CODEC.packer("SensorFrame")
COMMAND = CODEC.packer("ServoCommand")
IMAGE = synthetic_image()
WIN_START = IMAGE.window_start_k


class ScriptedCheck:
    def __init__(self):
        self.next = OK

    def __call__(self, data):
        s, self.next = self.next, OK
        return s


# The base ISR (the paper's loop): the smoothing, the lead and the catch-up are tested
# on their own (test_firmware_smoothing.py, test_firmware_catch_up.py); the
# mechanisms here are shown at the paper's slider rate (1600 cu/tick; the
# shipped one is lower, config/controller.yaml), without the smoothing and
# without the approach limit to the soft limits (tests/firmware/test_approach.py)
BASE = dict(engage_bleed=0, fade_limit=0, corr_filter=0, ff_lead=0, slider_rate_cu=1600, stop_decel=0, catch_accel=0)


def controller(**overrides):
    params = dataclasses.replace(load_params(), **{**BASE, **overrides})
    check = ScriptedCheck()
    ports = Ports(check, SENSOR.unpack, COMMAND.pack, lambda d: None, int(OK), int(SOME_LOST))
    isr = make_controller(IMAGE, params, ports, ring_records=4096)
    return isr, check


def frame(k, y, enc_fault=0):
    return SENSOR.pack(0, 0, 0, enc_fault, k, 0, y)


def cmd(payload):
    return dict(zip(COMMAND.signals, COMMAND.unpack(payload)))


class Driver:
    """Feeds consecutive crank counts with y = r(k) + offset."""

    def __init__(self, isr, check, k0, period=300):
        self.isr, self.check, self.k, self.t, self.period = isr, check, k0, 0, period

    def tick(self, offset=0, status=OK, y=None, enc_fault=0, skip=0):
        self.k = (self.k + skip) % IMAGE.n
        self.t += self.period * (1 + skip)
        self.check.next = status
        yy = IMAGE.ref[self.k] + offset if y is None else y
        out = cmd(self.isr.on_sensor_frame(frame(self.k, yy, enc_fault), self.t))
        self.k = (self.k + 1) % IMAGE.n
        return out

    def heartbeat(self):
        """AmplifierHeartbeat and ServoPositions of a servo standing where
        it was last commanded (or reported, or on the plan): both fresh."""
        isr = self.isr
        isr.sup.on_servo_heartbeat(5, self.t)
        pos = isr.up_prev if isr.up_valid else (isr.servo_actual if isr.servo_actual_valid else IMAGE.uc[self.k])
        for _ in range(2):      # reported twice: a disabled servo's position is confirmed by the next
            isr.on_servo_position(pos, self.t)

    def run_state(self, state):
        sup = self.isr.sup
        self.heartbeat()
        if state >= ARMED:
            assert sup.on_operator(CMD_ARM, 0, self.t)
        if state >= RUNNING:
            assert sup.on_operator(CMD_START, 0, self.t)
            sup.go_running()        # the interlock itself: test_start_waits_for_the_slider_on_plan


def last_record(isr):
    return T.to_array(bytes(isr.ring.buf[isr.ring.last_offset():isr.ring.last_offset() + T.SIZE]))[0]


def test_init_answers_disabled_and_echoes():
    isr, check = controller()
    d = Driver(isr, check, 100)
    for _ in range(2):      # a disabled servo's position is confirmed by the next
        isr.on_servo_position(400000, d.t)
    c = d.tick()
    assert c["Enable"] == 0 and c["CrankCountEcho"] == 100 and c["TargetPosition"] == 400000
    assert isr.sup.state == INIT
    # Arm refused without an amplifier heartbeat
    assert not isr.sup.on_operator(CMD_ARM, 0, d.t) and isr.sup.rejected == 1


def test_armed_feedforward_ramps_from_servo_position_then_follows_uc():
    isr, check = controller()
    d = Driver(isr, check, 100)
    for _ in range(2):      # a disabled servo's position is confirmed by the next
        isr.on_servo_position(IMAGE.uc[100] - 5000, d.t)
    d.tick()
    d.run_state(ARMED)
    c = d.tick()
    assert c["Enable"] == 1
    assert c["TargetPosition"] == IMAGE.uc[100] - 5000 + 1600      # slider rate limit from the servo
    assert last_record(isr)["flags"] & T.F_SLIDER_RATE
    for _ in range(5):
        d.heartbeat()
        c = d.tick(offset=7)
    assert c["TargetPosition"] == IMAGE.uc[d.k - 1]                 # feed-forward, no correction


def test_running_closes_the_loop_only_in_the_window():
    isr, check = controller()
    d = Driver(isr, check, WIN_START - 20)
    d.tick()
    d.run_state(RUNNING)
    for _ in range(19):
        c = d.tick(offset=-5)
        assert c["TargetPosition"] == IMAGE.uc[d.k - 1]             # loop open before the window
    ups = []
    for _ in range(200):
        d.heartbeat()
        c = d.tick(offset=-5)        # punch 5 counts below r: e = +5 -> move the punch up
        ups.append(c["TargetPosition"] - IMAGE.uc[d.k - 1])
    rec = last_record(isr)
    assert rec["flags"] & T.F_LOOP and rec["e"] == 5
    # u > 0 (punch up) and g < 0: the slider correction is negative and grows
    assert ups[0] <= 0 and ups[-1] < ups[50] < 0
    assert rec["u"] > 0 and rec["corr"] == ups[-1]
    assert isr.sup.state == RUNNING


def test_e2e_failures_hold_then_fault_beyond_the_window():
    isr, check = controller()
    d = Driver(isr, check, 10)
    d.tick()
    d.run_state(RUNNING)
    c0 = d.tick()
    c = d.tick(status=CRC_ERROR)
    assert c["TargetPosition"] == c0["TargetPosition"] and c["CrankCountEcho"] == d.k - 1
    assert not last_record(isr)["flags"] & T.F_USED
    d.tick(status=CRC_ERROR)
    d.tick(status=CRC_ERROR)
    assert isr.sup.state == RUNNING                                  # 3 of 31: within max_errors 3
    d.tick(status=CRC_ERROR)
    assert isr.sup.state == FAULT and isr.faults.active(F.E2E)


def test_encoder_jump_goes_to_safe_state_holding_last_target():
    isr, check = controller(safe_retract=False)      # safe_state: hold (retract: tests/rig/test_faults_safe_state.py)
    d = Driver(isr, check, 10)
    d.tick()
    d.run_state(RUNNING)
    good = d.tick()
    c = d.tick(offset=100)
    assert isr.sup.state == FAULT and isr.faults.active(F.ENCODER_JUMP)
    assert c["TargetPosition"] == good["TargetPosition"] and c["Enable"] == 1 and c["QuickStop"] == 0
    for _ in range(10):
        c = d.tick()
        assert c["TargetPosition"] == good["TargetPosition"]


def test_quick_stop_safe_state():
    isr, check = controller(safe_quick_stop=True)
    d = Driver(isr, check, 10)
    d.tick()
    d.run_state(ARMED)
    d.tick()
    c = d.tick(enc_fault=1)
    assert c["QuickStop"] == 1 and isr.faults.active(F.SENSOR_PLAUSIBILITY)


def test_crank_count_skip_without_loss_is_implausible_but_lost_frames_are_not():
    isr, check = controller()
    d = Driver(isr, check, 10)
    d.tick()
    d.run_state(RUNNING)
    d.tick()
    d.tick(skip=2, status=SOME_LOST)       # two frames lost, E2E says so
    assert isr.sup.state == RUNNING
    d.tick(skip=3)                          # count jumped although nothing was lost
    assert isr.faults.active(F.SENSOR_PLAUSIBILITY) and isr.sup.state == FAULT


def test_soft_limit_clamps_and_faults():
    k0 = 3000                  # u_c rises here
    assert IMAGE.uc[k0 + 50] > IMAGE.uc[k0] + 200
    img = dataclasses.replace(IMAGE, slider_max_cu=IMAGE.uc[k0] + 100)
    params = dataclasses.replace(load_params(), safe_retract=False, **BASE)     # safe_state: hold
    ports = Ports(ScriptedCheck(), SENSOR.unpack, COMMAND.pack, lambda d: None, int(OK), int(SOME_LOST))
    isr = make_controller(img, params, ports, ring_records=64)
    d = Driver(isr, ports.check, k0)
    for _ in range(2):      # a disabled servo's position is confirmed by the next
        isr.on_servo_position(img.uc[k0], d.t)
    d.tick()
    d.run_state(ARMED)
    for _ in range(400):
        c = d.tick()
        if isr.sup.state == FAULT:
            break
    assert isr.faults.active(F.SOFT_LIMIT)
    assert c["TargetPosition"] == img.slider_max_cu and last_record(isr)["flags"] & T.F_SOFT_MAX
    assert d.tick()["TargetPosition"] == img.slider_max_cu          # safe state holds it


def test_following_error_needs_time_above_the_limit():
    isr, check = controller()
    d = Driver(isr, check, 10)
    d.tick()
    d.run_state(RUNNING)
    for off in (15, 30, 45):              # ramp (no encoder jump)
        d.tick(offset=-off)
    for _ in range(60):                    # 60 ticks x 300 us = 18 ms < 20 ms
        d.heartbeat()
        d.tick(offset=-60)
    assert isr.sup.state == RUNNING
    d.tick(offset=-45)                     # back under the limit: timer restarts
    for _ in range(68):
        d.heartbeat()
        d.tick(offset=-60)
    assert isr.faults.active(F.FOLLOWING_ERROR) and isr.sup.state == FAULT


def test_mode_request_applies_while_the_loop_is_open_and_open_loop_has_no_correction():
    isr, check = controller()
    d = Driver(isr, check, WIN_START - 5)
    d.tick()
    d.run_state(RUNNING)
    assert isr.sup.on_operator(CMD_SETMODE, 0, d.t)
    for _ in range(100):
        d.heartbeat()
        c = d.tick(offset=-5)
        assert c["TargetPosition"] == IMAGE.uc[d.k - 1]
    assert isr.mode == 0 and (last_record(isr)["state"] >> 4) & 0xF == 0


def test_piecewise_segment_switches_at_6300_without_a_bump():
    isr, check = controller()
    d = Driver(isr, check, 6300 - 100)
    d.tick()
    d.run_state(RUNNING)
    segs, us = [], []
    for _ in range(200):
        d.heartbeat()
        d.tick(offset=-3)
        rec = last_record(isr)
        segs.append(rec["state"] >> 8)
        us.append(int(rec["u"]))
    i = segs.index(1)
    assert set(segs[:i]) == {0} and set(segs[i:]) == {1} and d.k - 200 + i == 6300
    # constant error: the step at the switch is only the new Ki e
    assert us[i] - us[i - 1] == 3 * (1 << 15)


def test_fault_reset_rearms_and_ramps_back():
    isr, check = controller()
    d = Driver(isr, check, 10)
    d.tick()
    d.run_state(RUNNING)
    d.tick()
    held = d.tick(offset=300)["TargetPosition"]
    assert isr.sup.state == FAULT
    d.heartbeat()
    assert isr.sup.on_operator(CMD_RESET, 0, d.t) and isr.sup.state == ARMED
    assert isr.faults.flags == 0
    c = d.tick()                            # y back on the track before the jump (a spike): no new jump
    assert abs(c["TargetPosition"] - held) <= 1600 and isr.sup.state == ARMED
    assert isr.sup.on_operator(CMD_STOP, 0, d.t) and isr.faults.active(F.OPERATOR_STOP)


def test_start_waits_for_the_slider_on_plan_and_the_error_in_limit():
    isr, check = controller()
    d = Driver(isr, check, 100)
    for _ in range(2):      # a disabled servo's position is confirmed by the next
        isr.on_servo_position(IMAGE.uc[100] - 8000, d.t)          # slider 8000 cu off the cam
    d.tick()
    d.run_state(ARMED)
    assert isr.sup.on_operator(CMD_START, 0, d.t) and isr.sup.state == ARMED
    states = []
    for _ in range(10):
        d.heartbeat()
        d.tick()
        states.append(isr.sup.state)
    # 8000 cu at 1600 cu/tick, the cam falling ~28 cu/tick: four clamped ticks,
    # the fifth is on the plan and closes the loop at its end
    assert states[:4] == [ARMED] * 4 and states[4:] == [RUNNING] * 6
    # out of position (|e| > 50 counts): the start waits; Stop cancels it
    isr2, check2 = controller()
    d2 = Driver(isr2, check2, 100)
    d2.tick(offset=80)
    d2.run_state(ARMED)
    isr2.sup.on_operator(CMD_START, 0, d2.t)
    for _ in range(5):
        d2.tick(offset=80)
    assert isr2.sup.state == ARMED and isr2.sup.start_pending
    assert isr2.sup.on_operator(CMD_STOP, 0, d2.t) and not isr2.sup.start_pending and isr2.sup.state == ARMED


def test_armed_hold_holds_until_start_then_ramps_to_the_cam():
    isr, check = controller(armed_hold=True)
    d = Driver(isr, check, 100)
    for _ in range(2):      # a disabled servo's position is confirmed by the next
        isr.on_servo_position(IMAGE.uc[100] - 3000, d.t)
    d.tick()
    d.run_state(ARMED)
    held = [d.tick()["TargetPosition"] for _ in range(3)]
    assert held == [IMAGE.uc[100] - 3000] * 3
    isr.sup.on_operator(CMD_START, 0, d.t)
    c = d.tick()
    assert c["TargetPosition"] == IMAGE.uc[100] - 3000 + 1600


def test_bad_image_stays_in_init():
    params = dataclasses.replace(load_params(), **BASE)
    ports = Ports(ScriptedCheck(), SENSOR.unpack, COMMAND.pack, lambda d: None, int(OK), int(SOME_LOST))
    isr = make_controller(None, params, ports, ring_records=16)
    isr.sup.on_servo_heartbeat(5, 0)
    c = cmd(isr.on_sensor_frame(frame(5, 0), 300))
    assert c["Enable"] == 0 and c["CrankCountEcho"] == 5
    assert isr.faults.active(F.BAD_IMAGE)
    assert not isr.sup.on_operator(CMD_ARM, 0, 300)
    isr.sup.on_operator(CMD_RESET, 0, 300)
    assert isr.faults.active(F.BAD_IMAGE) and isr.sup.state == INIT


def test_sensor_path_recovers_after_the_sensor_node_flags_a_loss():
    """A linear-encoder loss the sensor node reports (EncoderFault for 50
    frames, the crank still turning): FAULT at once; when the frames are good
    again the next one is the new reference, so after FaultReset the frames
    are used and the controller arms -- not a stale reference that rejects
    every later frame (found by config/scenarios/encoder_loss_drill.yaml)."""
    isr, check = controller()
    d = Driver(isr, check, 5000)
    d.run_state(RUNNING)
    for _ in range(20):
        d.tick()
    for _ in range(50):
        d.tick(enc_fault=1, offset=7)
    assert isr.sup.state == FAULT and isr.faults.active(F.SENSOR_PLAUSIBILITY)
    for _ in range(400):                    # encoder back; the punch has moved meanwhile
        d.heartbeat()
        d.tick(offset=5)
    assert last_record(isr)["flags"] & T.F_USED
    assert isr.faults.names() == ["sensor_plausibility"]     # nothing latched after the loss
    d.heartbeat()
    assert isr.sup.on_operator(CMD_RESET, 0, d.t)
    for _ in range(5):
        d.tick(offset=5)
    assert isr.sup.state == ARMED and isr.faults.flags == 0
