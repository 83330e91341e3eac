"""The firmware's deadline monitor and the plant's miss counter agree on an induced stall.

Real-time mode, both nodes in one process on a python-can ``virtual`` bus
(its receive stamp is the send time): the controller is not polled for
``STALL_S`` while the press keeps its wall-clock pace.  Every pulse of the
stall goes unanswered (the plant counts it missed); afterwards the
controller answers the backlog, and every frame that waited longer than its
deadline is a late tick (its latency runs from the frame's receive stamp).
The two counts may differ at the edges of the stall by a few pulses, and by
the pulses the press missed while it was itself behind (preempted, or busy
with the controller in this one thread, it then sends the pulses it owes
back to back: ``missed_while_catching_up``), which the controller may see
fresh.  No timing figure is asserted: the counts are compared with each
other.  The stall trips the amplifier's command watchdog; the clutch-brake
would then stop the crank (plant/clutch_brake.py), so both crank-stop
channels are off here: the press is to keep pacing through the stall.
"""

from __future__ import annotations

import dataclasses
import time
import uuid

import can

from bus.dbc import load_database
from firmware.config import DEFAULT_CONTROLLER, build_params, load_controller
from firmware.node import FirmwareNode
from plant.node import PlantNode
from plant.press import PressPlant
from core.config import DEFAULT_MACHINE, DEFAULT_PROFILE, load_machine, load_profile

RPM = 5.0                       # 1.2 ms crank pulses: the loop keeps up easily outside the stall
STALL_S = 0.3                   # 250 pulses without an answer


def test_firmware_late_ticks_equal_plant_missed_pulses_on_a_stall():
    from planner.plan import plan

    machine = load_machine()
    p = plan(machine, load_profile())
    img = p.image(DEFAULT_PROFILE, DEFAULT_MACHINE)
    params = dataclasses.replace(build_params(load_controller(DEFAULT_CONTROLLER), source=str(DEFAULT_CONTROLLER)),
                                 auto_start=True, crank_stop_mask=0)
    db = load_database()
    ch = f"stall-{uuid.uuid4().hex}"
    b1, b2 = can.Bus(interface="virtual", channel=ch), can.Bus(interface="virtual", channel=ch)
    k0 = (machine.simulation.start_crank_pulse - machine.crank_encoder.index_offset_pulses) % 10000
    plant = PressPlant.from_machine(machine, rpm=RPM, slider_mm=img.uc[k0] * 10 / 131072)
    plant.clutch.p = dataclasses.replace(plant.clutch.p, stop_on_amplifier_alarm=False)
    try:
        pn = PlantNode(b1, plant, db, mode="realtime", cycles=0.08)      # 800 pulses, ~1 s
        fw = FirmwareNode(b2, img, params, db, lockstep=False)
        fw.timers(fw.now_us())
        pn.start()
        t_stall = time.monotonic() + 0.2
        stalled = False
        while not pn.done:
            pn.poll()
            now = time.monotonic()
            if t_stall <= now < t_stall + STALL_S:
                stalled = True
                continue                    # the controller is stuck: its frames queue up
            fw.poll()
        for _ in range(50):                 # the last answers
            fw.poll()
            pn.poll()
        s_pl, s_fw = pn.close(), fw.close()
    finally:
        b1.shutdown()
        b2.shutdown()
    assert stalled
    missed, late = s_pl.missed_deadlines, s_fw.deadline_misses
    catch_up = s_pl.missed_while_catching_up
    expected = STALL_S / (60.0 / (RPM * 10000))
    assert missed >= 0.8 * expected, (missed, late, expected)
    # pulses the press missed while catching up may count on one side only
    assert abs(missed - late) <= max(5, 0.05 * missed) + catch_up, (missed, late, catch_up)
    assert s_fw.latency_stamp_fallbacks == 0
