"""bus.codec equals cantools bit for bit, for every message, both directions.

The reference is cantools' own encode/decode of the same database
(``scaling=False`` for raw values).  Besides config/press.dbc the generator
is exercised on a synthetic database with Motorola (big-endian) signals,
mixed byte orders, odd frame lengths, a CAN FD length, 1- and 64-bit
signals and an empty message, so the code paths the project DBC does not
use yet are proven too.
"""

from __future__ import annotations

import cantools
import pytest
from cantools.database.errors import EncodeError
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from bus.codec import Codec, CodecError, EncodeRangeError
from bus.dbc import DEFAULT_DBC, load_database
from tests.helpers import examples

SYNTHETIC_DBC = """VERSION ""
NS_ :
BS_:
BU_: A B

BO_ 256 Motorola: 8 A
 SG_ BigU12 : 7|12@0+ (1,0) [0|4095] "" B
 SG_ BigS13 : 11|13@0- (0.5,-3) [-2051|2044.5] "V" B
 SG_ BigS1 : 30|1@0- (1,0) [-1|0] "" B
 SG_ BigU30 : 29|30@0+ (1,0) [0|1073741823] "" B

BO_ 257 Mixed: 8 A
 SG_ LittleS7 : 0|7@1- (1,0) [-64|63] "" B
 SG_ BigU16 : 23|16@0+ (2,100) [100|131170] "" B
 SG_ LittleU9 : 40|9@1+ (1,0) [0|511] "" B
 SG_ BigS5 : 63|5@0- (1,0) [-16|15] "" B

BO_ 258 Odd3: 3 A
 SG_ Across : 3|17@1- (0.25,1) [-16383|16385] "" B
 SG_ Top : 20|4@1+ (1,0) [0|15] "" B

BO_ 259 Full64: 8 A
 SG_ All : 0|64@1+ (1,0) [0|18446744073709551615] "" B

BO_ 260 Signed64: 8 A
 SG_ AllS : 7|64@0- (1,0) [-9223372036854775808|9223372036854775807] "" B

BO_ 261 Fd16: 16 A
 SG_ Head : 0|12@1+ (1,0) [0|4095] "" B
 SG_ Wide : 60|48@1- (1,0) [-140737488355328|140737488355327] "" B
 SG_ TailBig : 119|8@0+ (1,0) [0|255] "" B

BO_ 262 Single: 1 A
 SG_ One : 3|1@1+ (1,0) [0|1] "" B

BO_ 263 Empty: 2 A

VAL_ 257 BigS5 -16 "Low" 15 "High" ;
"""

PRESS = load_database()
SYNTH = cantools.database.load_string(SYNTHETIC_DBC, database_format="dbc", strict=True)
CODECS = {"press": Codec(PRESS), "synthetic": Codec(SYNTH)}
DBS = {"press": PRESS, "synthetic": SYNTH}
CASES = [(k, m.name) for k, db in DBS.items() for m in db.messages]

HYP = settings(max_examples=examples(300), deadline=None, suppress_health_check=[HealthCheck.too_slow])


def _raw_range(sig):
    """The raw integers cantools' strict encode accepts for this signal."""
    if sig.is_signed:
        lo, hi = -(1 << (sig.length - 1)), (1 << (sig.length - 1)) - 1
    else:
        lo, hi = 0, (1 << sig.length) - 1
    conv = sig.conversion
    # Narrow to the DBC [min|max] using cantools' own scaled check.
    def ok(r):
        v = conv.raw_to_scaled(r, decode_choices=False)
        tol = abs(conv.scale) * 1e-6
        return (sig.minimum is None or v >= sig.minimum - tol) and (sig.maximum is None or v <= sig.maximum + tol)

    # Bisection on each side (ok() is monotone inside the bit range for scale > 0).
    a, b = lo, hi
    if not ok(a):
        x, y = a, b
        while y - x > 1:
            m = (x + y) // 2
            x, y = (x, m) if ok(m) else (m, y)
        a = y
    if not ok(b):
        x, y = a, b
        while y - x > 1:
            m = (x + y) // 2
            x, y = (m, y) if ok(m) else (x, m)
        b = x
    return a, b


def _values(msg):
    return st.fixed_dictionaries({s.name: st.integers(*_raw_range(s)) for s in msg.signals})


@pytest.mark.parametrize("dbname,name", CASES)
@HYP
@given(data=st.data())
def test_pack_equals_cantools_encode(dbname, name, data):
    db, codec = DBS[dbname], CODECS[dbname]
    msg = db.get_message_by_name(name)
    p = codec.packer(name)
    values = data.draw(_values(msg))
    ref = msg.encode(values, scaling=False, strict=True)
    raw = tuple(values[s] for s in p.signals)
    assert p.pack(*raw) == ref
    assert codec.encode(name, values) == ref
    assert p.unpack(ref) == raw


@pytest.mark.parametrize("dbname,name", CASES)
@HYP
@given(data=st.data())
def test_unpack_equals_cantools_decode(dbname, name, data):
    db, codec = DBS[dbname], CODECS[dbname]
    msg = db.get_message_by_name(name)
    p = codec.packer(name)
    frame = data.draw(st.binary(min_size=msg.length, max_size=msg.length))
    ref = msg.decode(frame, decode_choices=False, scaling=False)
    assert p.unpack(frame) == tuple(ref[s] for s in p.signals)
    assert p.unpack(bytearray(frame)) == p.unpack(memoryview(frame))
    assert codec.decode(msg.frame_id, frame) == (name, ref)
    for scaling in (False, True):
        for choices in (False, True):
            got = codec.decode(msg.frame_id, frame, scaling=scaling, decode_choices=choices)[1]
            want = msg.decode(frame, decode_choices=choices, scaling=scaling)
            assert got == want
            assert [type(got[k]) for k in got] == [type(want[k]) for k in want]
    # Re-encoding the decoded raw values gives the frame with unused bits cleared,
    # exactly as cantools does.
    assert p.pack(*p.unpack(frame)) == msg.encode(ref, scaling=False, strict=False)


@pytest.mark.parametrize("dbname,name", CASES)
@HYP
@given(data=st.data())
def test_scaled_encode_equals_cantools(dbname, name, data):
    db, codec = DBS[dbname], CODECS[dbname]
    msg = db.get_message_by_name(name)
    raw = data.draw(_values(msg))
    phys = {s.name: s.conversion.raw_to_scaled(raw[s.name], decode_choices=False) for s in msg.signals}
    assert codec.encode(name, phys, scaling=True) == msg.encode(phys, scaling=True, strict=True)


@pytest.mark.parametrize("dbname,name", CASES)
def test_range_boundaries_match_cantools(dbname, name):
    """At every signal's raw bounds both accept; one beyond, both refuse."""
    db, codec = DBS[dbname], CODECS[dbname]
    msg = db.get_message_by_name(name)
    base = {s.name: _raw_range(s)[0] for s in msg.signals}
    for s in msg.signals:
        lo, hi = _raw_range(s)
        for ok in (lo, hi):
            v = dict(base, **{s.name: ok})
            assert codec.encode(name, v) == msg.encode(v, scaling=False, strict=True)
        for bad in (lo - 1, hi + 1):
            v = dict(base, **{s.name: bad})
            if s.conversion.choices and bad in s.conversion.choices:
                continue
            with pytest.raises(EncodeRangeError, match=rf"{name}\.{s.name}"):
                codec.encode(name, v)
            bits_lo = -(1 << (s.length - 1)) if s.is_signed else 0
            bits_hi = (1 << (s.length - 1)) - 1 if s.is_signed else (1 << s.length) - 1
            if bits_lo <= bad <= bits_hi:  # cantools only range-checks what fits
                with pytest.raises(EncodeError):
                    msg.encode(v, scaling=False, strict=True)


def test_out_of_range_errors_are_clear():
    c = CODECS["press"]
    p = c.packer("ServoCommand")
    vals = dict.fromkeys(p.signals, 0)
    with pytest.raises(EncodeRangeError) as e:
        c.encode("ServoCommand", dict(vals, CommandAlive=15))
    assert "ServoCommand.CommandAlive" in str(e.value) and "0 .. 14" in str(e.value)
    with pytest.raises(EncodeRangeError, match=r"TargetPosition.*does not fit a signed 32-bit"):
        c.encode("ServoCommand", dict(vals, TargetPosition=1 << 31), strict=False)
    with pytest.raises(EncodeRangeError, match="must be an int"):
        c.encode("ServoCommand", dict(vals, TargetPosition=1.5))
    with pytest.raises(CodecError, match="missing Enable"):
        c.encode("ServoCommand", {k: 0 for k in p.signals if k != "Enable"})
    with pytest.raises(CodecError, match="unknown Bogus"):
        c.encode("ServoCommand", dict(vals, Bogus=1))
    with pytest.raises(CodecError, match="unknown message"):
        c.packer("NoSuchMessage")
    with pytest.raises(CodecError, match="unknown standard frame id 0x7FF"):
        c.decode(0x7FF, bytes(8))
    with pytest.raises(CodecError, match="expected 8 data bytes"):
        c.decode(0x010, bytes(7))
    with pytest.raises(ValueError, match="SensorFrame: expected 8 data bytes, got 7"):
        c.packer("SensorFrame").unpack(bytes(7))
    with pytest.raises(ValueError, match="Odd3: expected 3 data bytes, got 4"):
        CODECS["synthetic"].packer("Odd3").unpack(bytes(4))


def test_value_table_names_in_scaled_encode():
    c = CODECS["press"]
    vals = {"OperatorCRC": 0, "OperatorAlive": 0, "Command": "FaultReset", "Mode": "PID"}
    msg = PRESS.get_message_by_name("OperatorCommand")
    assert c.encode("OperatorCommand", vals, scaling=True) == msg.encode(vals, scaling=True)
    with pytest.raises(EncodeRangeError, match="value table"):
        c.encode("OperatorCommand", dict(vals, Command="Explode"), scaling=True)


def test_hot_path_masks_documented():
    """pack() truncates to the field width (two's complement) instead of raising."""
    p = CODECS["press"].packer("SensorFrame")
    i = p.index["SensorAlive"]
    raw = [0] * len(p.signals)
    raw[i] = 0x1F  # 5 bits into a 4-bit field
    masked = list(raw)
    masked[i] = 0xF
    assert p.pack(*raw) == p.pack(*masked)
    j = p.index["LinearCount"]
    raw = [0] * len(p.signals)
    raw[j] = -1 - (1 << 22)  # one beyond the signed 22-bit range, wraps to -1
    assert p.unpack(p.pack(*raw))[j] == -1


def test_packer_metadata_follows_the_dbc():
    c = CODECS["press"]
    for msg in PRESS.messages:
        p = c.packer(msg.name)
        assert (p.name, p.frame_id, p.length, p.is_extended) == (
            msg.name, msg.frame_id, msg.length, msg.is_extended_frame)
        assert p.signals == tuple(s.name for s in msg.signals)
        assert c.packer_for_id(msg.frame_id) is p
    sf = c.packer("SensorFrame")
    assert sf.signals == ("SensorCRC", "SensorAlive", "IndexSeen", "EncoderFault", "CrankCount", "RevCounter",
                          "LinearCount")
    assert "def unpack_" in sf.source and sf.frame_id == 0x010


def test_unsupported_features_are_refused_at_start_up():
    mux = cantools.database.load_string(
        'VERSION ""\nNS_ :\nBS_:\nBU_: A\nBO_ 1 M: 2 A\n SG_ Sel M : 0|8@1+ (1,0) [0|0] "" A\n'
        ' SG_ V m0 : 8|8@1+ (1,0) [0|0] "" A\n', database_format="dbc")
    with pytest.raises(CodecError, match="multiplexed"):
        Codec(mux)


def test_default_dbc_path_is_the_repository_file():
    assert DEFAULT_DBC.name == "press.dbc" and DEFAULT_DBC.parent.name == "config"
    assert DEFAULT_DBC.is_file()


def test_codecs_of_one_database_share_one_registered_source():
    """Every Codec registers its generated source with linecache (tracebacks
    show it); linecache never drops an entry, so a process that builds codecs
    again and again (a soak restarting its plant node, a fault injector per
    episode) must not add one per codec."""
    import linecache
    import traceback

    from bus.codec import Codec
    from bus.dbc import load_database

    db = load_database()
    Codec(db)
    before = {k for k in linecache.cache if k.startswith("<bus.codec generated")}
    codecs = [Codec(db) for _ in range(5)]
    after = {k for k in linecache.cache if k.startswith("<bus.codec generated")}
    assert after == before and len(after) >= 1
    # nor compile it again: the generated functions are pure and shared
    assert codecs[0].packer("SensorFrame").pack is codecs[-1].packer("SensorFrame").pack
    # and a traceback through the generated code still shows its line
    with pytest.raises(ValueError) as info:
        codecs[-1].packer("SensorFrame").unpack(b"\x00")
    text = "".join(traceback.format_exception(info.value))
    assert "bus.codec generated" in text and "raise _bad_length(" in text
