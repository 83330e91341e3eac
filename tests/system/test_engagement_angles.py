"""Arming anywhere, drawn: any crank angle, any slider position inside the soft limits, 10-30 r/min.

The in-process bench (rig/bench.py, lockstep) starts the press with the
slider at a drawn position and arms 34 pulses later at a drawn crank count
(a press can stand there: the punch clear of the blank at the start -- a
slider 58 mm down at 187 deg puts the rigid punch 6.8 mm into it, 543 kN,
and the brake slips until the servo catches it on its torque clamp);
the run goes on through the next dwell.  The controller catches the slider
up to the plan and engages with no fault, the servo never on its torque
clamp after the Arm, and every dwell it runs through holds +-1 count.
(tests/rig/test_engagement.py is the fast grid.)
"""

from __future__ import annotations

import numpy as np
from hypothesis import HealthCheck, assume, given, settings
from hypothesis import strategies as st

from plant.press import PressPlant
from rig.bench import BenchSpec, run_bench, setup
from rig.control_figures import CLAMP_FRACTION

PLAN, IMAGE, MACHINE, _ = setup()
N = MACHINE.crank_encoder.pulses_per_rev
SC = MACHINE.servo_command


@settings(max_examples=12, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(k_arm=st.integers(0, N - 1), slider_mm=st.floats(SC.slider_min_mm + 0.5, SC.slider_max_mm - 0.5),
       rpm=st.sampled_from((10.0, 20.0, 30.0)))
def test_arm_anywhere_engages_and_holds_the_next_dwell(k_arm, slider_mm, rpm):
    start_k = (k_arm - 34) % N
    at_start = PressPlant.from_machine(MACHINE, start_pulse=(start_k + MACHINE.crank_encoder.index_offset_pulses) % N,
                                       slider_mm=slider_mm)
    assume(at_start.forming_force_n == 0.0)          # the punch clear of the blank
    o = run_bench(BenchSpec(name="engage", start_k=start_k, slider_mm=slider_mm, pulses=N + 6000,
                            settle_pulses=None, rpm=rpm))
    assert o.state == "RUNNING" and not o.faults, (o.state, o.faults, o.first_fault)
    st_ = o.telemetry["state"] & 0xF
    armed = int(np.flatnonzero(st_ == 1)[0])
    tq = np.abs(o.trace["servo_torque_nm"][armed:])
    assert tq.max() < CLAMP_FRACTION * MACHINE.servo.max_torque_nm, tq.max()
    held = [d["max_abs_error_counts"] for d in o.dwell if d["running"]]
    assert held and max(held) <= 1, o.dwell
