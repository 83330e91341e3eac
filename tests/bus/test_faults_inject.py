"""bus/inject/: every rule on a python-can bus, seeds, windows, counters, plans and their errors."""

from __future__ import annotations

import argparse
import json
import time
import uuid

import can
import pytest

from bus import e2e
from bus.busload import frame_bits
from bus.codec import Codec
from bus.dbc import load_database
from bus.inject import (FaultyBus, InjectPlan, Rule, add_inject_arguments, load_plan, parse_rule_arg, plan_from_args,
                        plan_from_data)
from core.schema import ConfigError

DB = load_database()
CODEC = Codec(DB)
SENSOR = CODEC.packer("SensorFrame")
COMMAND = CODEC.packer("ServoCommand")


class Clock:
    def __init__(self):
        self.t = 0.0

    def __call__(self):
        return self.t


def pair(rules, seed=1, clock=None, **kw):
    """(sender, FaultyBus around the receiver's bus, raw receiver on the same channel)."""
    ch = f"inj-{uuid.uuid4().hex}"
    a = can.Bus(interface="virtual", channel=ch)
    b = FaultyBus(can.Bus(interface="virtual", channel=ch), InjectPlan(rules=list(rules)), seed,
                  clock=clock or Clock(), db=DB, **kw)
    c = can.Bus(interface="virtual", channel=ch)
    return a, b, c


def close(*buses):
    for x in buses:
        x.shutdown()


def msg(fid, data):
    return can.Message(arbitration_id=fid, is_extended_id=False, data=bytes(data))


def sensor_frames(n, prot=None):
    prot = prot or e2e.protector_for(DB, "SensorFrame")
    return [msg(0x010, prot.seal(SENSOR.pack(0, 0, 0, 0, k, 0, -100 + k))) for k in range(n)]


def drain(bus):
    out = []
    while (m := bus.recv(0)) is not None:
        out.append(m)
    return out


def test_drop_is_seeded_counted_and_does_not_stop_a_drain():
    got = []
    for seed in (7, 7, 8):
        a, b, c = pair([Rule.make("drop", ids=["SensorFrame"], probability=0.3)], seed=seed)
        for f in sensor_frames(200):
            a.send(f)
        a.send(msg(0x702, b"\x05"))
        out = drain(b)
        st = b.stats()
        close(a, b, c)
        got.append([bytes(m.data) for m in out])
        assert st["rules"][0]["matched"] == 200 and st["rules"][0]["applied"] == 200 - (len(out) - 1)
        assert out[-1].arbitration_id == 0x702         # frames behind dropped ones still come in one drain
    assert got[0] == got[1] != got[2]
    assert 40 < 200 - len(got[0]) + 1 < 80


def test_adding_a_rule_does_not_change_another_rules_choices():
    def run(rules):
        a, b, c = pair(rules, seed=3)
        for f in sensor_frames(300):
            a.send(f)
        out = [SENSOR.unpack(m.data)[4] for m in drain(b) if m.arbitration_id == 0x010]
        close(a, b, c)
        return out
    base = run([Rule.make("drop", probability=0.2)])
    more = run([Rule.make("drop", probability=0.2), Rule.make("duplicate", probability=0.1, ids=[0x020])])
    assert base == more


def test_tx_rules_act_on_what_the_node_sends():
    a, b, c = pair([Rule.make("drop", direction="tx", ids=[0x020], start=2, count=3)])
    for i in range(10):
        b.send(msg(0x020, bytes([i] * 8)))
    got = [m.data[0] for m in drain(c)]
    assert got == [0, 1, 5, 6, 7, 8, 9]
    assert b.stats()["frames"] == {"rx_in": 0, "rx_out": 0, "tx_in": 10, "tx_out": 7}
    close(a, b, c)


def test_silence_by_clock_window_and_by_frames():
    clk = Clock()
    a, b, c = pair([Rule.make("silence", ids=["SensorFrame"], start_s=1.0, duration_s=0.5)], clock=clk)
    seen = []
    for i, f in enumerate(sensor_frames(20)):
        clk.t = i * 0.1
        a.send(f)
        seen += [round(clk.t, 1) for _ in drain(b)]
    assert seen == [round(i * 0.1, 1) for i in range(20) if not 1.0 <= round(i * 0.1, 1) < 1.5]
    close(a, b, c)
    with pytest.raises(ConfigError, match="silence needs a window"):
        Rule.make("silence", ids=[0x10])
    with pytest.raises(ConfigError, match="ids: silence needs the identifiers"):
        Rule.make("silence", start=1, count=2)


def test_duplicates_and_delay_and_reorder():
    clk = Clock()
    a, b, c = pair([Rule.make("duplicate", ids=[0x020], copies=2), Rule.make("delay", ids=[0x030], seconds=0.5),
                    Rule.make("reorder", ids=[0x010], start=1, count=1)], clock=clk)
    for i in range(3):
        a.send(msg(0x010, bytes([i])))
    a.send(msg(0x020, b"\x09"))
    a.send(msg(0x030, b"\x07"))
    out = [(m.arbitration_id, m.data[0]) for m in drain(b)]
    assert out == [(0x010, 0), (0x010, 2), (0x010, 1), (0x020, 9), (0x020, 9), (0x020, 9)]
    clk.t = 0.49
    assert drain(b) == []
    clk.t = 0.5
    assert [(m.arbitration_id, m.data[0]) for m in drain(b)] == [(0x030, 7)]
    assert b.stats()["held_max"] == 1 and b.stats()["held"] == 0
    close(a, b, c)


def test_held_frames_are_bounded():
    a, b, c = pair([Rule.make("reorder", frames=1000)], max_held=5)
    for i in range(50):
        a.send(msg(0x010, bytes([i])))
    out = drain(b)
    st = b.stats()
    assert st["held"] == 5 == st["held_max"] and st["overflow"] == 45 and len(out) == 45
    close(a, b, c)


def test_corrupt_bits_patterns_region_and_reseal():
    frames = sensor_frames(64)
    a, b, c = pair([Rule.make("corrupt", ids=[0x010], bits=[3, 5], count=20),
                    Rule.make("corrupt", ids=[0x010], start=20, count=20, bits=2, bytes=[5, 7], reseal=True),
                    Rule.make("corrupt", ids=[0x010], start=40, patterns=[(0,), (63,), (8, 9)])])
    for f in frames:
        a.send(f)
    out = drain(b)
    from bus.dbc import e2e_data_id
    chk = e2e.frame_crc_function(e2e_data_id(SENSOR.message), 8)
    for i, (orig, got) in enumerate(zip(frames, out)):
        diff = int.from_bytes(orig.data, "little") ^ int.from_bytes(got.data, "little")
        if i < 20:
            assert 3 <= diff.bit_count() <= 5
        elif i < 40:
            assert chk(got.data) == got.data[0]                    # the CRC says fine: a miss
            body = diff & ~0xFF                                     # the flips are in bytes 5..7 only
            assert body.bit_count() == 2 and body & ((1 << 40) - 1) == 0
        elif i < 43:
            assert diff == [1, 1 << 63, 0x300][i - 40]
        else:
            assert diff == 0                                        # patterns exhausted: untouched
    close(a, b, c)


def test_wrong_dlc_never_keeps_the_length():
    a, b, c = pair([Rule.make("dlc", dlc=[0, 8])])
    for f in sensor_frames(100):
        a.send(f)
    lens = [len(m.data) for m in drain(b)]
    assert len(lens) == 100 and 8 not in lens and set(lens) == set(range(8))
    close(a, b, c)


def test_offset_changes_a_signal_in_a_valid_frame():
    a, b, c = pair([Rule.make("offset", ids=["SensorFrame"], signal="LinearCount", add=500, start=3)])
    for f in sensor_frames(6):
        a.send(f)
    chk = e2e.checker_for(DB, "SensorFrame")
    out = drain(b)
    ys = [SENSOR.unpack(m.data)[6] for m in out]
    assert ys == [-100, -99, -98, -97 + 500, -96 + 500, -95 + 500]
    assert all(chk.check(m.data) == e2e.OK for m in out)
    close(a, b, c)


def test_inject_per_frame_rate_and_flood_to_bus_and_local():
    clk = Clock()
    a, b, c = pair([Rule.make("inject", ids=[0x010], frame_id=[0x600, 0x6FF], per_frame=2, to="local"),
                    Rule.make("inject", frame_id=0x7F0, dlc=1, data="aa", rate_hz=1000.0, to="bus",
                              start_s=0.0, duration_s=0.01)], clock=clk)
    a.send(msg(0x010, b"\x01"))
    local = drain(b)
    assert [m.arbitration_id for m in local][0] == 0x010 and len(local) == 3
    assert all(0x600 <= m.arbitration_id <= 0x6FF and m.is_rx for m in local[1:])
    clk.t = 0.02                         # 10 ms window at 1 kHz: 10 frames, on the bus only
    b.recv(0)
    onbus = drain(c)
    assert [bytes(m.data) for m in onbus if m.arbitration_id == 0x7F0] == [b"\xaa"] * 10
    close(a, b, c)
    r = Rule.make("inject", frame_id=[0x7E0, 0x7EF], dlc=0, flood=True)
    a, b, c = pair([r], clock=clk)
    clk.t = 0.0
    b.recv(0)
    clk.t = 0.1
    b.recv(0)
    n = b.stats()["injected"]
    assert abs(n - 0.1 * 1_000_000 / frame_bits(0)) <= 2          # 18,181 frames/s fill a 1 Mbit/s bus
    close(a, b, c)


def test_spoof_copies_the_sensor_count_and_follows_the_alive_counter():
    rule = Rule.make("spoof", ids=["SensorFrame"], message="ServoCommand", signals={"Enable": 1, "TargetPosition": 77},
                     copy={"CrankCountEcho": "SensorFrame.CrankCount"}, e2e="follow", to="both")
    a, b, c = pair([rule])
    prot = e2e.protector_for(DB, "ServoCommand")
    prot.counter = 9
    b.send(msg(0x020, prot.seal(COMMAND.pack(0, 0, 1, 0, 0, 5))))       # the node's own command, counter 9
    drain(c)
    a.send(sensor_frames(5)[4])
    local = [m for m in drain(b) if m.arbitration_id == 0x020]
    remote = [m for m in drain(c) if m.arbitration_id == 0x020]
    assert len(local) == 1 and len(remote) == 1 and local[0].is_rx
    v = dict(zip(COMMAND.signals, COMMAND.unpack(remote[0].data)))
    assert v["CrankCountEcho"] == 4 and v["TargetPosition"] == 77 and v["Enable"] == 1
    chk = e2e.checker_for(DB, "ServoCommand")
    chk.check(prot.seal(COMMAND.pack(0, 0, 1, 0, 0, 5)))                # a checker that saw counter 10 ...
    assert v["CommandAlive"] == 10 and chk.check(remote[0].data) == e2e.REPEATED   # ... so the spoof collides
    close(a, b, c)


def test_after_trigger_keeps_a_rule_dormant():
    a, b, c = pair([Rule.make("drop", after_trigger=1, count=2)])
    for i in range(3):
        a.send(msg(0x010, bytes([i])))
    assert len(drain(b)) == 3
    b.trigger()
    for i in range(4):
        a.send(msg(0x010, bytes([i])))
    assert [m.data[0] for m in drain(b)] == [2, 3]
    assert b.stats()["triggers"] == [0.0]
    close(a, b, c)


def test_stats_are_plain_data_with_first_events():
    a, b, c = pair([Rule.make("drop", ids=["SensorFrame"], count=3)], max_events=2)
    for f in sensor_frames(5):
        a.send(f)
    drain(b)
    st = json.loads(json.dumps(b.stats()))
    assert st["seed"] == 1 and len(st["events"]) == 2 and st["events_dropped"] == 1
    assert st["events"][0]["id"] == 0x010 and st["events"][0]["action"] == "drop"
    close(a, b, c)


def test_any_transport_socketcand_through_the_hub():
    from bus.hub import Hub
    from bus.transport import open_bus
    from tests.helpers import hub_ready
    with Hub(port=0, settle_s=0.05) as hub:
        a = open_bus("socketcand", "can0", port=hub.port)
        b = FaultyBus(open_bus("socketcand", "can0", port=hub.port),
                      InjectPlan(rules=[Rule.make("drop", ids=[0x010], start=1, count=1)]), 1, db=DB)
        try:
            hub_ready(hub, 2)
            for i in range(3):
                a.send(msg(0x010, bytes([i])))
            got = []
            end = time.monotonic() + 3.0
            while len(got) < 2 and time.monotonic() < end:
                m = b.recv(0.2)
                if m is not None:
                    got.append(m.data[0])
            assert got == [0, 2]
        finally:
            a.shutdown()
            b.shutdown()


# -- plans ---------------------------------------------------------------------

def test_plan_file_and_errors_name_file_key_and_range(tmp_path):
    p = tmp_path / "plan.yaml"
    p.write_text("seed: 4\nrules:\n  - {action: drop, ids: [SensorFrame, 0x020], probability: 0.01}\n"
                 "  - {action: corrupt, bits: [2, 5], reseal: true}\n")
    plan = load_plan(p, DB)
    assert plan.seed == 4 and plan.rules[0].ids == (0x010, 0x020) and plan.rules[1].options["bits"] == (2, 5)
    cases = [
        ("rules: [{action: drop, probability: 1.5}]", r"rules\[0\]\.probability: 1\.5 is out of range \(allowed number 0 \.\. 1\)"),
        ("rules: [{action: explode}]", r"rules\[0\]\.action: 'explode' is not allowed \(allowed: drop, silence"),
        ("rules: [{action: drop, copies: 2}]", r"rules\[0\]\.copies: unknown key \(allowed keys here:"),
        ("rules: [{action: corrupt, bits: [5, 2]}]", r"rules\[0\]\.bits: range \[5, 2\] is empty"),
        ("rules: [{action: corrupt, bits: 70}]", r"rules\[0\]\.bits: 70 is out of range \(allowed integer 1 \.\. 64 bits\)"),
        ("rules: [{action: drop, ids: [NoSuchFrame]}]", r"rules\[0\]\.ids\[0\]: 'NoSuchFrame' is not a message of the DBC"),
        ("rules: [{action: drop, start_s: 1.0}]", r"rules\[0\]\.duration_s: start_s and duration_s go together"),
        ("rules: [{action: delay}]", r"rules\[0\]\.seconds: missing required key \(number 0 \.\. 3600 s\)"),
        ("rules: [{action: dlc, dlc: 9}]", r"rules\[0\]\.dlc: 9 is out of range \(allowed integer 0 \.\. 8 bytes\)"),
        ("rules: [{action: spoof, message: ServoCommand, signals: {Speed: 1}}]", r"rules\[0\]\.signals\.Speed: 'Speed' is not a signal of ServoCommand"),
        ("rules: [{action: inject, frame_id: 0x800}]", r"rules\[0\]\.frame_id: 2048 is out of range \(allowed integer 0 \.\. 2047"),
        ("rules: [{action: drop, ids: [0x20000000]}]", r"rules\[0\]\.ids\[0\]: 536870912 is out of range"),
        ("rules: [{action: inject, frame_id: 0x700, rate_hz: 10, per_frame: 2}]", r"rules\[0\]\.rate_hz: give one of"),
        ("seed: -1\nrules: []", r"seed: -1 is out of range"),
    ]
    for text, pattern in cases:
        p.write_text(text + "\n")
        with pytest.raises(ConfigError, match=pattern) as ei:
            load_plan(p, DB)
        assert str(ei.value).startswith(f"{p}:{ei.value.line}: ") and ei.value.line == 1   # every case errs on line 1


def test_command_line_form():
    ap = argparse.ArgumentParser()
    add_inject_arguments(ap)
    args = ap.parse_args(["--inject-rule", "drop ids=[SensorFrame] probability=0.01 direction=tx",
                          "--inject-rule", "{action: duplicate, copies: 2}", "--inject-seed", "9"])
    plan = plan_from_args(args, DB)
    assert plan.seed == 9 and [r.action for r in plan.rules] == ["drop", "duplicate"]
    assert plan.rules[0].ids == (0x010,) and plan.rules[0].direction == "tx" and plan.rules[1].options["copies"] == 2
    assert plan_from_args(ap.parse_args([]), DB) is None
    with pytest.raises(ConfigError, match=r"--inject-rule\[0\]: 'oops' is not KEY=VALUE"):
        parse_rule_arg("drop oops")
    with pytest.raises(ConfigError, match=r"--inject-rule\[0\]: rules\[0\]\.probability: 2\.0 is out of range"):
        plan_from_args(ap.parse_args(["--inject-rule", "drop probability=2.0"]), DB)
    assert plan_from_data([{"action": "drop"}]).rules[0].action == "drop"


def test_node_commands_take_the_options():
    from rig.cli import build_parser
    p = build_parser()
    for cmd in ("firmware", "plant"):
        a = p.parse_args([cmd, "--inject", "x.yaml", "--inject-seed", "3", "--inject-rule", "drop"])
        assert a.inject == "x.yaml" and a.inject_seed == 3 and a.inject_rule == ["drop"]


def test_faulty_bus_passes_the_inner_descriptor_through():
    import selectors
    import uuid

    import can

    from bus.inject.faulty_bus import FaultyBus

    ch = f"fb-{uuid.uuid4().hex[:10]}"
    inner, peer = can.Bus(interface="press_ipc", channel=ch), can.Bus(interface="press_ipc", channel=ch)
    fb = FaultyBus(inner)
    try:
        assert fb.fileno() == inner.fileno()
        sel = selectors.DefaultSelector()
        sel.register(fb.fileno(), selectors.EVENT_READ)
        assert fb.recv(0.2) is None            # the join handled (a pending accept is readable too)
        assert sel.select(0) == []
        peer.send(can.Message(arbitration_id=0x20, is_extended_id=False, data=b"\x01"))
        assert sel.select(5.0)
        m = fb.recv(0)
        assert m is not None and m.arbitration_id == 0x20
        sel.close()
    finally:
        fb.shutdown()
        peer.shutdown()


@pytest.mark.parametrize("action", [["drop"], {"a": 1}, 3, None])
def test_an_action_that_is_not_a_name_is_a_config_error(action):
    with pytest.raises(ConfigError, match="action"):
        plan_from_data({"rules": [{"action": action}]}, "plan.yaml")
