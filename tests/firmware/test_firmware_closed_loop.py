"""The firmware closing the loop on the real plant (in-process lockstep on a
python-can virtual bus) with the planner's table image: the paper's §4.4
results -- open loop and weak P leave BDC during the dwell, the piecewise
integral-separated PID holds it within one linear-encoder count.

Uses planner/ and plant/ (owned by other engineers); skipped if they cannot
be imported."""

import dataclasses
import uuid

import can
import numpy as np
import pytest

import planner.plan as plan_mod
import plant.node as plant_node
import plant.press as plant_press
from bus.dbc import load_database
from firmware.config import MODES, load_params
from firmware.node import FirmwareNode
from core.config import DEFAULT_MACHINE, DEFAULT_PROFILE, load_machine

pytestmark = pytest.mark.slow
DB = load_database()


@pytest.fixture(scope="module")
def image():
    return plan_mod.plan_files(DEFAULT_MACHINE, DEFAULT_PROFILE).image(DEFAULT_PROFILE, DEFAULT_MACHINE)


def closed_loop(image, mode, revolutions=3):
    params = dataclasses.replace(load_params(), auto_start=True, mode=MODES[mode])
    ch = f"cl-{uuid.uuid4()}"
    b_fw, b_pl = can.Bus(interface="virtual", channel=ch), can.Bus(interface="virtual", channel=ch)
    try:
        plant = plant_press.PressPlant.from_machine(load_machine(), seed=1)
        pn = plant_node.PlantNode(b_pl, plant, DB, cycles=revolutions)
        fw = FirmwareNode(b_fw, image, params, DB, lockstep=True)
        pn.start()
        while not pn.done:
            pn.poll()
            fw.poll()
        rec = fw.isr.ring.records()
        return fw, rec[-image.n:]
    finally:
        b_fw.shutdown()
        b_pl.shutdown()


def dwell_errors(image, rec):
    d = (rec["k"] >= image.dwell_start_k) & (rec["k"] <= image.dwell_end_k)
    assert d.sum() > 300
    return rec["e"][d]


def test_piecewise_pid_holds_bdc_within_one_count_open_loop_does_not(image):
    fw, rec = closed_loop(image, "piecewise")
    assert fw.sup.state == 2 and fw.isr.faults.flags == 0
    e = dwell_errors(image, rec)
    assert np.abs(e).max() <= 1, (e.min(), e.max())
    assert {0, 1} <= set(rec["state"] >> 8)                  # both gain segments ran

    _, rec_ol = closed_loop(image, "open_loop")
    e_ol = dwell_errors(image, rec_ol)
    assert np.abs(e_ol).max() >= 5                           # the punch leaves BDC (paper Fig. 18)

    _, rec_p = closed_loop(image, "p")
    assert np.abs(dwell_errors(image, rec_p)).max() >= 5     # P alone does not help enough
