"""firmware/pil.py's arithmetic and parsing, without a target build: the
budget at 168 MHz, the SysTick calibration, the deepest stack path over a
-fcallgraph-info graph (and its refusals), and press timing's budget lines."""

from __future__ import annotations

import pytest

from firmware import pil
from rig.timing import format_budget


def test_budget_against_the_periods():
    b = pil.budget(1680, rpms=(20, 60), pulses_per_rev=10_000)
    assert b["us_at_168MHz"] == pytest.approx(10.0)
    assert b["period_us_20rpm"] == pytest.approx(300.0) and b["period_us_60rpm"] == pytest.approx(100.0)
    assert b["share_20rpm"] == pytest.approx(10 / 300) and b["share_60rpm"] == pytest.approx(0.1)


def test_insn_stats_calibrated_by_the_known_loops():
    # 1.6 ticks per instruction (-icount shift=6, 25 MHz SysTick), 3 ticks of measurement overhead
    cal = (3, 3 + 3200, 3 + 6400)
    rows = [(1, 1, b"", (), 3 + 1600), (1, 1, b"", (), 3 + 800), (1, 0, b"", (), 99999), (2, 0, b"", (), 7)]
    t = pil.insn_stats(rows, cal)
    assert t["ticks_per_insn"] == pytest.approx(1.6)
    assert (t["calls"], t["max"], t["min"]) == (2, pytest.approx(1000), pytest.approx(500))


def _ci(tmp_path, text):
    (tmp_path / "a.ci").write_text(text)
    return tmp_path


NODE = 'node: {{ title: "{0}" label: "{0}\\nf.c:1:1\\n{1} bytes ({2})" }}\n'
EDGE = 'edge: {{ sourcename: "{0}" targetname: "{1}" label: "f.c:2:3" }}\n'
ENTRIES = ("fw_on_sensor_frame", "fw_safe_command", "fw_sup_poll", "fw_sup_on_operator", "fw_stage", "fw_init")


def test_stack_is_the_deepest_path(tmp_path):
    text = "".join(NODE.format(e, 8, "static") for e in ENTRIES[1:])
    text += NODE.format("fw_on_sensor_frame", 40, "static") + NODE.format("pid", 100, "static")
    text += NODE.format("crc", 16, "dynamic,bounded") + NODE.format("tiny", 4, "static")
    text += EDGE.format("fw_on_sensor_frame", "pid") + EDGE.format("fw_on_sensor_frame", "tiny")
    text += EDGE.format("tiny", "crc") + EDGE.format("pid", "memset")
    st = pil.stack(_ci(tmp_path, text))
    assert st["fw_on_sensor_frame"] == {"bytes": 140, "path": ["fw_on_sensor_frame", "pid", "memset"]}
    assert st["unknown_frames"] == ["memset"]


@pytest.mark.parametrize("kind", ["recursion", "unbounded"])
def test_stack_refuses_what_has_no_bound(tmp_path, kind):
    text = "".join(NODE.format(e, 8, "static") for e in ENTRIES[1:])
    if kind == "recursion":
        text += NODE.format("fw_on_sensor_frame", 8, "static") + EDGE.format("fw_on_sensor_frame", "fw_on_sensor_frame")
    else:
        text += NODE.format("fw_on_sensor_frame", 8, "dynamic")
    with pytest.raises(SystemExit):
        pil.stack(_ci(tmp_path, text))


def test_timing_budget_lines():
    t = {"calls": 10, "median": 581.0, "max": 779.0, "bit_exact": True}
    doc = {"insns": t, "worst": pil.budget(779, (20, 60)), "median": pil.budget(581, (20, 60))}
    lines = format_budget(doc, (20, 60))
    assert "worst 779 = 4.64 us" in lines[0] and "bit-exact" in lines[0]
    assert lines[2].split() == ["20", "300.0", "1.15%", "1.55%"]
    assert lines[3].split() == ["60", "100.0", "3.46%", "4.64%"]
    assert "not measured (qemu-system-arm missing" in format_budget({"skipped": "qemu-system-arm missing"}, (20,))[0]
