"""The amplifier's defences (bugs and gaps found by the fault scenarios):

* software stroke limits: a target outside the slider's soft limits never
  reaches the loops, is counted, and does not advance the command sequence;
* command conflicts: a second sender repeating the alive counter with other
  data (or commands out of sequence) stops the amplifier (CommandRejected),
  true duplicates do not;
* a quick stop ramps down from the motor's actual speed -- it used to ramp
  from the speed reference, which a far target saturates at the maximum
  speed, so the "stop" first accelerated the slider (17 mm in this test).
"""

import uuid

import can
import numpy as np
import pytest

from bus import e2e
from bus.codec import Codec
from bus.dbc import load_database
from plant.amplifier import DISABLED, ENABLED, FAULT_COMMAND_REJECTED, FAULT_NONE, QUICK_STOP
from plant.node import PlantNode
from plant.press import PressPlant
from core.config import load_machine

DB = load_database()
CODEC = Codec(DB)
CMD = CODEC.packer("ServoCommand")
SENSOR = CODEC.packer("SensorFrame")
MACHINE = load_machine()
UNITS_PER_MM = 131072 / 10.0


class Clock:
    def __init__(self):
        self.t = 0.0

    def __call__(self):
        return self.t


def node_and_sender():
    ch = f"amp-{uuid.uuid4().hex}"
    pb, cb = can.Bus(interface="virtual", channel=ch), can.Bus(interface="virtual", channel=ch)
    plant = PressPlant.from_machine(MACHINE, slider_mm=30.0)
    node = PlantNode(pb, plant, DB, deadline_s=0.05, clock=Clock())
    node.start()
    return node, pb, cb


def current_k(cb):
    k = None
    while (m := cb.recv(0)) is not None:
        if m.arbitration_id == 0x010:
            k = SENSOR.unpack(m.data)[4]
    return k


def send(cb, prot, k, target, enable=1, qs=0, counter=None):
    if counter is not None:
        prot.counter = counter
    data = prot.seal(CMD.pack(0, 0, enable, qs, k, target))
    cb.send(can.Message(arbitration_id=0x020, is_extended_id=False, data=data))
    return data


def test_stroke_limits_match_the_images_soft_limits():
    from rig.bench import setup
    _, img, _, _ = setup()
    plant = PressPlant.from_machine(MACHINE)
    p = plant.amp.p
    assert (p.min_cu, p.max_cu) == (img.slider_min_cu, img.slider_max_cu)
    assert plant.amp.accepts(p.max_cu) and not plant.amp.accepts(p.max_cu + 1)
    assert plant.amp.accepts(p.min_cu) and not plant.amp.accepts(p.min_cu - 1)


def test_out_of_range_target_is_refused_counted_and_keeps_the_sequence():
    node, pb, cb = node_and_sender()
    prot = e2e.protector_for(DB, "ServoCommand")
    try:
        target = round(30.0 * UNITS_PER_MM)
        for _ in range(5):
            k = current_k(cb)
            send(cb, prot, k, target)
            node.poll()
        k = current_k(cb)
        c = prot.counter
        send(cb, prot, k, node.plant.amp.p.max_cu + 1000)      # a spoof or a corruption the CRC missed
        node.poll()
        send(cb, prot, k, target, counter=c)                      # the real controller, same counter
        node.poll()
        s = node.summary()
        assert s.commands.rejected_range == 1 and s.commands.rejected_total == 1
        assert s.commands.taken == 6 and s.pulses == 6
        assert s.amplifier.target_max_cu == target and s.commands.conflicts == 0
    finally:
        pb.shutdown()
        cb.shutdown()


@pytest.mark.parametrize("second_sender", [True, False])
def test_counter_conflicts_stop_the_amplifier_true_duplicates_do_not(second_sender):
    node, pb, cb = node_and_sender()
    prot = e2e.protector_for(DB, "ServoCommand")
    try:
        target = round(30.0 * UNITS_PER_MM)
        for i in range(20):
            k = current_k(cb)
            c = prot.counter
            data = send(cb, prot, k, target + 10 * i)
            if second_sender:                                   # same counter, other data
                send(cb, prot, k, target + 5000, counter=c)
            else:                                               # the same frame again
                cb.send(can.Message(arbitration_id=0x020, is_extended_id=False, data=data))
            node.poll()
        s = node.summary()
        if second_sender:
            assert s.commands.conflicts == 20
            assert node.plant.amp.mode == QUICK_STOP and node.plant.amp.fault == FAULT_COMMAND_REJECTED
        else:
            assert s.commands.conflicts == 0 and s.commands.rejected_e2e["REPEATED"] == 20
            assert node.plant.amp.mode == ENABLED and node.plant.amp.fault == 0
    finally:
        pb.shutdown()
        cb.shutdown()


def test_quick_stop_decelerates_from_the_actual_speed():
    plant = PressPlant.from_machine(MACHINE, slider_mm=30.0)
    here = round(30.0 * UNITS_PER_MM)
    for _ in range(20):
        plant.step_pulse(here, True, False)
    far = here + round(25.0 * UNITS_PER_MM)                     # 25 mm away: the speed reference saturates
    for _ in range(3):
        plant.step_pulse(far, True, False)
    assert plant.amp.w_ref == pytest.approx(plant.amp.p.max_speed)
    w0 = abs(plant.servo_speed_rad_s)
    assert w0 < 0.2 * plant.amp.p.max_speed                     # the motor is far slower than its reference
    s0 = plant.slider_mm
    speeds = []
    for _ in range(400):
        plant.step_pulse(far, True, True)                      # QuickStop
        speeds.append(abs(plant.servo_speed_rad_s))
    assert plant.amp.mode == QUICK_STOP
    # until the QuickStop arrives (command latency) and takes effect (next
    # sample) the motor may still gain what its torque limit gives; no more
    amp = plant.amp.p
    a_max = amp.max_torque / amp.inertia
    assert max(speeds) <= w0 + a_max * (plant.params.command_latency_s + 300e-6)
    # before the fix the ramp started at the saturated reference: 17 mm of travel at up to 1640 r/min
    assert abs(plant.slider_mm - s0) < 0.5 and speeds[-1] < 0.5


def test_a_fault_found_while_disabled_clears_like_a_quick_stop():
    """A command conflict while DISABLED sets the FaultCode only (the
    amplifier's alarm); the next disabled command without QuickStop clears
    it, as it clears a quick stop.  It used to stand for good: the crank's
    safety relay then stopped the press at every run command."""
    plant = PressPlant.from_machine(MACHINE, slider_mm=30.0)
    here = round(30.0 * UNITS_PER_MM)
    amp = plant.amp
    plant.step_pulse(here, False, False)
    amp.command_fault(FAULT_COMMAND_REJECTED, 0.0)
    assert amp.mode == DISABLED and amp.fault == FAULT_COMMAND_REJECTED
    plant.step_pulse(here, False, True)             # QuickStop still set: stays
    plant.step_pulse(here, False, True)
    assert amp.fault == FAULT_COMMAND_REJECTED
    for _ in range(3):
        plant.step_pulse(here, False, False)
    assert amp.mode == DISABLED and amp.fault == FAULT_NONE
    for _ in range(3):
        plant.step_pulse(here, True, False)         # and Enable works again
    assert amp.mode == ENABLED
