"""Golden trace: recorded sensor frames through the ISR give exactly the
recorded command frames and telemetry (tests/fixtures/firmware/).

Regenerating the fixture is deliberate: `press firmware-golden --write`."""

import csv
import io

from firmware import golden
from firmware import telemetry as T


def test_trace_is_bit_for_bit_identical():
    diffs = golden.compare()
    assert not diffs, "golden trace differs:\n" + "\n".join(diffs)


def test_trace_is_reproducible_in_process():
    assert golden.generate() == golden.generate()


def _rows():
    text = golden.TRACE.read_text()
    body = "\n".join(l for l in text.splitlines() if not l.startswith("#"))
    return list(csv.DictReader(io.StringIO(body)))


def test_fixture_covers_the_behaviour_it_guards():
    rows = _rows()
    states = {int(r["state"]) & 0xF for r in rows}
    assert states == {0, 1, 2, 3}
    assert {int(r["e2e"]) for r in rows} >= {0, 1, 2, 5}          # OK, lost, repeated, CRC error
    assert {int(r["state"]) >> 8 for r in rows} == {0, 1}          # both gain segments
    assert {(int(r["state"]) >> 4) & 0xF for r in rows} >= {3, 4}   # a mode change applied
    flags = 0
    for r in rows:
        flags |= int(r["flags"])
    for bit in (0, 1, 4, 5, 6, 9, 10):    # integral, held, saturated, loop, slider rate, used, enable
        assert flags & (1 << bit), T.FLAG_BITS[bit]
    assert any(int(r["faults"]) for r in rows)
    # every frame was answered with its own crank count
    for r in rows:
        sensor, command = bytes.fromhex(r["sensor_hex"]), bytes.fromhex(r["command_hex"])
        assert (int.from_bytes(sensor[2:4], "little") & 0x3FFF) == (int.from_bytes(command[2:4], "little") & 0x3FFF)
