"""rig/operator.py takes command codes, modes, states and heartbeat ids from the DBC."""

from __future__ import annotations

import time
import uuid

import can
import pytest

from bus.dbc import load_database
from bus.wiring import Wiring
from rig.operator import OperatorStation


@pytest.fixture()
def pair():
    ch = f"op-{uuid.uuid4().hex}"
    a, b = can.Bus(interface="virtual", channel=ch), can.Bus(interface="virtual", channel=ch)
    db = load_database()
    st = OperatorStation(a, db, None)
    yield st, b, Wiring(db)
    st.close()
    b.shutdown()


def _recv(bus, fid, timeout=5.0):
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        m = bus.recv(0.05)
        if m is not None and m.arbitration_id == fid:
            return m
    raise AssertionError(f"no frame 0x{fid:03X}")


def test_commands_and_modes_are_encoded_with_the_dbc_codes(pair):
    st, peer, w = pair
    op = w.packer("OperatorCommand")
    st.command("set_mode", st.modes["open_loop"])
    v = op.unpack(bytes(_recv(peer, op.frame_id).data))
    assert v[op.index["Command"]] == w.values("OperatorCommand", "Command")["set_mode"]
    assert v[op.index["Mode"]] == w.values("OperatorCommand", "Mode")["open_loop"]
    with pytest.raises(KeyError):
        st.command("open-loop")


def test_state_and_heartbeats_are_read_by_the_dbc(pair):
    st, peer, w = pair
    status = w.packer("ControllerStatus")
    prot = w.protector("ControllerStatus")
    fault = st.state_codes["FAULT"]
    raw = status.pack(*(fault if name == "State" else 0 for name in status.signals))
    peer.send(can.Message(arbitration_id=status.frame_id, is_extended_id=False, data=prot.seal(raw)))
    peer.send(can.Message(arbitration_id=st.hb["plant"], is_extended_id=False, data=bytes([5])))
    assert st.wait_for(lambda s: s.state == fault and st.hb["plant"] in s.heartbeat_first, 5.0)
    assert st.state_name() == "FAULT" and st.heartbeats[st.hb["plant"]] == 5
