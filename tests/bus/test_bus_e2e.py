"""E2E protection: CRC check values, exhaustive 1-/2-bit flips, counter logic, state machine."""

from __future__ import annotations

import itertools

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from bus import e2e
from bus.codec import Codec
from bus.dbc import e2e_data_id, load_database, protected_messages
from bus.e2e import (CRC8_H2F, CRC8_P01, CRC8_SAE_J1850, CRC_ERROR, NO_NEW_DATA, OK, OK_SOME_LOST, REPEATED,
                     WRONG_SEQUENCE, Checker, Crc8, E2EState, E2EStatus, Protector, StateMachine, checker_for,
                     frame_crc_function, protector_for)
from tests.helpers import examples

DB = load_database()
PROTECTED = [m.name for m in protected_messages(DB)]


def bitwise_crc8(data: bytes, poly: int, init: int, xorout: int) -> int:
    """Reference CRC, bit at a time (independent of the table code)."""
    r = init
    for byte in data:
        for i in range(7, -1, -1):
            bit = (byte >> i) & 1
            top = (r >> 7) & 1
            r = (r << 1) & 0xFF
            if top ^ bit:
                r ^= poly
    return r ^ xorout


def test_protected_message_set_is_the_documented_one():
    assert sorted(PROTECTED) == sorted(
        ["SensorFrame", "ServoCommand", "OperatorCommand", "ControllerStatus", "ServoStatus",
         "ControllerParameter", "ControllerParameterAck", "ServoPosition"])
    ids = [e2e_data_id(DB.get_message_by_name(n)) for n in PROTECTED]
    assert len(set(ids)) == len(ids), "E2E data ids must be unique"


@pytest.mark.parametrize("name", PROTECTED)
def test_dbc_layout_matches_the_protection_layout(name):
    """Byte 0 is an 8-bit CRC signal, the low nibble of byte 1 a 0..14 counter."""
    msg = DB.get_message_by_name(name)
    by_start = {(s.start, s.length, s.byte_order): s for s in msg.signals}
    crc = by_start[(0, 8, "little_endian")]
    alive = by_start[(8, 4, "little_endian")]
    assert not crc.is_signed and not alive.is_signed
    assert alive.maximum == 14


@pytest.mark.parametrize("crc,check", [(CRC8_SAE_J1850, 0x4B), (CRC8_H2F, 0xDF), (CRC8_P01, 0x37)])
def test_crc_check_values(crc, check):
    assert crc(b"123456789") == check
    assert bitwise_crc8(b"123456789", crc.poly, crc.init, crc.xorout) == check


@settings(max_examples=examples(300), deadline=None)
@given(data=st.binary(max_size=70))
def test_table_crc_equals_bitwise(data):
    for crc in (CRC8_SAE_J1850, CRC8_H2F, CRC8_P01):
        assert crc(data) == bitwise_crc8(data, crc.poly, crc.init, crc.xorout)


@settings(max_examples=examples(300), deadline=None)
@given(data_id=st.integers(0, 0xFFFF), frame=st.binary(min_size=2, max_size=64))
def test_frame_crc_is_crc_of_id_then_bytes_1_on(data_id, frame):
    f = frame_crc_function(data_id, len(frame))
    expect = bitwise_crc8(bytes([data_id & 0xFF, data_id >> 8]) + frame[1:], 0x1D, 0xFF, 0xFF)
    assert f(frame) == expect
    g = frame_crc_function(data_id, len(frame), CRC8_H2F)
    assert g(frame) == bitwise_crc8(bytes([data_id & 0xFF, data_id >> 8]) + frame[1:], 0x2F, 0xFF, 0xFF)


def test_protector_counter_sequence_and_crc():
    p = Protector(0x0101, 8, counter=12)
    seen = []
    for _ in range(20):
        f = p.protect(bytearray(b"\x00\xf0\x01\x02\x03\x04\x05\x06"))
        seen.append(f[1] & 0xF)
        assert f[1] & 0xF0 == 0xF0, "high nibble of byte 1 is payload and must survive"
        assert f[0] == bitwise_crc8(b"\x01\x01" + bytes(f[1:]), 0x1D, 0xFF, 0xFF)
    assert seen == [12, 13, 14] + list(range(15)) + [0, 1]
    assert 15 not in seen
    with pytest.raises(ValueError, match="8 bytes"):
        p.protect(bytearray(7))
    with pytest.raises(ValueError, match="0 .. 14"):
        Protector(1, 8, counter=15)


def _frames(name, n, start=0):
    """n consecutive protected frames of a DBC message with varying payload."""
    codec = Codec(DB)
    pk = codec.packer(name)
    prot = protector_for(DB, name, counter=start)
    out = []
    for k in range(n):
        payload = bytearray(pk.pack(*([0] * len(pk.signals))))
        for i in range(2, pk.length):
            payload[i] = (k * 37 + i * 11) & 0xFF
        payload[1] |= (k * 16) & 0xF0
        out.append(bytes(prot.protect(payload)))
    return out


@pytest.mark.parametrize("name", PROTECTED)
def test_every_1_and_2_bit_flip_is_a_crc_error(name):
    frames = _frames(name, 3)
    for frame in frames:
        chk = checker_for(DB, name)
        assert chk.check(frames[0]) is OK  # prime the checker
        nbits = 8 * len(frame)
        flips = 0
        for k in (1, 2):
            for bits in itertools.combinations(range(nbits), k):
                b = bytearray(frame)
                for x in bits:
                    b[x // 8] ^= 1 << (x % 8)
                last = chk.last
                assert chk.check(b) is CRC_ERROR, (name, bits)
                assert chk.last == last  # a bad frame does not move the reference
                flips += 1
        assert flips == nbits + nbits * (nbits - 1) // 2


def test_a_frame_of_one_message_does_not_pass_as_another():
    sensor = _frames("SensorFrame", 1)[0]
    chk = checker_for(DB, "ServoCommand")
    assert chk.check(sensor) is CRC_ERROR


def test_counter_statuses():
    frames = _frames("SensorFrame", 40)
    chk = checker_for(DB, "SensorFrame", max_delta_counter=3)
    assert chk.check(frames[0]) is OK
    assert chk.check(frames[1]) is OK
    assert chk.check(frames[1]) is REPEATED
    assert chk.check(frames[3]) is OK_SOME_LOST and chk.lost == 1
    assert chk.check(frames[6]) is OK_SOME_LOST and chk.lost == 3
    assert chk.check(frames[10]) is WRONG_SEQUENCE  # delta 4 > 3: resync
    assert chk.check(frames[11]) is OK
    # wrap 14 -> 0 is a step of one
    assert [f[1] & 0xF for f in frames[13:16]] == [13, 14, 0]
    assert chk.check(frames[13]) is OK_SOME_LOST  # 11 -> 13
    assert chk.check(frames[14]) is OK and chk.check(frames[15]) is OK
    # NO_NEW_DATA widens the tolerated jump by one per missed period (AUTOSAR P1)
    assert chk.check(None) is NO_NEW_DATA
    assert chk.check(None) is NO_NEW_DATA
    assert chk.check(frames[20]) is OK_SOME_LOST  # delta 5 <= 3 + 2
    assert chk.counts[OK_SOME_LOST] == 4 and chk.counts[WRONG_SEQUENCE] == 1 and chk.counts[REPEATED] == 1


def test_no_new_data_widening_exact():
    frames = _frames("ServoCommand", 20)
    chk = checker_for(DB, "ServoCommand", max_delta_counter=2)
    chk.check(frames[0])
    assert chk.check(frames[4]) is WRONG_SEQUENCE  # delta 4 > 2
    chk.check(None)
    chk.check(None)
    assert chk.check(frames[8]) is OK_SOME_LOST  # delta 4 <= 2 + 2
    chk.check(None)
    assert chk.check(frames[12]) is WRONG_SEQUENCE  # delta 4 > 2 + 1


def test_counter_15_with_good_crc_is_wrong_sequence_and_ignored():
    did = e2e_data_id(DB.get_message_by_name("SensorFrame"))
    f = bytearray(8)
    f[1] = 0x0F
    f[0] = frame_crc_function(did, 8)(f)
    chk = checker_for(DB, "SensorFrame")
    frames = _frames("SensorFrame", 3)
    chk.check(frames[0])
    assert chk.check(bytes(f)) is WRONG_SEQUENCE
    assert chk.last == 0
    assert chk.check(frames[1]) is OK


def test_wrong_length_is_a_crc_error():
    chk = checker_for(DB, "SensorFrame")
    f = _frames("SensorFrame", 1)[0]
    assert chk.check(f[:7]) is CRC_ERROR
    assert chk.check(f + b"\x00") is CRC_ERROR


def test_statuses_are_plain_ints():
    assert [int(s) for s in E2EStatus] == [0, 1, 2, 3, 4, 5]
    assert OK == 0 and CRC_ERROR == 5 and OK_SOME_LOST <= 1 < REPEATED
    assert isinstance(NO_NEW_DATA, int)
    table = [10, 11, 12, 13, 14, 15]
    assert table[WRONG_SEQUENCE] == 14  # usable as an index in integer-only code
    assert e2e.OK is E2EStatus.OK


def test_state_machine_valid_after_n_invalid_after_m_in_window():
    sm = StateMachine(n_valid=3, m_errors=2, window=4)
    assert sm.update(NO_NEW_DATA) is E2EState.NODATA  # nothing seen yet
    assert sm.update(OK) is E2EState.INIT
    assert sm.update(OK_SOME_LOST) is E2EState.INIT
    assert sm.update(OK) is E2EState.VALID  # 3 good in a row
    assert sm.update(CRC_ERROR) is E2EState.VALID  # 1 error in window < 2
    assert sm.update(OK) is E2EState.VALID
    assert sm.update(REPEATED) is E2EState.INVALID  # 2 errors in last 4
    for _ in range(3):
        sm.update(OK)
    # 3 good in a row, but the window (REPEATED, OK, OK, OK) still has 1 error < 2 -> VALID
    assert sm.state is E2EState.VALID
    sm2 = StateMachine(n_valid=2, m_errors=2, window=6)
    for s in (OK, CRC_ERROR, WRONG_SEQUENCE):
        sm2.update(s)
    assert sm2.state is E2EState.INVALID
    assert sm2.update(OK) is E2EState.INVALID
    assert sm2.update(OK) is E2EState.INVALID  # 2 good in a row but 2 errors still in window of 6
    sm2.update(OK)
    assert sm2.update(OK) is E2EState.INVALID  # window: E W O O O O -> still 2 errors
    assert sm2.update(OK) is E2EState.VALID  # window: W O O O O O -> 1 error
    assert sm2.errors_in_window == 1


def test_state_machine_errors_outside_the_window_are_forgotten():
    sm = StateMachine(n_valid=1, m_errors=3, window=5)
    seq = [OK, CRC_ERROR, OK, OK, CRC_ERROR, OK, OK, OK, CRC_ERROR]
    states = [sm.update(s) for s in seq]
    assert E2EState.INVALID not in states  # never 3 errors within 5


def test_state_machine_parameter_errors():
    with pytest.raises(ValueError, match="window"):
        StateMachine(window=0)
    with pytest.raises(ValueError, match="m_errors"):
        StateMachine(m_errors=5, window=4)
    with pytest.raises(ValueError, match="max_delta_counter"):
        Checker(1, 8, max_delta_counter=15)


def test_checker_state_follows_the_stream():
    frames = _frames("ServoStatus", 10)
    chk = checker_for(DB, "ServoStatus", n_valid=3, m_errors=2, window=5)
    assert chk.state is E2EState.NODATA
    for f in frames[:3]:
        chk.check(f)
    assert chk.state is E2EState.VALID
    chk.check(None)
    chk.check(b"\x00" * 8)
    assert chk.state is E2EState.INVALID


def test_unprotected_message_is_refused():
    with pytest.raises(ValueError, match="not protected"):
        checker_for(DB, "AmplifierHeartbeat")
    with pytest.raises(ValueError, match="not protected"):
        protector_for(DB, "ControllerTiming")


def test_crc_repr_and_custom_crc():
    c = Crc8(0x07, 0x00, 0x00, "CRC-8/SMBUS")
    assert c(b"123456789") == 0xF4  # catalogued check value of CRC-8/SMBUS
    assert "SMBUS" in repr(c)


def _frame_stream(ops):
    """Frames from (kind, arg) ops: a good frame with counter arg, a corrupted
    one, a wrong-length one, or a missed reception (None)."""
    prot = protector_for(DB, "SensorFrame")
    out = []
    for kind, arg in ops:
        if kind == "none":
            out.append(None)
            continue
        b = bytearray(8)
        b[1] = arg & 0xF
        b[2:] = bytes([arg * 7 & 0xFF] * 6)
        b[0] = prot._crc(b)
        if kind == "crc":
            b[4] ^= 0x10
        elif kind == "short":
            b = b[:7]
        out.append(bytes(b))
    return out


@settings(max_examples=examples(300), deadline=None)
@given(ops=st.lists(st.tuples(st.sampled_from(["good", "good", "good", "crc", "short", "none"]),
                              st.integers(0, 15)), max_size=60),
       run=st.lists(st.integers(0, 15), max_size=30), max_delta=st.integers(1, 14))
def test_lean_checker_gives_the_checkers_statuses(ops, run, max_delta):
    # mostly in-sequence counters (the lean fast path) mixed with arbitrary ones
    seq = [("good", c % 15) for c in range(run[0] if run else 0, (run[0] if run else 0) + len(run))]
    frames = _frame_stream(seq + ops + seq)
    full = checker_for(DB, "SensorFrame", max_delta_counter=max_delta)
    lean = e2e.lean_checker_for(DB, "SensorFrame", max_delta_counter=max_delta)
    for f in frames:
        want, got = full.check(f), lean.check(f)
        assert type(got) is int and got == int(want)
        assert (lean.last, lean.no_new, lean.lost) == (full.last, full.no_new, full.lost)
    assert lean.counts == full.counts
    assert not hasattr(lean, "state")


@settings(max_examples=examples(200), deadline=None)
@given(ops=st.lists(st.tuples(st.sampled_from(["good", "good", "good", "crc", "none"]), st.integers(0, 15)),
                    max_size=60),
       refuse=st.lists(st.booleans(), min_size=60, max_size=60))
def test_lean_checker_restore_is_the_checkers_rollback(ops, refuse):
    # a consumer that refuses a checked frame puts the sequence back (the
    # plant: a target outside the stroke); the full checker by its attributes
    frames = _frame_stream(ops)
    full = checker_for(DB, "SensorFrame")
    lean = e2e.lean_checker_for(DB, "SensorFrame")
    for f, no in zip(frames, refuse):
        state = (full.last, full.no_new)
        assert (lean.last, lean.no_new) == state
        want, got = full.check(f), lean.check(f)
        assert got == int(want)
        if no and got <= e2e.OK_SOME_LOST:
            full.last, full.no_new = state
            lean.restore(*state)
