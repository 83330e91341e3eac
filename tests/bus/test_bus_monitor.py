"""press monitor on a python-can virtual bus, in process: decoded loop frames, rates, E2E, controller state."""

from __future__ import annotations

import io
import re
import threading

import can
import pytest

from bus.codec import Codec
from bus.dbc import load_database
from bus.monitor import Monitor, run_plain
from bus.wiring import Wiring

DB = load_database()
W = Wiring(DB)


def _frames(n: int, corrupt_at: int | None = None):
    """n SensorFrame/ServoCommand pairs with E2E, then a ControllerStatus (RUNNING, piecewise) and heartbeats."""
    sensor, cmd = W.packer("SensorFrame"), W.packer("ServoCommand")
    ps, pc = W.protector("SensorFrame"), W.protector("ServoCommand")
    out = []
    for k in range(n):
        v = [0] * len(sensor.signals)
        v[sensor.index["CrankCount"]], v[sensor.index["LinearCount"]] = k, -3927
        data = ps.protect(bytearray(sensor.pack(*v)))
        if k == corrupt_at:
            data[3] ^= 0x10
        out.append(can.Message(arbitration_id=sensor.frame_id, data=bytes(data), is_extended_id=False))
        c = [0] * len(cmd.signals)
        c[cmd.index["CrankCountEcho"]], c[cmd.index["TargetPosition"]], c[cmd.index["Enable"]] = k, 786432, 1
        out.append(can.Message(arbitration_id=cmd.frame_id, data=bytes(pc.protect(bytearray(cmd.pack(*c)))),
                               is_extended_id=False))
    codec = Codec(DB)
    st = {s: 0 for s in codec.packer("ControllerStatus").signals}
    st.update(State="RUNNING", Mode="Piecewise", FaultEncoderJump=1)
    data = bytearray(codec.encode("ControllerStatus", st, scaling=True))
    out.append(can.Message(arbitration_id=0x181, data=bytes(W.protector("ControllerStatus").protect(data)),
                           is_extended_id=False))
    out.append(can.Message(arbitration_id=0x701, data=bytes([5]), is_extended_id=False))
    out.append(can.Message(arbitration_id=0x7FF, data=b"\x00", is_extended_id=False))   # not in the DBC
    return out


def test_monitor_decodes_counts_rates_e2e_and_state():
    t = [100.0]
    mon = Monitor(DB, clock=lambda: t[0], window_s=1.0)
    for i, m in enumerate(_frames(50, corrupt_at=20)):
        t[0] = 100.0 + i * 0.001
        mon.on_message_received(m)
    rates = mon.rates()
    assert rates["SensorFrame"] == pytest.approx(50 / (t[0] - 100.0), rel=0.05)
    screen = "\n".join(mon.render(200, 45))
    assert "controller  RUNNING  mode Piecewise  faults EncoderJump" in screen
    assert "Controller Operational" in screen and "0x7FF" in screen
    rows = [ln for ln in screen.splitlines() if ln.startswith("0x")]
    assert rows[0].startswith("0x010  SensorFrame") and rows[1].startswith("0x020  ServoCommand")
    assert "TargetPosition=60 mm" in rows[1] and "LinearCount=-78.54 mm" in rows[0]
    assert "crc 1" in rows[0] and "VALID" in rows[1]


def test_monitor_on_a_virtual_bus_in_process():
    channel = "monitor-test"
    rx = can.Bus(interface="virtual", channel=channel)
    tx = can.Bus(interface="virtual", channel=channel)
    out = io.StringIO()
    done = threading.Event()
    try:
        def send():
            for m in _frames(200):
                tx.send(m)
            done.set()

        th = threading.Thread(target=send)
        th.start()
        mon = Monitor(DB)
        n = run_plain(rx, mon, interval=0.2, duration=None, out=out, width=160,
                      stop=lambda: done.is_set() and mon.frames >= 403)
        th.join()
    finally:
        rx.shutdown()
        tx.shutdown()
    assert n == 403
    text = out.getvalue()
    assert "0x010  SensorFrame" in text and "0x020  ServoCommand" in text and "RUNNING" in text
    assert "VALID (OK)" in text


def test_press_monitor_command_in_process(capsys):
    from rig.cli import main

    tx = can.Bus(interface="virtual", channel="monitor-cli")
    stop = threading.Event()

    def send():          # until the command returns: its bus opens whenever the import and set-up are done
        while not stop.is_set():
            for m in _frames(5):
                tx.send(m)
            stop.wait(0.05)

    th = threading.Thread(target=send)
    th.start()
    try:
        assert main(["monitor", "-i", "virtual", "-c", "monitor-cli", "--duration", "2", "--plain",
                     "--interval", "0.5"]) == 0
    finally:
        stop.set()
        th.join()
        tx.shutdown()
    out, err = capsys.readouterr()
    assert "0x020  ServoCommand" in out and "RUNNING" in out
    assert re.search(r"press monitor: [1-9]\d* frames", err), err
