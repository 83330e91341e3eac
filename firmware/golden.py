"""The ISR's golden trace: recorded sensor frames in, command frames and
telemetry out, compared bit for bit with tests/fixtures/firmware/.

The recorded input is generated deterministically (firmware/synthetic.py:
synthetic image, punch path with offset, dither, a step; seed below) and
protected by bus.e2e like the plant's frames, with scripted events: arm,
start, CRC corruptions, a repeated and two lost frames, a mode change, a
stop and restart, an encoder jump into FAULT and a fault reset (which
re-arms: the servo reports its position every 10 ms, where it was last
commanded).  The time
stamps start just below the int32 wrap so the wrapped-time arithmetic is
exercised.  The controller settings come from the fixture's own
``golden_controller.yaml``, so tuning config/controller.yaml does not touch
the trace.

``press firmware-golden`` checks; ``press firmware-golden --write``
regenerates the fixture (a deliberate act: review the diff).
"""

from __future__ import annotations

import hashlib
from pathlib import Path

from bus import e2e
from bus.codec import Codec
from bus.dbc import load_database

from . import telemetry as T
from .config import build_params, load_controller
from .fixed import wrap32
from .isr import make_controller
from .ports import sensor_ports
from .supervisor import CMD_ARM, CMD_RESET, CMD_SETMODE, CMD_START, CMD_STOP
from .synthetic import sensor_plan, synthetic_image

FIXTURE_DIR = Path(__file__).resolve().parent.parent / "tests" / "fixtures" / "firmware"
TRACE = FIXTURE_DIR / "golden_trace.csv"
CONTROLLER = FIXTURE_DIR / "golden_controller.yaml"
SEED = 20260613
TICKS = 3000
START_K = 5400
PERIOD_US = 300
T0_US = (1 << 31) - 300_000          # wraps after 1000 ticks
HEARTBEAT_EVERY = 333                 # ticks (100 ms)
POSITION_EVERY = 33                   # ticks (10 ms): ServoPosition of a servo at its last target

#: tick -> operator command (cmd, mode) applied before that tick's frame
OPERATOR = {10: (CMD_ARM, 0), 100: (CMD_START, 0), 1600: (CMD_SETMODE, 3), 2000: (CMD_SETMODE, 4),
            2400: (CMD_STOP, 0), 2450: (CMD_START, 0), 2900: (CMD_RESET, 0), 2905: (CMD_START, 0)}
CORRUPT = (500, 1500)
REPEAT = (700,)
DROP = (1200, 1201)
JUMP = 2800


def _feed(isr, i: int, payload: bytes, now: int) -> list:
    out = bytes(isr.on_sensor_frame(payload, now))
    isr.sup.poll(now)
    rec = T.RECORD.unpack_from(isr.ring.buf, isr.ring.last_offset())
    return [i, payload.hex(), out.hex(), *rec]


def scenario_rows() -> tuple[list[str], list[list]]:
    """Run the scenario; returns (header comment lines, rows)."""
    db = load_database()
    codec = Codec(db)
    image = synthetic_image()
    params = build_params(load_controller(CONTROLLER), source=str(CONTROLLER))
    ports = sensor_ports(db, codec, max_delta_counter=params.e2e_max_delta)
    isr = make_controller(image, params, ports, ring_records=TICKS + 16)
    sup = isr.sup
    plan = sensor_plan(image, TICKS, seed=SEED, start_k=START_K, period_us=PERIOD_US, offset=3,
                       step_at=900, step=6, ramp_per_1000=2, corrupt_at=CORRUPT, repeat_at=REPEAT,
                       drop_at=DROP, jump_at=JUMP)
    pack = codec.packer("SensorFrame").pack
    protect = e2e.protector_for(db, "SensorFrame").seal
    for _ in range(2):      # the disabled servo reports the same position twice: confirmed
        isr.on_servo_position(image.uc[START_K] - 2000, wrap32(T0_US))
    rows = []
    prev_payload = b""
    rev = 0
    for i, tick in enumerate(plan):
        now = wrap32(T0_US + tick.t_us)
        if i % HEARTBEAT_EVERY == 0:
            sup.on_servo_heartbeat(5, now)
        if i and i % POSITION_EVERY == 0:
            isr.on_servo_position(isr.up_prev, now)
        if i in OPERATOR:
            cmd, mode = OPERATOR[i]
            sup.on_operator(cmd, mode, now)
        if tick.k == 0:
            rev += 1
        if tick.drop:
            payload = protect(pack(0, 0, 0, 0, tick.k, rev, tick.y))   # sent and lost: counter advances
            continue
        if tick.repeat:   # the sensor node sends its previous frame once more first
            rows.append(_feed(isr, i, prev_payload, wrap32(now - PERIOD_US // 2)))
        payload = protect(pack(0, 0, 1 if tick.k == 0 else 0, tick.encoder_fault, tick.k, rev, tick.y))
        if tick.corrupt:
            payload = bytes([payload[0], payload[1], payload[2] ^ 0x04]) + payload[3:]
        prev_payload = payload
        rows.append(_feed(isr, i, payload, now))
    image_sha = hashlib.sha256(image.to_bytes()).hexdigest()
    conf_sha = hashlib.sha256(CONTROLLER.read_bytes()).hexdigest()
    header = [
        "# firmware golden trace: regenerate deliberately with `press firmware-golden --write`",
        f"# image_sha256={image_sha} controller_sha256={conf_sha} seed={SEED} ticks={TICKS}",
        f"# final_state={sup.state} final_faults={isr.faults.flags} rows={len(rows)}",
    ]
    return header, rows


def render(header: list[str], rows: list[list]) -> str:
    cols = ["tick", "sensor_hex", "command_hex", *T.NAMES]
    lines = header + [",".join(cols)] + [",".join(str(v) for v in r) for r in rows]
    return "\n".join(lines) + "\n"


def generate() -> str:
    return render(*scenario_rows())


def write(path: Path = TRACE) -> Path:
    path.write_text(generate())
    return path


def compare(path: Path = TRACE) -> list[str]:
    """Differences between the fixture and a fresh run (empty: identical)."""
    if not path.is_file():
        return [f"{path}: golden trace missing (create it with `press firmware-golden --write`)"]
    want = path.read_text().splitlines()
    got = generate().splitlines()
    diffs = []
    for n, (a, b) in enumerate(zip(want, got)):
        if a != b:
            diffs.append(f"line {n + 1}:\n  fixture: {a}\n  now:     {b}")
            if len(diffs) >= 5:
                break
    if len(want) != len(got):
        diffs.append(f"{len(want)} lines in the fixture, {len(got)} now")
    return diffs
