"""firmware/supervisor.py: transitions, operator commands, timeouts, the
fault registry."""

import dataclasses

from firmware import faults as F
from firmware.config import load_params
from firmware.supervisor import (ARMED, CMD_ARM, CMD_NONE, CMD_RESET, CMD_SETMODE, CMD_START, CMD_STOP, FAULT,
                                 INIT, RUNNING, Supervisor)

P = load_params()


def sup(image_ok=True, **kw):
    return Supervisor(dataclasses.replace(P, **kw), F.FaultRegistry(), image_ok)


def alive(s, t):
    """An amplifier heartbeat and an accepted ServoPosition at t."""
    s.on_servo_heartbeat(5, t)
    s.on_servo_position(t)


def test_arming_needs_image_heartbeat_and_no_flags():
    s = sup()
    assert not s.on_operator(CMD_ARM, 0, 0) and s.state == INIT
    alive(s, 0)
    assert s.on_operator(CMD_ARM, 0, 1000) and s.state == ARMED
    s2 = sup(image_ok=False)
    alive(s2, 0)
    assert not s2.on_operator(CMD_ARM, 0, 0) and s2.faults.active(F.BAD_IMAGE)
    s3 = sup()
    alive(s3, 0)
    assert not s3.on_operator(CMD_ARM, 0, P.servo_hb_timeout_us + 1)     # heartbeat too old


def test_arming_needs_a_fresh_accepted_servo_position():
    s = sup()
    s.on_servo_heartbeat(5, 0)
    assert not s.on_operator(CMD_ARM, 0, 0) and s.state == INIT          # never seen one
    s.on_servo_position(0)
    assert not s.on_operator(CMD_ARM, 0, P.servo_pos_max_age_us + 1)      # too old
    s.on_servo_heartbeat(5, 10)
    s.on_servo_position(10)
    assert s.on_operator(CMD_ARM, 0, 10 + P.servo_pos_max_age_us) and s.state == ARMED
    s.latch(F.ENCODER_JUMP, 1, 20)
    s.on_servo_heartbeat(5, 2 * P.servo_pos_max_age_us)
    assert s.on_operator(CMD_RESET, 0, 2 * P.servo_pos_max_age_us) and s.state == INIT   # reset, no re-arm


def test_start_stop_reset_and_rejections():
    s = sup()
    alive(s, 0)
    assert not s.on_operator(CMD_START, 0, 0) and s.rejected == 1        # not armed
    s.on_operator(CMD_ARM, 0, 0)
    assert s.on_operator(CMD_START, 0, 0) and s.state == ARMED and s.start_pending
    s.go_running()                        # the ISR's interlock met
    assert s.state == RUNNING and not s.start_pending
    assert s.on_operator(CMD_STOP, 0, 0) and s.state == ARMED
    assert s.on_operator(CMD_STOP, 0, 5) and s.state == FAULT and s.faults.active(F.OPERATOR_STOP)
    assert s.faults.first_us[F.OPERATOR_STOP] == 5
    assert not s.on_operator(CMD_START, 0, 0)                             # FAULT: only reset leaves
    assert s.on_operator(CMD_RESET, 0, 10) and s.state == ARMED and s.faults.flags == 0
    assert s.on_operator(CMD_SETMODE, 2, 0) and s.mode_request == 2
    assert not s.on_operator(CMD_SETMODE, 9, 0)
    assert s.on_operator(CMD_NONE, 0, 0)


def test_reset_without_heartbeat_goes_to_init():
    s = sup()
    alive(s, 0)
    s.on_operator(CMD_ARM, 0, 0)
    s.latch(F.SERVO_FAULT, 1, 0)
    assert s.state == FAULT
    s.on_operator(CMD_RESET, 0, 10 ** 7)
    assert s.state == INIT and s.faults.flags == 0


def test_sensor_timeout_follows_the_measured_speed_with_a_ms_cap():
    s = sup()
    alive(s, 0)
    s.on_operator(CMD_ARM, 0, 0)
    s.sensor_last_us = 0
    s.period_us = 300                    # 20 r/min: 30 pulses = 9 ms < 50 ms
    assert s.sensor_timeout_us() == 9000
    s.on_servo_heartbeat(5, 9000)
    s.poll(9000)
    assert s.state == ARMED
    s.poll(9001)
    assert s.state == FAULT and s.faults.active(F.SENSOR_TIMEOUT)
    slow = sup()
    slow.period_us = 3000                # 2 r/min: 30 pulses = 90 ms, capped at 50 ms
    assert slow.sensor_timeout_us() == 50_000


def test_timeout_armed_without_any_sensor_frame():
    s = sup()
    alive(s, 1000)
    s.on_operator(CMD_ARM, 0, 1000)
    s.on_servo_heartbeat(5, 40_000)
    s.poll(40_000)
    assert s.state == ARMED
    s.poll(51_001)
    assert s.faults.active(F.SENSOR_TIMEOUT)


def test_servo_heartbeat_loss_reboot_and_fault():
    s = sup()
    alive(s, 0)
    s.on_operator(CMD_ARM, 0, 0)
    s.sensor_seen = False
    s.poll(P.servo_hb_timeout_us + 1)
    assert s.faults.active(F.SERVO_HEARTBEAT)
    s2 = sup()
    alive(s2, 0)
    s2.on_operator(CMD_ARM, 0, 0)
    s2.on_servo_heartbeat(0, 10)         # BootUp: the amplifier rebooted
    assert s2.state == FAULT and s2.faults.active(F.SERVO_HEARTBEAT)
    s3 = sup()
    s3.on_servo_status(1, 1, 5, 0)       # a fault in INIT latches, state stays
    assert s3.state == INIT and s3.faults.active(F.SERVO_FAULT) and s3.servo_fault_code == 5


def test_amplifier_leaving_enabled_under_the_controller_is_a_servo_fault():
    """No fault code, but the amplifier stopped (STO, another node): once it
    reported Enabled since arming, Enabled = 0 or QuickStopActive latches
    ServoFault; before it reported Enabled (the first status after arming
    may still say disabled) it does not."""
    for bad in ({"enabled": 0}, {"quick_stop": 1}):
        s = sup()
        alive(s, 0)
        s.on_operator(CMD_ARM, 0, 0)
        s.on_servo_status(1, 0, 0, 10, enabled=0)        # not yet enabled: no fault
        assert s.state == ARMED and not s.faults.flags
        s.on_servo_status(1, 0, 0, 20, enabled=1)
        s.on_servo_status(1, 0, 0, 30, **{"enabled": 1, **bad})
        assert s.state == FAULT and s.faults.active(F.SERVO_FAULT), bad
    s = sup()
    alive(s, 0)
    s.on_servo_status(1, 0, 0, 10, enabled=1)
    s.on_servo_status(1, 0, 0, 20, enabled=0)            # INIT: disabled is what it is told
    assert s.state == INIT and not s.faults.flags


def test_auto_start_once():
    s = sup(auto_start=True)
    s.poll(0)
    assert s.state == INIT               # no heartbeat yet
    alive(s, 100)
    s.poll(200)
    assert s.state == ARMED and s.start_pending
    s.go_running()
    assert s.state == RUNNING
    s.on_operator(CMD_STOP, 0, 300)
    s.poll(400)
    assert s.state == ARMED              # not restarted


def test_registry_is_the_dbc_and_documents_every_fault():
    from bus.dbc import load_database
    msg = load_database().get_message_by_name("ControllerStatus")
    for f in F.FAULTS:
        sig = msg.get_signal_by_name(f.signal)
        assert sig.start == 16 + f.bit and sig.length == 1
        assert f.detects and f.config
    assert "| 4 | soft_limit | FaultSoftLimit |" in F.table()
    r = F.FaultRegistry()
    r.latch(F.E2E, 7, 70)
    r.latch(F.E2E, 8, 80)
    assert r.first_k[F.E2E] == 7 and r.count[F.E2E] == 1 and F.decode(r.flags) == ["e2e"]
