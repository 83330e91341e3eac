"""press faults: the table fits 100 columns (long cells wrap in their column); --wide keeps one line a row."""

from __future__ import annotations

from rig.fault_scenarios.common import Result
from rig.fault_table import TABLE_COLUMNS, format_table

ROWS = [
    Result(name="linear_encoder_loss", injected="linear encoder silent for 40 ms (EncoderFault set, count frozen)",
           mode="separate processes", latency_pulses=3, latency_ms=0.9,
           outcome="safe state: retract, faults sensor_plausibility, encoder_jump latched, crank stopped",
           invariant=True, checks={"detected": True}),
    Result(name="drops", injected="SensorFrame dropped with probability 0.02", mode="lockstep", latency_pulses=None,
           latency_ms=None, outcome="tolerated", invariant=True, checks={"detected": False}),
]


def test_default_table_fits_100_columns_and_keeps_every_word():
    text = format_table(ROWS)
    lines = text.splitlines()
    assert max(len(x) for x in lines) <= TABLE_COLUMNS, max(len(x) for x in lines)
    words = " ".join(lines[2:]).split()
    for r in ROWS:
        for w in (r.injected + " " + r.outcome).split():
            assert w in words, w
    assert "FAIL" in text and "pass" in text


def test_wide_table_has_one_line_per_scenario():
    lines = format_table(ROWS, width=None).splitlines()
    assert len(lines) == 2 + len(ROWS) and max(len(x) for x in lines) > TABLE_COLUMNS
