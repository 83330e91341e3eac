"""Arming anywhere: the controller engages at any crank angle, from wherever the slider stands.

The bench (rig/bench.py, the real firmware and plant nodes in lockstep)
starts the press with the slider away from the plan -- where it stands after
a FAULT retract (the re-arm after a FaultReset, a press restarted where it
stood) or where the plan had it half a second earlier (an Arm that came late
while the crank turned with the servo on its brake) -- and arms 34 pulses
later (the second ServoPosition).  The slider's catch-up (firmware/isr.py
step 4) brings it onto the plan at bounded acceleration from the speed it
has, and the start interlock waits for it: no following error, the servo
never on its torque clamp.  Without the catch-up (``catch_accel`` 0: the
slider rate limit alone) the same arm latches following_error.

tests/system/test_engagement_angles.py draws arm angles, slider positions and
crank speeds with hypothesis and follows each run through a dwell.
"""

from __future__ import annotations

import numpy as np
import pytest

from core.units import cu_per_mm
from firmware.isr import retract_target
from firmware.supervisor import CMD_RESET, CMD_START, CMD_STOP, RUNNING
from rig.bench import BenchSpec, run_bench, setup
from rig.control_figures import CLAMP_FRACTION

PLAN, IMAGE, MACHINE, _ = setup()
N = MACHINE.crank_encoder.pulses_per_rev
CU_PER_MM = cu_per_mm(MACHINE.servo_command.units_per_motor_rev, MACHINE.ballscrew.lead_mm)
RETRACT_MM = retract_target(IMAGE) / CU_PER_MM
#: pulses from the bench's start to the Arm (the second ServoPosition, 10 ms apart)
ARM_AFTER = 34
LATE = 1667                 # 0.5 s of crank pulses at 20 r/min


def plan_slider_mm(k: int) -> float:
    """The plan's slider position at crank count k."""
    return float(PLAN.s_pulse[(k + MACHINE.crank_encoder.index_offset_pulses) % N])


def arm_at(k_arm: int, slider_mm: float, pulses: int = 2500, **controller):
    return run_bench(BenchSpec(name="engage", start_k=(k_arm - ARM_AFTER) % N, slider_mm=slider_mm, pulses=pulses,
                               settle_pulses=None, controller=controller))


def assert_engaged(o, where: str) -> None:
    st = o.telemetry["state"] & 0xF
    assert o.state == "RUNNING" and not o.faults, f"{where}: {o.state} {o.faults} first {o.first_fault}"
    armed = int(np.flatnonzero(st == 1)[0])
    tq = np.abs(o.trace["servo_torque_nm"][armed:])
    limit = CLAMP_FRACTION * MACHINE.servo.max_torque_nm
    assert tq.max() < limit, f"{where}: servo torque {tq.max():.1f} N*m on the clamp ({limit:.1f})"


@pytest.mark.parametrize("k_arm", range(0, N, 1250))
def test_arm_with_the_slider_retracted_engages_at_any_angle(k_arm):
    """The re-arm after a FaultReset, or a press restarted where its slider
    stood: the slider at the die-safe retract position, far from the plan."""
    assert_engaged(arm_at(k_arm, RETRACT_MM), f"arm at k={k_arm} from {RETRACT_MM:.2f} mm")


@pytest.mark.parametrize("k_arm", range(625, N, 1250))
def test_a_late_arm_engages_at_any_angle(k_arm):
    """The Arm came 0.5 s after the press started: the slider stands where
    the plan had it then."""
    s0 = plan_slider_mm(k_arm - LATE)
    assert_engaged(arm_at(k_arm, s0), f"arm at k={k_arm} from {s0:.2f} mm")


def test_without_the_catch_up_the_same_arm_latches_following_error():
    """The defect: the slider rate limit alone steps the slider to its full
    speed from rest, the servo saturates and overshoots, and the start
    interlock closes the loop while the slider flies through the plan."""
    o = arm_at(7500, RETRACT_MM, catch_accel=0)
    assert o.state == "FAULT" and "following_error" in o.faults


@pytest.mark.parametrize("k_stop", (1500, 4500, 8000))
def test_fault_reset_after_the_retract_engages_again(k_stop):
    """RUNNING, an operator stop into FAULT (the slider retracts), FaultReset
    and Start once the retract is done: the catch-up from the retract
    position closes the loop again without a following error."""
    plan = {}

    def hook(b):
        sup, now = b.fw.isr.sup, b.fw.now_us()
        k = b.fw.isr.k_prev
        if "stop" not in plan and sup.state == RUNNING and k == k_stop:
            sup.on_operator(CMD_STOP, 0, now)      # RUNNING -> ARMED
            sup.on_operator(CMD_STOP, 0, now)      # ARMED: OperatorStop -> FAULT, retract
            plan["stop"] = b.plant.pulses_stepped
        elif "reset" not in plan and "stop" in plan and b.plant.pulses_stepped >= plan["stop"] + 1500:
            assert b.fw.isr.up_prev == b.fw.isr.retract_cu         # the retract is done
            assert sup.on_operator(CMD_RESET, 0, now) and sup.on_operator(CMD_START, 0, now)
            plan["reset"] = b.plant.pulses_stepped

    start = (k_stop - 400) % N
    o = run_bench(BenchSpec(name="reset", start_k=start, pulses=4500, settle_pulses=None, hook=hook))
    assert "reset" in plan, plan
    st = o.telemetry["state"] & 0xF
    assert o.state == "RUNNING" and o.faults == [], (o.state, o.faults)
    assert (st[plan["reset"]:] == RUNNING).any()
    tq = np.abs(o.trace["servo_torque_nm"][plan["reset"]:])
    assert tq.max() < CLAMP_FRACTION * MACHINE.servo.max_torque_nm
