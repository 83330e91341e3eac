"""The true slider stays inside its soft limits, not only every target.

The soak found the true slider at 64.2 mm against 62 although every
ServoCommand and amplifier target was inside: at 1600 cu/tick (98 % of the
servo's top speed) a transfer move (the FAULT retract, the ARMED catch-up
after FaultReset) left the servo running saturated 13 mm behind its
target, and where the target stopped it overshot.  The shipped controller
moves at 1100 cu/tick and limits every step towards a soft limit to one the
amplifier's quick stop can brake inside it (Isr.approach,
docs/command-invariant.md).  The scenario below fails with the former
settings and passes with the shipped ones; config/controller.yaml's values
are checked against the machine's amplifier.
"""

from __future__ import annotations

import math

from core.config import load_machine
from firmware.config import load_params
from rig.fault_scenarios.transfer import rearm_near_top

# the former settings: the full slider rate, no approach, and no catch-up (the
# ARMED move to the plan at the rate limit from rest; slider.catch_up alone
# also keeps this one inside)
FORMER = {"slider_rate_cu": 1600, "stop_decel": 0, "catch_accel": 0}


def test_rearm_catch_up_overshoots_the_upper_limit_with_the_former_settings():
    r = rearm_near_top(FORMER)(1)
    assert r.checks["targets_inside"] and r.checks["rearmed"]
    assert not r.checks["true_slider_inside"], r.notes             # 62.05 mm against 62
    assert r.details["invariant"]["slider_mm"][1] > 62.0


def test_rearm_catch_up_stays_inside_with_the_shipped_settings():
    r = rearm_near_top()(1)
    assert r.passed, (r.checks, r.notes)
    assert r.details["invariant"]["slider_mm"][1] < 60.0            # 54.6 mm


def test_the_controllers_stop_and_speed_fit_the_machines_servo():
    m = load_machine()
    p = load_params()
    cu_per_rad = m.servo_command.units_per_motor_rev / (2 * math.pi)
    t = 60.0 / (p.rpm * m.crank_encoder.pulses_per_rev)
    quick_stop = m.servo.rated_speed_rpm * 2 * math.pi / 60 / (m.amplifier.quick_stop_ms * 1e-3)   # rad/s^2
    assert p.stop_decel / 65536 <= quick_stop * cu_per_rad * t * t          # never more than the amplifier brakes
    top = m.servo.max_speed_rpm * 2 * math.pi / 60 * cu_per_rad * t           # cu/tick at the servo's top speed
    assert p.slider_rate_cu <= 0.75 * top                                     # speed in hand to catch up
    droop = (1 - m.amplifier.feed_forward_gain) * p.slider_rate_cu / t / m.amplifier.position_gain_rad_s / cu_per_rad
    assert p.stop_margin_cu >= droop * cu_per_rad                             # the margin covers the droop


def test_a_fault_reset_during_the_retract_stays_inside_with_the_catch_up():
    """The reversal at full speed (FaultReset at pulse 2100, the retract still
    running): the ARMED move to the plan at the rate limit overshoots the
    upper limit; the slider's catch-up (bounded acceleration from rest,
    slider.catch_up) keeps the true slider inside."""
    r = rearm_near_top(reset_at=2100)(1)
    assert r.passed, (r.checks, r.notes)
    assert r.details["invariant"]["slider_mm"][1] < 60.0            # 44.7 mm
    r0 = rearm_near_top({"catch_accel": 0}, reset_at=2100)(1)
    assert not r0.checks["true_slider_inside"], r0.notes             # 63.2 mm against 62
