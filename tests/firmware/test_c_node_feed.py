"""The whole firmware node with the C ISR against the node with the Python ISR, on a seeded random feed.

Every frame goes to both nodes (``FirmwareNode(impl="python")`` and
``impl="c"``) at the same injected clock: valid sealed SensorFrames (lost
frames, crank-count glitches, linear-count jumps, EncoderFault), random
frames (DBC and unknown identifiers, any DLC, random bytes, half of the
protected ones resealed so they pass the E2E check), an amplifier
heartbeat, a ServoPosition where the servo was last commanded, and operator
Reset / Arm / Start / Stop.  After every frame both nodes must have sent the
same frames, byte for byte, and at the end their controllers' full state
and their summaries agree.  Marked slow: the C library is built by make.
"""

from __future__ import annotations

import dataclasses
import random

import can
import pytest

from bus import e2e
from bus.codec import Codec
from bus.dbc import e2e_data_id, load_database
from bus.inproc import CaptureBus
from firmware import c_isr
from firmware.config import load_params
from firmware.node import FirmwareNode
from firmware.synthetic import synthetic_image

pytestmark = pytest.mark.slow

SEED = 7
FRAMES = 30_000




def test_random_feed_same_frames_from_both_nodes():
    c_isr.build("host")
    rnd = random.Random(SEED)
    print(f"feed seed {SEED}")
    db = load_database()
    codec = Codec(db)
    image = synthetic_image()
    sensor, command = codec.packer("SensorFrame"), codec.packer("ServoCommand")
    operator, position = codec.packer("OperatorCommand"), codec.packer("ServoPosition")
    status = codec.packer("ServoStatus")
    ids = sorted(m.frame_id for m in db.messages) + [0x000, 0x283, 0x7FF]
    length = {m.frame_id: m.length for m in db.messages}
    prot = {m.frame_id: e2e.protector_for(db, m.name) for m in db.messages if e2e_data_id(m) is not None}
    clock = [0]
    # a catch-up fast enough (256 cu/tick^2) to end between the feed's disruptions
    params = dataclasses.replace(load_params(), catch_accel=1 << 16)
    nodes = {impl: FirmwareNode(CaptureBus(), image, params, db, lockstep=False, measure=False,
                                clock_us=lambda: clock[0], impl=impl) for impl in ("python", "c")}
    py, cc = nodes["python"], nodes["c"]
    assert isinstance(cc.isr, c_isr.CIsr) and not isinstance(py.isr, c_isr.CIsr)
    k, last_target, states, sent, enabled = 2000, image.uc[2000], set(), 0, 0
    last_enable = 0

    def deliver(fid: int, data: bytes) -> None:
        for n in (py, cc):
            n.handle(can.Message(arbitration_id=fid, is_extended_id=False, dlc=len(data), data=data), clock[0])
            n.timers(clock[0])

    for i in range(FRAMES):
        clock[0] += 300
        if i % 333 == 0:
            deliver(0x702, bytes([5]))
        if i % 33 == 0:
            deliver(position.frame_id, prot[position.frame_id].seal(position.pack(0, 0, last_target, 0)))
            # a healthy amplifier's status beside it (the random frames below bring alarms)
            deliver(status.frame_id, prot[status.frame_id].seal(status.pack(0, 0, 1, last_enable, 0, 0, 0, 0, 0, 0)))
        if i % 100 == 50:
            for cmd in (3, 5, 1) if rnd.random() < 0.1 else (rnd.choice((3, 3, 5, 5, 5, 1, 1, 2)),):
                deliver(operator.frame_id, prot[operator.frame_id].seal(operator.pack(0, 0, cmd, 0)))
        if rnd.random() < 0.5:
            if rnd.random() < 0.03:
                k = (k + 1) % image.n
                prot[sensor.frame_id].seal(sensor.pack(0, 0, 0, 0, k, 0, image.ref[k]))
            k = (k + (1 if rnd.random() >= 0.002 else 50)) % image.n
            off = rnd.randint(-8, 8) if rnd.random() > 0.05 else rnd.choice((-5000, 400, 100_000))
            y = image.ref[k] + off
            deliver(sensor.frame_id, prot[sensor.frame_id].seal(
                sensor.pack(0, 0, 0, 1 if rnd.random() < 0.005 else 0, k, 0, y)))
        else:
            fid = rnd.choice(ids) if rnd.random() < 0.5 else rnd.randrange(0x800)
            data = rnd.randbytes(rnd.randint(0, 8))
            if fid in prot and len(data) == length.get(fid) and rnd.random() < 0.5:
                data = prot[fid].seal(data)
            deliver(fid, data)
        assert py.bus.sent == cc.bus.sent, f"frame {i}: the nodes sent different frames"
        sent += len(py.bus.sent)
        for fid, data in py.bus.sent:
            if fid == command.frame_id and len(data) == 8:
                last_enable = command.unpack(data)[command.index["Enable"]]
            if fid == command.frame_id and len(data) == 8 and command.unpack(data)[command.index["Enable"]]:
                last_target = command.unpack(data)[command.index["TargetPosition"]]
                enabled += 1
        py.bus.sent.clear()
        cc.bus.sent.clear()
        states.add(py.sup.state)
    assert c_isr.snapshot(py.isr) == c_isr.snapshot(cc.isr)
    a, b = py.summary().to_dict(), cc.summary().to_dict()
    assert (a.pop("impl"), b.pop("impl")) == ("python", "c")
    assert a == b
    assert states == {0, 1, 2, 3}          # INIT, ARMED, RUNNING, FAULT all visited
    assert sent > FRAMES // 3 and enabled > 1000, (sent, enabled)
