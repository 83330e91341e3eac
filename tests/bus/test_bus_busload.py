"""Bus-load analysis against hand computations.

The figures below were worked out by hand (in bit times, then converted),
following the steps in bus/busload.py's docstring; the code must reproduce
them exactly (Fractions, no tolerance).
"""

from __future__ import annotations

from fractions import Fraction

import pytest

from bus.busload import (BusloadError, DeadlineError, FrameSpec, analyse, analyse_database, check_loop_deadlines,
                         divider_table, format_analysis, format_divider_table, frame_bits, message_set)
from bus.dbc import load_database

DB = load_database()
US = Fraction(1, 1_000_000)
MS = Fraction(1, 1000)


def spec(name, fid, n, period, kind="Cyclic", deadline=None):
    return FrameSpec(name, fid, False, n, kind, period, period if deadline is None else deadline)


def test_frame_bits_formula():
    # 8n + 47 + floor((34 + 8n - 1) / 4), docs/press-model.md "CAN facts"
    assert [frame_bits(n) for n in range(9)] == [55, 65, 75, 85, 95, 105, 115, 125, 135]
    assert frame_bits(8, extended=True) == 160
    assert frame_bits(0, extended=True) == 80
    with pytest.raises(BusloadError):
        frame_bits(9)


def test_four_message_set_by_hand():
    """500 kbit/s (tau = 2 us).  C in bits: A 135, B 95, C 75, D 65.

    T in bits: A 500, B 1000, C 2500, D 5000.
    A: B=95, busy 230 (Q=1), w=95, R=95+135=230 bits = 460 us
    B: B=75, busy 75+135+95=305 (Q=1), w=75+135=210, R=210+95=305 bits = 610 us
    C: B=65, busy 370 (Q=1), w=65+135+95=295, R=295+75=370 bits = 740 us
    D: B=0,  busy 370 (Q=1), w=135+95+75=305, R=305+65=370 bits = 740 us
    U = 135/500 + 95/1000 + 75/2500 + 65/5000 = 0.408
    """
    specs = [
        spec("D", 0x40, 1, 10 * MS),
        spec("B", 0x20, 4, 2 * MS),
        spec("A", 0x10, 8, 1 * MS),
        spec("C", 0x30, 2, 5 * MS),
    ]
    a = analyse(specs, 500_000)
    got = {f.spec.name: f for f in a.frames}
    assert [f.spec.name for f in a.frames] == ["A", "B", "C", "D"]  # priority order
    assert {n: f.bits for n, f in got.items()} == {"A": 135, "B": 95, "C": 75, "D": 65}
    assert {n: f.c_s for n, f in got.items()} == {"A": 270 * US, "B": 190 * US, "C": 150 * US, "D": 130 * US}
    assert {n: f.blocking_s for n, f in got.items()} == {"A": 190 * US, "B": 150 * US, "C": 130 * US, "D": 0}
    assert {n: f.response_s for n, f in got.items()} == {"A": 460 * US, "B": 610 * US, "C": 740 * US,
                                                         "D": 740 * US}
    assert all(f.instances == 1 for f in a.frames)
    assert a.utilisation == pytest.approx(0.408, abs=1e-12)
    assert got["A"].share == pytest.approx(0.27) and got["A"].rate_hz == pytest.approx(1000.0)
    assert not a.warnings


def test_davis_2007_second_instance_case():
    """Three 8-byte frames at 135 kbit/s (C = 1 ms each), T = 2.5, 3.5, 3.5 ms.

    Tindell's original test gives R_C = 3 ms; the busy period of C is 7 ms,
    Q = 2, and the second instance has w(1) = 1 + 3 + 2 = 6 ms, so
    R_C = 6 - 3.5 + 1 = 3.5 ms (Davis et al. 2007).  B: busy 5 ms, Q = 2,
    R(0) = 3 ms, R(1) = 1.5 ms -> 3 ms.  A: B = 1 ms, R = 2 ms.
    """
    specs = [spec("A", 1, 8, Fraction(25, 10) * MS), spec("B", 2, 8, Fraction(35, 10) * MS),
             spec("C", 3, 8, Fraction(35, 10) * MS)]
    a = analyse(specs, 135_000)
    r = {f.spec.name: f.response_s for f in a.frames}
    q = {f.spec.name: f.instances for f in a.frames}
    assert r == {"A": 2 * MS, "B": 3 * MS, "C": Fraction(35, 10) * MS}
    assert q == {"A": 1, "B": 2, "C": 2}
    assert all(f.meets_deadline for f in a.frames)  # C lands exactly on its deadline
    tight = [spec("A", 1, 8, Fraction(25, 10) * MS), spec("B", 2, 8, Fraction(35, 10) * MS),
             spec("C", 3, 8, Fraction(35, 10) * MS, deadline=Fraction(34, 10) * MS)]
    assert not analyse(tight, 135_000).frames[2].meets_deadline


def test_overload_is_unbounded():
    specs = [spec("A", 1, 8, 200 * US), spec("B", 2, 8, 200 * US)]
    a = analyse(specs, 1_000_000)  # U = 1.35
    assert a.frames[0].response_s is not None
    assert a.frames[1].response_s is None and not a.frames[1].meets_deadline
    assert any("exceeds its deadline" in w for w in a.warnings)


def test_press_dbc_at_20_rpm_by_hand():
    """Tp = 60 / (20 * 10000) = 300 us; 1 Mbit/s (tau = 1 us).

    SensorFrame: B = 135, R = 135 + 135 = 270 us.
    ServoCommand: B = 135; busy t = 135 + 270 ceil(t/300) -> 1485 us, Q = 5;
    w(0) = 135 + 135 = 270, R(0) = 405; R(1..4) = 375, 345, 315, 285 -> 405 us > 300 us.
    U = 2*135/300 + 95/20000 + 3*135/10000 + 135/100000 + 3*65/100000
        + 135/100000 + 135/50000 (ControllerParameter, 100 ms; its Ack, 50 ms) = 0.9526.
    Chain (ISR 0): command queued at 270 us, next sensor at 300 us, w = 135 + 135,
    ends at 270 + 270 + 135 = 675 us; at N = 2 the next sensor is at 600 us: 270 + 135 + 135 = 540 us.
    """
    a = analyse_database(DB, bitrate=1_000_000, crank_speed_rpm=20, pulses_per_rev=10_000, divider=1)
    f = {x.spec.name: x for x in a.frames}
    assert f["SensorFrame"].spec.period_s == 300 * US and f["SensorFrame"].spec.deadline_s == 300 * US
    assert f["SensorFrame"].response_s == 270 * US
    assert f["ServoCommand"].response_s == 405 * US and f["ServoCommand"].instances == 5
    assert f["OperatorCommand"].spec.period_s == 20 * MS  # GenMsgDelayTime
    assert a.utilisation == pytest.approx(0.9526, abs=1e-12)
    assert [x.spec.name for x in a.loop_misses] == ["ServoCommand"]
    assert a.loop_chain_s == 675 * US
    assert any("utilisation 95.3 %" in w for w in a.warnings)
    with pytest.raises(DeadlineError, match=r"ServoCommand worst-case response 405.0 us > deadline 300.0 us"):
        check_loop_deadlines(a)

    a2 = analyse_database(DB, bitrate=1_000_000, crank_speed_rpm=20, pulses_per_rev=10_000, divider=2)
    assert a2.loop_ok and a2.loop_chain_s == 540 * US
    check_loop_deadlines(a2)
    assert a2.utilisation == pytest.approx(0.9526 - 0.45, abs=1e-12)
    a3 = analyse_database(DB, bitrate=1_000_000, crank_speed_rpm=20, pulses_per_rev=10_000, divider=2, isr_us=70)
    assert a3.loop_chain_s == 610 * US and any("loop chain" in w for w in a3.warnings)


def test_message_set_rates_from_the_dbc():
    specs = {s.name: s for s in message_set(DB, crank_speed_rpm=10, pulses_per_rev=10_000, divider=3)}
    assert specs["SensorFrame"].period_s == 3 * 600 * US and specs["SensorFrame"].loop
    assert specs["ServoCommand"].deadline_s == 1800 * US
    assert specs["ControllerStatus"].period_s == 10 * MS and not specs["ControllerStatus"].loop
    assert specs["ControllerHeartbeat"].period_s == 100 * MS
    with pytest.raises(BusloadError, match="unknown message"):
        message_set(DB, crank_speed_rpm=20, pulses_per_rev=10_000, jitter_us={"Nope": 1})
    with pytest.raises(BusloadError, match="divider"):
        message_set(DB, crank_speed_rpm=20, pulses_per_rev=10_000, divider=0)


def test_jitter_enters_the_response_time():
    base = analyse_database(DB, bitrate=1_000_000, crank_speed_rpm=20, pulses_per_rev=10_000, divider=2)
    jit = analyse_database(DB, bitrate=1_000_000, crank_speed_rpm=20, pulses_per_rev=10_000, divider=2,
                           jitter_us={"ServoCommand": 50})
    r0 = {f.spec.name: f.response_s for f in base.frames}
    r1 = {f.spec.name: f.response_s for f in jit.frames}
    assert r1["ServoCommand"] == r0["ServoCommand"] + 50 * US  # R = J + w + C
    assert r1["SensorFrame"] == r0["SensorFrame"]


def test_divider_table_and_formatting():
    rows = divider_table(DB, [1, 2, 3], bitrate=1_000_000, crank_speed_rpm=20, pulses_per_rev=10_000)
    assert [r.loop_ok for r in rows] == [False, True, True]
    text = format_divider_table(rows, selected=1)
    assert "MISS: loop deadline <" in text and text.count("\n") == 5
    out = format_analysis(rows[0])
    assert "SensorFrame" in out and "405.0" in out and "total utilisation 95.26 %" in out


def test_duplicate_identifiers_are_refused():
    with pytest.raises(BusloadError, match="share an identifier"):
        analyse([spec("A", 1, 8, MS), spec("B", 1, 8, MS)], 500_000)


def test_press_busload_cli_refuses_n1_and_accepts_n2(capsys):
    from rig.cli import main

    assert main(["busload", "--pulses-per-rev", "10000"]) == 2
    out, err = capsys.readouterr()
    assert "ServoCommand" in out and "Control divider table" in out
    assert "cannot meet their deadline" in err and "N=2" in err and "utilisation 95.3 %" in err
    assert main(["busload", "-N", "2", "--dividers", "1-3", "--pulses-per-rev", "10000"]) == 0
    out, err = capsys.readouterr()
    assert "ok <" in out and "error" not in err
    with pytest.raises(SystemExit) as exit_:       # refused by the option's type, before any analysis
        main(["busload", "--rpm", "0", "--pulses-per-rev", "10000"])
    assert exit_.value.code == 2
    err = capsys.readouterr().err
    assert "argument --rpm: 0 is out of range (allowed a number above 0 r/min)" in err and len(err.splitlines()) == 1
