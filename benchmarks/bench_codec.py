"""Codec and E2E cost per frame: generated packers vs cantools, measured in the same run.

Rows:
* ``codec <Message>`` / ``pack+unpack per frame``: ``packer.pack(*raw)`` +
  ``packer.unpack(data)`` against cantools' ``encode(scaling=False)`` +
  ``decode(scaling=False, decode_choices=False)`` on the same values;
* ``codec <Message>`` / ``checked encode+decode (dict)``: ``Codec.encode`` +
  ``Codec.decode`` against cantools' strict encode + decode (both dicts);
* ``e2e <Message>`` / ``CRC per frame``: the generated position-table CRC
  against the table-driven byte loop over data id + bytes 1..7;
* ``ISR frame path`` / ``per tick``: unpack SensorFrame + E2E check +
  pack ServoCommand + protect, against the same steps with cantools and
  the byte-loop CRC (the controller's per-300-us work on the bus side).

Times are the best of several repeats (least disturbed by the other
processes on this 2-core machine), in microseconds per frame.
"""

from __future__ import annotations

import time
from typing import Callable

from bus.codec import Codec
from bus.dbc import e2e_data_id, load_database
from bus.e2e import CRC8_SAE_J1850, checker_for, frame_crc_function, protector_for


def _best_us(fn: Callable[[], None], loops: int, repeats: int) -> float:
    best = float("inf")
    for _ in range(repeats):
        t0 = time.perf_counter()
        for _ in range(loops):
            fn()
        best = min(best, (time.perf_counter() - t0) / loops)
    return best * 1e6


def _row(benchmark, figure, value, baseline, base_value, note=""):
    return {"benchmark": benchmark, "figure": figure, "value": value, "unit": "us", "baseline": baseline,
            "baseline_value": base_value, "ratio": base_value / value if value else None, "note": note}


def _sample_values(msg) -> dict[str, int]:
    out = {}
    for i, s in enumerate(msg.signals):
        hi = (1 << (s.length - 1)) - 1 if s.is_signed else (1 << s.length) - 1
        if s.maximum is not None:
            hi = min(hi, int((s.maximum - s.conversion.offset) / s.conversion.scale))
        out[s.name] = (hi * (i % 6 + 1)) // 7 if hi > 0 else 0
    return out


def run(quick: bool = False) -> list[dict]:
    loops, repeats = (2_000, 3) if quick else (20_000, 5)
    db = load_database()
    codec = Codec(db)
    rows = []
    for name in ("SensorFrame", "ServoCommand", "ControllerStatus"):
        msg = db.get_message_by_name(name)
        p = codec.packer(name)
        values = _sample_values(msg)
        raw = tuple(values[s] for s in p.signals)
        data = msg.encode(values, scaling=False)
        assert p.pack(*raw) == data
        pack, unpack = p.pack, p.unpack

        def ours():
            unpack(pack(*raw))

        def theirs():
            msg.decode(msg.encode(values, scaling=False), decode_choices=False, scaling=False)

        rows.append(_row(f"codec {name}", "pack+unpack per frame", _best_us(ours, loops, repeats),
                         "cantools encode+decode (raw)", _best_us(theirs, loops // 4, repeats),
                         f"{len(p.signals)} signals"))

        fid = msg.frame_id

        def ours_checked():
            codec.decode(fid, codec.encode(name, values))

        def theirs_checked():
            db.decode_message(fid, msg.encode(values, scaling=False, strict=True), decode_choices=False,
                              scaling=False)

        rows.append(_row(f"codec {name}", "checked encode+decode (dict)", _best_us(ours_checked, loops // 4, repeats),
                         "cantools strict encode+decode (raw)", _best_us(theirs_checked, loops // 4, repeats)))

    sensor = db.get_message_by_name("SensorFrame")
    did = e2e_data_id(sensor)
    crc = frame_crc_function(did, 8)
    frame = protector_for(db, "SensorFrame").seal(bytes(range(8)))
    prefix = bytes([did & 0xFF, did >> 8])
    loop_crc = CRC8_SAE_J1850
    rows.append(_row("e2e SensorFrame", "CRC per frame", _best_us(lambda: crc(frame), loops, repeats),
                     "table byte loop", _best_us(lambda: loop_crc(prefix + frame[1:]), loops, repeats)))

    # One controller tick on the bus side.
    sp, cp = codec.packer("SensorFrame"), codec.packer("ServoCommand")
    cmd_msg = db.get_message_by_name("ServoCommand")
    cmd_did = e2e_data_id(cmd_msg)
    prot = protector_for(db, "ServoCommand")
    sender = protector_for(db, "SensorFrame")
    frames = [sender.seal(sp.pack(0, 0, 0, 0, 100 * k, 1, -k)) for k in range(15)]
    chk = checker_for(db, "SensorFrame")
    i = [0]

    def tick():
        f = frames[i[0]]
        i[0] = (i[0] + 1) % 15
        chk.check(f)
        v = sp.unpack(f)
        prot.protect(bytearray(cp.pack(0, 0, 1, 0, v[4], v[6] * 3)))

    chk2_state = {"last": None}
    cmd_prefix = bytes([cmd_did & 0xFF, cmd_did >> 8])
    sensor_prefix = prefix

    def tick_cantools():
        f = frames[i[0]]
        i[0] = (i[0] + 1) % 15
        ok = loop_crc(sensor_prefix + f[1:]) == f[0]
        d = sensor.decode(f, decode_choices=False, scaling=False)
        chk2_state["last"] = (ok, d["SensorAlive"])
        b = bytearray(cmd_msg.encode({"CommandCRC": 0, "CommandAlive": 3, "Enable": 1, "QuickStop": 0,
                                      "CrankCountEcho": d["CrankCount"], "TargetPosition": d["LinearCount"] * 3},
                                     scaling=False))
        b[0] = loop_crc(cmd_prefix + bytes(b[1:]))

    ours_tick = _best_us(tick, loops, repeats)
    rows.append(_row("ISR frame path", "per tick", ours_tick, "cantools + byte-loop CRC",
                     _best_us(tick_cantools, loops // 4, repeats),
                     f"unpack+check+pack+protect; {100 * ours_tick / 300:.1f} % of the 300 us tick at 20 rpm"))
    return rows
