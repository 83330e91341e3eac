"""bus/wiring.py: packers, E2E pairs and the DBC's value tables in the YAML/CLI spelling."""

from __future__ import annotations

import pytest

from bus import e2e
from bus.dbc import load_database
from bus.wiring import Wiring, snake
from firmware.params import MODES
from firmware.supervisor import STATE_NAMES


@pytest.fixture(scope="module")
def w():
    return Wiring(load_database())


@pytest.mark.parametrize("label, want", [("FaultReset", "fault_reset"), ("OpenLoop", "open_loop"), ("PID", "pid"),
                                         ("PD", "pd"), ("P", "p"), ("SetMode", "set_mode"),
                                         ("PreOperational", "pre_operational"), ("Controller", "controller")])
def test_snake_case_of_dbc_labels(label, want):
    assert snake(label) == want


def test_value_tables_agree_with_the_firmware(w):
    # the ISR keeps its own tables (it imports no bus); they must be the DBC's
    assert w.values("OperatorCommand", "Mode") == MODES
    assert w.values("ControllerStatus", "Mode") == MODES
    assert w.names("ControllerStatus", "State") == dict(enumerate(STATE_NAMES))
    assert w.values("OperatorCommand", "Command") == {"none": 0, "start": 1, "stop": 2, "fault_reset": 3,
                                                      "set_mode": 4, "arm": 5}


def test_heartbeat_ids_by_node(w):
    assert w.heartbeats() == {"controller": 0x701, "amplifier": 0x702, "plant": 0x703}


def test_protector_and_checker_are_a_pair_with_their_own_state(w):
    p = w.packer("OperatorCommand")
    assert w.packer("OperatorCommand") is p and w.frame_id("OperatorCommand") == 0x030
    prot, chk = w.protector("OperatorCommand"), w.checker("OperatorCommand")
    frames = [prot.seal(p.pack(0, 0, 1, 0)) for _ in range(3)]
    assert [chk.check(f) for f in frames][1:] == [e2e.E2EStatus.OK, e2e.E2EStatus.OK]
    assert chk.check(frames[2]) == e2e.E2EStatus.REPEATED              # this checker remembers
    assert w.checker("OperatorCommand").check(frames[2]) != e2e.E2EStatus.REPEATED   # a new one does not
    bad = bytearray(frames[0])
    bad[0] ^= 0xFF
    assert w.checker("OperatorCommand").check(bytes(bad)) == e2e.E2EStatus.CRC_ERROR


def test_unknown_names_fail_at_once(w):
    with pytest.raises(KeyError):
        w.packer("NoSuchMessage")
    with pytest.raises(KeyError, match="no value table"):
        w.values("SensorFrame", "CrankCount")
