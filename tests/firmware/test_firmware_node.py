"""firmware/node.py on python-can's virtual bus, in one thread (lockstep),
and `press firmware` as a process stopped by SIGTERM."""

import json
import uuid

import can
import dataclasses
import numpy as np
import pytest

from bus import e2e
from bus.codec import Codec
from bus.dbc import load_database
from firmware import faults as F
from firmware.config import load_params
from firmware.node import FirmwareNode
from firmware.supervisor import ARMED, CMD_START, CMD_STOP, FAULT, RUNNING
from firmware.synthetic import synthetic_image

DB = load_database()
CODEC = Codec(DB)
IMAGE = synthetic_image()


class MiniPlant:
    """Test stand-in for the plant: sends sensor frames and the amplifier's
    heartbeat, and collects what the controller sends."""

    def __init__(self, channel):
        self.bus = can.Bus(interface="virtual", channel=channel)
        self.sensor = CODEC.packer("SensorFrame")
        self.prot = e2e.protector_for(DB, "SensorFrame")
        self.op_prot = e2e.protector_for(DB, "OperatorCommand")
        self.pos_prot = e2e.protector_for(DB, "ServoPosition")
        self.k = 5600
        self.got = []

    def send_sensor(self, offset=0):
        data = self.prot.seal(self.sensor.pack(0, 0, 0, 0, self.k, 0, IMAGE.ref[self.k] + offset))
        self.bus.send(can.Message(arbitration_id=0x010, is_extended_id=False, data=data))
        self.k = (self.k + 1) % IMAGE.n

    def heartbeat(self, nmt=5):
        """The amplifier's heartbeat and two ServoPositions (the slider on the
        plan; the second confirms the first): arming needs both."""
        self.bus.send(can.Message(arbitration_id=0x702, is_extended_id=False, data=bytes([nmt])))
        for _ in range(2):
            data = self.pos_prot.seal(CODEC.packer("ServoPosition").pack(0, 0, IMAGE.uc[self.k], 0))
            self.bus.send(can.Message(arbitration_id=0x282, is_extended_id=False, data=data))

    def operator(self, cmd, mode=0):
        data = self.op_prot.seal(CODEC.packer("OperatorCommand").pack(0, 0, cmd, mode))
        self.bus.send(can.Message(arbitration_id=0x030, is_extended_id=False, data=data))

    def collect(self):
        while (m := self.bus.recv(0)) is not None:
            self.got.append(m)

    def of(self, fid):
        return [m for m in self.got if m.arbitration_id == fid]


def lockstep_run(tmp_path, ticks=400, auto=True, name="run"):
    ch = f"fw-{uuid.uuid4()}"
    params = dataclasses.replace(load_params(), auto_start=auto)
    fw_bus = can.Bus(interface="virtual", channel=ch)
    plant = MiniPlant(ch)
    node = FirmwareNode(fw_bus, IMAGE, params, DB, lockstep=True, out_dir=tmp_path / name)
    plant.heartbeat()
    for i in range(ticks):
        if i % 333 == 0:
            plant.heartbeat()
        plant.send_sensor(offset=-2)
        node.poll()
        plant.collect()
    summ = node.close()
    fw_bus.shutdown()
    plant.bus.shutdown()
    return node, plant, summ


def test_lockstep_answers_every_frame_with_its_echo_and_sends_cyclic_frames(tmp_path):
    node, plant, summ = lockstep_run(tmp_path)
    cmds = plant.of(0x020)
    assert len(cmds) == 400
    echo = CODEC.packer("ServoCommand")
    assert [echo.unpack(m.data)[4] for m in cmds] == [(5600 + i) % IMAGE.n for i in range(400)]
    chk = e2e.checker_for(DB, "ServoCommand")
    assert all(chk.check(m.data) == e2e.OK for m in cmds)
    status = plant.of(0x181)
    assert len(status) == 400 * 300 // 10_000 + 1        # every 10 ms of crank time
    st = CODEC.packer("ControllerStatus")
    assert st.unpack(status[-1].data)[st.index["State"]] == RUNNING
    hb = [m.data[0] for m in plant.of(0x701)]
    assert hb[0] == 0 and hb[-1] == 5 and len(hb) == 2       # BootUp, then Operational
    assert summ.state == "RUNNING" and summ.ticks == 400
    assert summ.isr_time is None                           # lockstep: not measured
    out = tmp_path / "run"
    recs = np.load(out / "telemetry.npz")["records"]
    assert len(recs) == 400 and recs["k"][0] == 5600
    assert json.loads((out / "summary.json").read_text())["telemetry"]["records"] == 400


def test_lockstep_is_bit_for_bit_reproducible(tmp_path):
    _, p1, _ = lockstep_run(tmp_path, ticks=700, name="a")
    _, p2, _ = lockstep_run(tmp_path, ticks=700, name="b")
    assert [(m.arbitration_id, bytes(m.data)) for m in p1.got] == [(m.arbitration_id, bytes(m.data)) for m in p2.got]
    a = np.load(tmp_path / "a" / "telemetry.npz")["records"]
    b = np.load(tmp_path / "b" / "telemetry.npz")["records"]
    assert a.tobytes() == b.tobytes()


def test_operator_commands_and_spoof_over_the_bus(tmp_path):
    ch = f"fw-{uuid.uuid4()}"
    fw_bus = can.Bus(interface="virtual", channel=ch)
    plant = MiniPlant(ch)
    rogue = can.Bus(interface="virtual", channel=ch)
    node = FirmwareNode(fw_bus, IMAGE, load_params(), DB, lockstep=True)
    plant.heartbeat()
    plant.send_sensor()
    node.poll()
    plant.operator(5)                  # Arm
    plant.send_sensor()
    node.poll()
    assert node.sup.state == ARMED
    plant.operator(CMD_START)
    for _ in range(300):                # the start interlock: the slider catches up with the plan first
        plant.send_sensor()
        node.poll()
        if node.sup.state == RUNNING:
            break
    assert node.sup.state == RUNNING
    plant.operator(CMD_STOP)
    node.poll()
    assert node.sup.state == ARMED
    plant.operator(CMD_START)
    node.poll()
    rogue.send(can.Message(arbitration_id=0x020, is_extended_id=False, data=bytes(8)))
    node.poll()
    assert node.sup.state == FAULT and node.isr.faults.active(F.COMMAND_SPOOF)
    summ = node.close()
    assert summ.faults["active"] == ["command_spoof"]
    for b in (fw_bus, plant.bus, rogue):
        b.shutdown()




def test_real_time_mode_measures_isr_time_latency_and_late_ticks(tmp_path):
    ch = f"fw-{uuid.uuid4()}"
    fw_bus = can.Bus(interface="virtual", channel=ch)
    plant = MiniPlant(ch)
    params = dataclasses.replace(load_params(), auto_start=True)
    node = FirmwareNode(fw_bus, IMAGE, params, DB, lockstep=False, out_dir=tmp_path / "rt")
    plant.heartbeat()
    for _ in range(300):
        plant.send_sensor()
        node.poll()
        plant.collect()
    summ = node.close()
    fw_bus.shutdown()
    plant.bus.shutdown()
    recs = np.load(tmp_path / "rt" / "telemetry.npz")["records"]
    assert len(recs) == 300 and (recs["isr_ns"] > 0).all()
    assert (recs["latency_ns"] >= recs["isr_ns"]).all()
    assert summ.isr_time.n == 300 and summ.latency.median_us >= summ.isr_time.median_us
    period = summ.measured_period_us
    assert period > 0
    # a late tick: latency above deadline_pulses (1) measured periods (nominal before one is measured)
    per = np.where(recs["period_us"] > 0, recs["period_us"], 300).astype(np.int64)
    assert summ.deadline_misses == int((recs["latency_ns"] > per * 1000).sum())
    timing = plant.of(0x281)
    assert timing and CODEC.packer("ControllerTiming").unpack(timing[-1].data)[1] > 0   # IsrTimeWorst


def _status_stop_bits(plant):
    st = CODEC.packer("ControllerStatus")
    ix = st.index
    return [(st.unpack(m.data)[ix["State"]], st.unpack(m.data)[ix["CrankStopRequest"]]) for m in plant.of(0x181)]


@pytest.mark.parametrize("fault, stops", [("servo_fault", True), ("encoder_jump", False)])
def test_crank_stop_request_goes_out_at_once_for_its_faults(fault, stops):
    """FAULT with a fault of supervisor.crank_stop_faults raises
    ControllerStatus.CrankStopRequest, in the same timer pass (not at the next
    10 ms period); a fault the retract handles leaves it 0."""
    ch = f"fw-{uuid.uuid4()}"
    params = dataclasses.replace(load_params(), auto_start=True)
    assert params.crank_stop_mask & (1 << F.NAMES.index("servo_fault"))
    assert not params.crank_stop_mask & (1 << F.NAMES.index("encoder_jump"))
    fw_bus = can.Bus(interface="virtual", channel=ch)
    plant = MiniPlant(ch)
    node = FirmwareNode(fw_bus, IMAGE, params, DB, lockstep=True)
    ss, ss_prot = CODEC.packer("ServoStatus"), e2e.protector_for(DB, "ServoStatus")
    plant.heartbeat()
    for _ in range(200):
        plant.send_sensor(offset=-2)
        node.poll()
    assert node.sup.state == RUNNING
    plant.collect()
    plant.got.clear()
    for _ in range(3):                      # in the middle of a status period
        plant.send_sensor(offset=-2)
        node.poll()
    plant.collect()
    before = len(plant.of(0x181))
    if fault == "servo_fault":
        plant.bus.send(can.Message(arbitration_id=0x182, is_extended_id=False,
                                   data=ss_prot.seal(ss.pack(0, 0, 1, 1, 1, 1, 1, 0, 0, 0))))
        plant.send_sensor(offset=-2)
    else:
        plant.send_sensor(offset=500)
    node.poll()
    plant.collect()
    assert node.sup.state == FAULT and fault in F.decode(node.isr.faults.flags)
    bits = _status_stop_bits(plant)
    if stops:
        assert len(bits) == before + 1 and bits[-1] == (FAULT, 1)
    else:
        assert len(bits) == before
    for _ in range(100):
        plant.send_sensor(offset=-2)
        node.poll()
    plant.collect()
    assert {b for b in _status_stop_bits(plant)[before:]} == {(FAULT, 1 if stops else 0)}
    fw_bus.shutdown()
    plant.bus.shutdown()
