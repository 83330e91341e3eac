"""The plant's CAN node: lockstep exchange, E2E rejection, deadlines, timers, exit paths."""

import json
import uuid

import can
import numpy as np
import pytest

from bus import e2e
from bus.codec import Codec
from bus.dbc import load_database
from plant.node import NMT_STOPPED, PlantNode
from plant.press import PressPlant
from plant.trace import CMD_NONE, CMD_TAKEN, load_trace
from core.config import load_machine


@pytest.fixture(scope="module")
def machine():
    return load_machine()


@pytest.fixture(scope="module")
def db():
    return load_database()


class Controller:
    """A scripted controller on the bus: answers each SensorFrame (or not)."""

    def __init__(self, bus, db, target=lambda k: 400000, skip=(), corrupt=(), stale=()):
        c = Codec(db)
        self.bus, self.sensor, self.cmd = bus, c.packer("SensorFrame"), c.packer("ServoCommand")
        self.prot = e2e.protector_for(db, "ServoCommand")
        self.check = e2e.checker_for(db, "SensorFrame")
        self.target, self.skip, self.corrupt, self.stale = target, set(skip), set(corrupt), set(stale)
        self.frames = 0
        self.statuses = []

    def poll(self):
        while (msg := self.bus.recv(0)) is not None:
            if msg.arbitration_id != self.sensor.frame_id:
                continue
            self.statuses.append(self.check.check(msg.data))
            _, _, _, _, k, _, _ = self.sensor.unpack(msg.data)
            i = self.frames
            self.frames += 1
            if i in self.skip:
                continue
            echo = (k - 1) % 10000 if i in self.stale else k
            data = bytearray(self.prot.seal(self.cmd.pack(0, 0, 1, 0, echo, self.target(k))))
            if i in self.corrupt:
                data[5] ^= 0x10
            self.bus.send(can.Message(arbitration_id=self.cmd.frame_id, is_extended_id=False, data=data))
            if i in self.corrupt:       # the good one follows: only the alive counter tells
                self.bus.send(can.Message(arbitration_id=self.cmd.frame_id, is_extended_id=False,
                                          data=self.prot.seal(self.cmd.pack(0, 0, 1, 0, echo, self.target(k)))))


class Clock:
    def __init__(self):
        self.t = 0.0

    def __call__(self):
        return self.t


def _buses(n):
    ch = f"plant-test-{uuid.uuid4().hex}"
    return [can.Bus(interface="virtual", channel=ch) for _ in range(n)]


def _run(machine, db, pulses, out_dir=None, **ctl_kw):
    pb, cb, lb = _buses(3)
    plant = PressPlant.from_machine(machine, slider_mm=400000 * 10 / 131072)
    clock = Clock()
    node = PlantNode(pb, plant, db, cycles=pulses / 10000, deadline_s=0.05, out_dir=out_dir, clock=clock)
    ctl = Controller(cb, db, **ctl_kw)
    frames = []
    try:
        while not node.done:
            node.poll()
            ctl.poll()
            clock.t += 0.001                # a missed deadline takes 50 polls
            while (m := lb.recv(0)) is not None:
                frames.append((m.arbitration_id, bytes(m.data)))
        summary = node.close()
        while (m := lb.recv(0)) is not None:
            frames.append((m.arbitration_id, bytes(m.data)))
    finally:
        for b in (pb, cb, lb):
            b.shutdown()
    return node, ctl, frames, summary


def test_lockstep_is_bit_for_bit_reproducible(machine, db):
    target = lambda k: 400000 + 20 * (k % 500)  # noqa: E731
    _, ctl, a, s = _run(machine, db, 1500, target=target)
    _, _, b, _ = _run(machine, db, 1500, target=target)
    assert a == b
    assert s.pulses == 1500 and s.missed_deadlines == 0 and s.commands.taken == 1500
    assert all(st <= e2e.E2EStatus.OK for st in ctl.statuses)          # our frames pass the E2E check
    ids = [i for i, _ in a]
    assert ids.count(0x010) == 1500                 # the start frame and one per pulse but the last
    # ServoStatus/ServoPosition every 10 ms and heartbeats every 100 ms of simulated time
    sim = s.simulated_s
    assert ids.count(0x182) in (int(sim / 0.010), int(sim / 0.010) + 1) and ids.count(0x282) == ids.count(0x182)
    pos_check = e2e.checker_for(db, "ServoPosition")       # the amplifier seals its ServoPosition too
    assert all(pos_check.check(d) == e2e.OK for i, d in a if i == 0x282)
    assert ids.count(0x702) in (int(sim / 0.100) + 1, int(sim / 0.100) + 2)   # + the final Stopped
    assert a[-1] == (0x703, bytes([NMT_STOPPED])) and a[-2] == (0x702, bytes([NMT_STOPPED]))


def test_missed_deadline_keeps_the_last_command(machine, db, tmp_path):
    node, _, _, s = _run(machine, db, 300, out_dir=tmp_path, skip={100, 200, 201})
    assert s.missed_deadlines == 3 and s.commands.taken == 297
    cols, meta = load_trace(tmp_path / "trace.npz")
    assert len(cols["pulse"]) == 300 and meta["pulses"] == 300
    cmd = cols["command"]
    assert list(np.flatnonzero(cmd == CMD_NONE)) == [100, 200, 201]
    assert np.all(cmd[cmd != CMD_NONE] == CMD_TAKEN)
    assert cols["target_cu"][100] == cols["target_cu"][99]         # the last target kept
    assert json.loads((tmp_path / "summary.json").read_text())["missed_deadlines"] == 3


def test_bad_and_stale_commands_are_rejected_and_counted(machine, db):
    node, _, frames, s = _run(machine, db, 200, corrupt={10, 50}, stale={80})
    c = s.commands
    assert c.rejected_e2e["CRC_ERROR"] == 2
    assert c.rejected_stale == 1
    assert s.missed_deadlines == 1               # the stale answer was the only one to pulse 80
    # the count reaches the controller in ServoStatus.RejectedCommands
    status = Codec(db).packer("ServoStatus")
    last = [d for i, d in frames if i == 0x182][-1]
    assert status.unpack(last)[status.index["RejectedCommands"]] == 3


def test_trace_is_written_when_the_run_ends_in_an_exception(machine, db, tmp_path):
    (pb,) = _buses(1)
    plant = PressPlant.from_machine(machine)
    try:
        with pytest.raises(RuntimeError):
            with PlantNode(pb, plant, db, out_dir=tmp_path) as node:
                node.start()
                for _ in range(5):
                    node._lockstep_step(None, True, False)
                raise RuntimeError("controller crashed")
    finally:
        pb.shutdown()
    s = json.loads((tmp_path / "summary.json").read_text())
    assert s["pulses"] == 5 and "RuntimeError" in s["meta"]["stopped_by"]
    cols, _ = load_trace(tmp_path / "trace.npz")
    assert len(cols["k"]) == 5


def test_realtime_mode_takes_commands_as_they_come(machine, db):
    pb, cb = _buses(2)
    plant = PressPlant.from_machine(machine, slider_mm=400000 * 10 / 131072)
    clock = Clock()
    node = PlantNode(pb, plant, db, mode="realtime", clock=clock)
    ctl = Controller(cb, db, skip=set(range(50, 60)))
    try:
        node.start()
        for i in range(400):              # 40 ms of (fake) wall time in 0.1 ms polls
            clock.t += 1e-4
            node.poll()
            if (i // 10) % 5 != 0:        # the controller sometimes stalls for 1 ms: late answers
                ctl.poll()
        s = node.close()
    finally:
        pb.shutdown()
        cb.shutdown()
    assert 130 <= s.pulses <= 135                # 40 ms at 300 us per pulse
    assert s.commands.taken > 100
    assert s.commands.late > 0 and s.missed_deadlines >= 10


def test_realtime_epilogue_hands_commands_to_the_amplifier(machine, db):
    # after the cycles (linger) the press publishes on until the rig has
    # stopped the controller: the commands it gets meanwhile reach the
    # amplifier, whose command watchdog (20 ms) must not trip in that time;
    # nothing of it is recorded
    pb, cb = _buses(2)
    plant = PressPlant.from_machine(machine, slider_mm=400000 * 10 / 131072)
    clock = Clock()
    node = PlantNode(pb, plant, db, mode="realtime", clock=clock, cycles=0.003)
    ctl = Controller(cb, db)
    try:
        node.start()
        for _ in range(200):              # 10 ms: the 30 pulses of the cycles
            clock.t += 5e-5
            node.poll()
            ctl.poll()
        assert node.done
        node.epilogue = True              # what the lingering loop sets once the cycles are done
        rows, taken = len(node.timing), node.taken
        data = ctl.prot.seal(ctl.cmd.pack(0, 0, 1, 0, node._published_k, 401234))
        node.handle(can.Message(arbitration_id=ctl.cmd.frame_id, is_extended_id=False, data=data), clock.t)
        node.close()
    finally:
        pb.shutdown()
        cb.shutdown()
    assert plant.last_target_cu == 401234 and plant.amp.pending[-1][1] == 401234
    assert len(node.timing) == rows and node.taken == taken
