"""The controller's safe state and malformed frames (bugs found by the fault scenarios).

* ``safe_state: retract`` (the default): in FAULT the slider target moves at
  the slider rate limit to the image's die-safe position and stays there; the
  node keeps commanding it when sensor frames stop (real time), not in
  lockstep (time stands still there without frames).
* A frame of a known message with the wrong length is rejected and counted,
  never an exception (ServoPosition / AmplifierHeartbeat used to raise).
"""

import dataclasses
import uuid

import can
import numpy as np
import pytest

from bus import e2e
from bus.codec import Codec
from bus.dbc import load_database
from firmware import faults as F
from firmware.config import load_params
from firmware.isr import Ports, make_controller, retract_target
from firmware.node import FirmwareNode
from firmware.supervisor import ARMED, CMD_ARM, CMD_START, FAULT, RUNNING
from firmware.synthetic import synthetic_image

DB = load_database()
CODEC = Codec(DB)
SENSOR = CODEC.packer("SensorFrame")
COMMAND = CODEC.packer("ServoCommand")
IMAGE = synthetic_image()


def _isr(**over):
    params = dataclasses.replace(load_params(), **over)
    ports = Ports(lambda d: int(e2e.OK), SENSOR.unpack, COMMAND.pack, lambda d: None, int(e2e.OK),
                  int(e2e.OK_SOME_LOST))
    return make_controller(IMAGE, params, ports, ring_records=4096), params


def _run_to_fault(isr, k0=2000, ticks=30):
    sup = isr.sup
    t = 0
    for _ in range(2):      # twice: a disabled servo's position is confirmed by the next
        # where the feed-forward's first target is (no catch-up: the loop starts at once)
        isr.on_servo_position(isr.tab[k0][1], t)
    sup.on_servo_heartbeat(5, t)
    assert sup.on_operator(CMD_ARM, 0, t) and sup.on_operator(CMD_START, 0, t)
    k = k0
    for _ in range(ticks):
        t += 300
        isr.on_sensor_frame(SENSOR.pack(0, 0, 0, 0, k, 0, IMAGE.ref[k]), t)
        k += 1
    assert sup.state == RUNNING
    before = isr.up_prev
    t += 300
    out = isr.on_sensor_frame(SENSOR.pack(0, 0, 0, 0, k, 0, IMAGE.ref[k] + 500), t)   # encoder jump
    assert sup.state == FAULT and isr.faults.active(F.ENCODER_JUMP)
    return k + 1, t, before, dict(zip(COMMAND.signals, COMMAND.unpack(out)))


def test_retract_target_is_the_punch_raising_extreme_of_the_plan():
    assert all(g < 0 for g in IMAGE.gain)              # ds/dy < 0: a smaller s lifts the punch
    assert retract_target(IMAGE) == min(IMAGE.uc)
    flipped = dataclasses.replace(IMAGE, gain=tuple(-g for g in IMAGE.gain))
    assert retract_target(flipped) == max(IMAGE.uc)
    clipped = dataclasses.replace(IMAGE, slider_min_cu=min(IMAGE.uc) + 1000)
    assert retract_target(clipped) == min(IMAGE.uc) + 1000


def test_retract_moves_at_the_rate_limit_to_the_die_safe_target_and_stays():
    isr, params = _isr(safe_retract=True)
    k, t, before, first = _run_to_fault(isr)
    goal = retract_target(IMAGE)
    assert goal < before
    assert first["Enable"] == 1 and first["QuickStop"] == 0
    targets = [first["TargetPosition"]]
    for _ in range(2000):
        t += 300
        out = isr.on_sensor_frame(SENSOR.pack(0, 0, 0, 0, k % IMAGE.n, 0, IMAGE.ref[k % IMAGE.n]), t)
        targets.append(COMMAND.unpack(out)[COMMAND.index["TargetPosition"]])
        k += 1
    steps = np.diff([before] + targets)
    assert np.all(steps <= 0) and np.all(steps >= -params.slider_rate_cu)     # monotone, rate-limited
    assert targets[-1] == goal and targets[-200:] == [goal] * 200
    assert all(IMAGE.slider_min_cu <= x <= IMAGE.slider_max_cu for x in targets)
    assert isr.sup.state == FAULT


def test_hold_keeps_the_last_target():
    isr, _ = _isr(safe_retract=False)
    k, t, before, first = _run_to_fault(isr)
    assert first["TargetPosition"] == before
    out = isr.on_sensor_frame(SENSOR.pack(0, 0, 0, 0, k, 0, IMAGE.ref[k]), t + 300)
    assert COMMAND.unpack(out)[COMMAND.index["TargetPosition"]] == before


def test_safe_command_steps_by_elapsed_periods_and_echoes_the_last_count():
    isr, params = _isr(safe_retract=True)
    k, t, before, first = _run_to_fault(isr)
    up = isr.up_prev
    c = dict(zip(COMMAND.signals, COMMAND.unpack(isr.safe_command(3, 0))))
    assert c["TargetPosition"] == up - 3 * params.slider_rate_cu and c["Enable"] == 1
    assert c["CrankCountEcho"] == isr.k_prev
    isr2, _ = _isr(safe_retract=False)
    _run_to_fault(isr2)
    held = isr2.up_prev
    assert COMMAND.unpack(isr2.safe_command(5, 0))[COMMAND.index["TargetPosition"]] == held


class _Peer:
    def __init__(self, ch):
        self.bus = can.Bus(interface="virtual", channel=ch)
        self.prot = e2e.protector_for(DB, "SensorFrame")
        self.k = 2000

    def sensor(self, offset=0):
        data = self.prot.seal(SENSOR.pack(0, 0, 0, 0, self.k, 0, IMAGE.ref[self.k] + offset))
        self.bus.send(can.Message(arbitration_id=0x010, is_extended_id=False, data=data))
        self.k += 1

    def send(self, fid, data):
        self.bus.send(can.Message(arbitration_id=fid, is_extended_id=False, data=data, dlc=len(data)))

    def commands(self):
        out = []
        while (m := self.bus.recv(0)) is not None:
            if m.arbitration_id == 0x020:
                out.append(dict(zip(COMMAND.signals, COMMAND.unpack(m.data))))
        return out


def _node(lockstep, **over):
    ch = f"safe-{uuid.uuid4()}"
    params = dataclasses.replace(load_params(), auto_start=True, **over)
    node = FirmwareNode(can.Bus(interface="virtual", channel=ch), IMAGE, params, DB, lockstep=lockstep,
                        measure=False)
    peer = _Peer(ch)
    peer.send(0x702, bytes([5]))
    for _ in range(2):      # twice: a disabled servo's position is confirmed by the next
        node.isr.on_servo_position(IMAGE.uc[peer.k], 0)
    return node, peer


@pytest.mark.parametrize("lockstep", [False, True])
def test_node_keeps_retracting_when_sensor_frames_stop_in_real_time_only(lockstep):
    node, peer = _node(lockstep)
    t = 0
    try:
        for i in range(60):
            peer.sensor(offset=500 if i == 50 else 0)      # the jump faults the controller at tick 50
            t += 300
            node.poll(None if lockstep else t)
        assert node.sup.state == FAULT
        peer.commands()
        for _ in range(200):                                # frames stop: 200 periods, polled every 300 us
            t += 300
            node.poll(None if lockstep else t)
        cmds = peer.commands()
        if lockstep:
            assert cmds == [] and node.safe_commands == 0
        else:
            assert len(cmds) == node.safe_commands > 50
            targets = [c["TargetPosition"] for c in cmds]
            assert targets == sorted(targets, reverse=True) and targets[-1] == retract_target(IMAGE)
            assert all(c["Enable"] == 1 for c in cmds)
            s = node.summary()
            assert s.safe_commands == node.safe_commands
            assert s.command_target_cu.min == retract_target(IMAGE)
    finally:
        node.bus.shutdown()
        peer.bus.shutdown()


def test_wrong_length_frames_are_counted_never_raise_and_a_short_spoof_still_latches():
    node, peer = _node(True)
    try:
        for fid, n in ((0x010, 7), (0x282, 3), (0x702, 0), (0x182, 9 - 1 - 4), (0x030, 8), (0x703, 2),
                       (0x040, 5)):
            peer.send(fid, bytes(range(n)))
        node.poll()
        s = node.summary()
        assert s.rejected_dlc == {"SensorFrame": 1, "ServoPosition": 1, "AmplifierHeartbeat": 1,
                                     "ServoStatus": 1, "OperatorCommand": 1, "PlantHeartbeat": 1,
                                     "ControllerParameter": 1}
        assert node._ticks == 0 and not node.isr.faults.flags
        peer.send(0x020, bytes(3))                          # our identifier, from elsewhere, any length
        node.poll()
        assert node.isr.faults.active(F.COMMAND_SPOOF)
    finally:
        node.bus.shutdown()
        peer.bus.shutdown()
