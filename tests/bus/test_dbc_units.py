"""config/press.dbc: every signal with a physical meaning reads in engineering units in stock tools
(cantools, CANoe, SavvyCAN), while the codec keeps working on raw integers."""

from __future__ import annotations

import pytest

from bus.codec import Codec
from bus.dbc import load_database
from core.config import load_machine
from core.units import cu_to_mm

DB = load_database()
M = load_machine()
CU_MM = M.ballscrew.lead_mm / M.servo_command.units_per_motor_rev

PHYSICAL = {
    ("SensorFrame", "LinearCount"): ("mm", M.linear_encoder.mm_per_count),
    ("ServoCommand", "TargetPosition"): ("mm", CU_MM),
    ("ServoPosition", "ActualPosition"): ("mm", CU_MM),
    ("ServoPosition", "PositionError"): ("mm", CU_MM),
    ("ControllerStatus", "FollowingError"): ("mm", M.linear_encoder.mm_per_count),
    ("ServoStatus", "Speed"): ("rpm", 0.1),
    ("ServoStatus", "Torque"): ("%", 0.1),
    ("ControllerTiming", "IsrTimeLast"): ("us", 0.1),
    ("ControllerTiming", "LatencyWorst"): ("us", 0.1),
}


@pytest.mark.parametrize("message,signal", sorted(PHYSICAL))
def test_physical_signals_have_factor_and_unit(message, signal):
    unit, factor = PHYSICAL[(message, signal)]
    s = DB.get_message_by_name(message).get_signal_by_name(signal)
    assert s.unit == unit and s.scale == pytest.approx(factor, rel=1e-12) and s.offset == 0


def test_no_physical_signal_left_in_raw_servo_units():
    assert not [f"{m.name}.{s.name}" for m in DB.messages for s in m.signals if s.unit == "cu"]


def test_target_position_in_mm_and_raw_in_the_codec():
    codec = Codec(DB)
    cu = 786432                      # 60 mm of slider travel: 6 motor revolutions of the 10 mm lead
    frame = codec.encode("ServoCommand", dict(CommandCRC=0, CommandAlive=0, Enable=1, QuickStop=0,
                                              CrankCountEcho=0, TargetPosition=cu))
    assert codec.decode(0x020, frame)[1]["TargetPosition"] == cu                  # raw by default
    assert DB.decode_message(0x020, frame)["TargetPosition"] == pytest.approx(
        cu_to_mm(cu, M.servo_command.units_per_motor_rev, M.ballscrew.lead_mm), abs=1e-12)
    p = codec.packer("ServoCommand")
    assert p.unpack(frame)[p.index["TargetPosition"]] == cu
    # the whole int32 range stays encodable (the DBC range is the scaled int32 range)
    for v in (-(1 << 31), (1 << 31) - 1):
        codec.encode("ServoCommand", dict(CommandCRC=0, CommandAlive=0, Enable=1, QuickStop=0,
                                          CrankCountEcho=0, TargetPosition=v))
