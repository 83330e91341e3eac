"""Software in the loop: one event sequence through the Python and the C controller, compared.

An *event* is one call on the controller's interface, as the node or the
golden scenario makes it (tuples, first item the kind):

    ("sensor", payload, now_us)        Isr.on_sensor_frame
    ("heartbeat", nmt, now_us)         sup.on_servo_heartbeat
    ("operator", cmd, mode, now_us)    sup.on_operator
    ("poll", now_us)                   sup.poll
    ("servo_position", cu, now_us)     Isr.on_servo_position
    ("servo_status", ready, fault, code, now_us, enabled, quick_stop)
    ("safe_command", steps, now_us)    Isr.safe_command
    ("stage", ControllerParams)        Isr.stage(Isr.build_shadow(params))
    ("set_mode", mode)                 Isr.set_mode
    ("missed",)                        the sensor checker's check(None)

``apply(isr, ev)`` runs one event and returns its output: (result, command
payload or b"", telemetry record or ()).  A payload the codec refuses
(wrong length) gives ("ValueError", b"", ()).  ``lockstep(make_a, make_b,
image, params, events)`` builds both controllers and compares output and
``c_isr.snapshot`` (every state field) after every event, returning the
first difference.  ``golden_events()`` records the golden scenario
(firmware/golden.py) as such a sequence; ``write_events`` /
``read_outputs`` are the file format of firmware/c/fw_run.c, the vector
runner of the host and Cortex-M4 builds (docs in fw_run.c).
"""

from __future__ import annotations

import ctypes
import dataclasses
import random
import struct
from pathlib import Path

from bus import e2e
from bus.codec import Codec
from bus.dbc import load_database

from . import c_isr, golden
from . import telemetry as T
from .fixed import INT32_MAX, wrap32
from .isr import make_controller
from .ports import sensor_ports

KINDS = {"sensor": 1, "heartbeat": 2, "operator": 3, "poll": 4, "servo_position": 5, "safe_command": 6,
         "servo_status": 7, "stage": 8, "set_mode": 9,
         # vector events of fw_run only (firmware/pil.py): fixed-point op, PID start and step
         "fixed": 11, "pid_start": 12, "pid_step": 13}


def _lohi(v: int) -> tuple[int, int]:
    u = v & 0xFFFFFFFFFFFFFFFF
    lo, hi = u & 0xFFFFFFFF, u >> 32
    return (lo - (1 << 32) if lo >= 1 << 31 else lo), (hi - (1 << 32) if hi >= 1 << 31 else hi)
OUT_WORDS = 25


def apply(isr, ev: tuple):
    kind = ev[0]
    if kind == "sensor":
        try:
            out = isr.on_sensor_frame(ev[1], ev[2])
        except ValueError:
            return ("ValueError", b"", ())
        rec = T.RECORD.unpack_from(isr.ring.buf, isr.ring.last_offset())
        return (1, bytes(out), rec)
    if kind == "heartbeat":
        return (isr.sup.on_servo_heartbeat(ev[1], ev[2]), b"", ())
    if kind == "operator":
        return (bool(isr.sup.on_operator(ev[1], ev[2], ev[3])), b"", ())
    if kind == "poll":
        return (isr.sup.poll(ev[1]), b"", ())
    if kind == "servo_position":
        return (isr.on_servo_position(ev[1], ev[2]), b"", ())
    if kind == "servo_status":
        return (isr.sup.on_servo_status(*ev[1:]), b"", ())
    if kind == "safe_command":
        return (1, bytes(isr.safe_command(ev[1], ev[2])), ())
    if kind == "stage":
        return (isr.stage(isr.build_shadow(ev[1])), b"", ())
    if kind == "set_mode":
        return (isr.set_mode(ev[1]), b"", ())
    if kind == "missed":
        return (int(isr.check(None)), b"", ())
    raise ValueError(f"unknown event kind {kind!r}")


def ports(db=None, params=None):
    db = db or load_database()
    return sensor_ports(db, Codec(db), max_delta_counter=params.e2e_max_delta if params else 2)


def diff_snapshots(a: dict, b: dict) -> list[str]:
    return [f"{k}: {a.get(k)!r} != {b.get(k)!r}" for k in sorted(set(a) | set(b)) if a.get(k) != b.get(k)]


def lockstep(make_a, make_b, image, params, events, *, ring_records: int = 64, db=None):
    """Run events through both controllers; None when every output and every
    state field agreed after every event, else (index, event, what)."""
    db = db or load_database()
    a = make_a(image, params, ports(db, params), ring_records=ring_records)
    b = make_b(image, params, ports(db, params), ring_records=ring_records)
    d = diff_snapshots(c_isr.snapshot(a), c_isr.snapshot(b))
    if d:
        return (-1, None, d)
    swaps = a.param_swaps
    last = len(events) - 1
    for i, ev in enumerate(events):
        oa, ob = apply(a, ev), apply(b, ev)
        if oa != ob:
            return (i, ev, [f"output {oa!r} != {ob!r}"])
        # the tables only change with a parameter swap: compare them then
        full = i == last or a.param_swaps != swaps or ev[0] in ("stage", "set_mode")
        swaps = a.param_swaps
        d = diff_snapshots(c_isr.snapshot(a, tables=full), c_isr.snapshot(b, tables=full))
        if d:
            return (i, ev, d)
    return None


# -- the golden scenario as events ----------------------------------------------

class _RecSup:
    def __init__(self, sup, log):
        self._sup, self._log = sup, log

    def __getattr__(self, name):
        return getattr(self._sup, name)

    def on_servo_heartbeat(self, nmt, now_us):
        self._log.append(("heartbeat", nmt, now_us))
        return self._sup.on_servo_heartbeat(nmt, now_us)

    def on_operator(self, cmd, mode, now_us):
        self._log.append(("operator", cmd, mode, now_us))
        return self._sup.on_operator(cmd, mode, now_us)

    def poll(self, now_us):
        self._log.append(("poll", now_us))
        return self._sup.poll(now_us)

    def on_servo_status(self, *a):
        self._log.append(("servo_status", *a))
        return self._sup.on_servo_status(*a)


class _RecIsr:
    """A controller that records every interface call made on it."""

    def __init__(self, isr, log):
        self._isr, self._log = isr, log
        self.sup = _RecSup(isr.sup, log)

    def __getattr__(self, name):
        return getattr(self._isr, name)

    def on_sensor_frame(self, data, now_us):
        self._log.append(("sensor", bytes(data), now_us))
        return self._isr.on_sensor_frame(data, now_us)

    def on_servo_position(self, cu, now_us):
        self._log.append(("servo_position", cu, now_us))
        return self._isr.on_servo_position(cu, now_us)

    def safe_command(self, steps, now_us):
        self._log.append(("safe_command", steps, now_us))
        return self._isr.safe_command(steps, now_us)


def golden_events():
    """(image, params, ring_records, events) of the golden scenario, recorded
    from firmware/golden.py run on the Python controller."""

    log: list = []
    got: dict = {}

    def recording(image, params, ports, *, ring_records=None):
        got.update(image=image, params=params, ring_records=ring_records)
        return _RecIsr(make_controller(image, params, ports, ring_records=ring_records), log)

    orig = golden.make_controller
    golden.make_controller = recording
    try:
        golden.scenario_rows()
    finally:
        golden.make_controller = orig
    return got["image"], got["params"], got["ring_records"], log


# -- generated event sequences (the SIL tests' and the PIL sequence set) -------------

ACTIONS = ("good", "good", "good", "good", "good", "good", "lost", "repeat", "bad_crc", "counter15", "wrong_seq",
           "wrong_len", "enc_fault", "k_jump", "y_jump", "y_extreme", "k_range", "time_jump", "heartbeat",
           "operator", "poll", "servo_position", "servo_status", "safe_command", "stage", "set_mode", "missed",
           "offset", "k_glitch")


class SensorNode:
    """Frames as the plant sends them (E2E sealed with the DBC's data id),
    with the faults an action asks for."""

    def __init__(self, image, k0, t0, offset, db=None):
        self.image, self.k, self.t, self.offset, self.counter, self.rev = image, k0, t0, offset, 0, 0
        self.prev = None
        db = db or load_database()
        self._pack = Codec(db).packer("SensorFrame").pack
        self._crc = e2e.frame_crc_function(e2e.lean_checker_for(db, "SensorFrame").data_id, 8)

    def frame(self, *, k=None, y=None, fault=0, counter=None):
        n = self.image.n if self.image is not None else 10000
        kk = self.k if k is None else k
        ref = self.image.ref[kk % n] if self.image is not None else 0
        yy = ref + self.offset if y is None else y
        raw = bytearray(self._pack(0, 0, 1 if kk == 0 else 0, fault, kk & 0x3FFF, self.rev & 0xFFF, yy))
        c = self.counter if counter is None else counter
        raw[1] = (raw[1] & 0xF0) | c
        raw[0] = self._crc(raw)
        self.prev = bytes(raw)
        return bytes(raw)

    def advance(self, pulses=1):
        n = self.image.n if self.image is not None else 10000
        self.k = (self.k + pulses) % n
        self.counter = (self.counter + pulses) % 15
        self.t = wrap32(self.t + 300 * pulses)


def events_for(actions, image, params, k0, t0, db=None):
    """The event sequence of a list of (action, value) pairs (ACTIONS): a
    standing servo reported twice, arm and start, then per action frames
    as the plant would send them (lost, repeated, corrupted, out of
    sequence, wrong length, implausible, time jumps) or another interface
    call (heartbeat, operator, poll, servo position, servo status, safe
    command, parameter stage, mode change, missed frame)."""
    s = SensorNode(image, k0, t0, 2, db)
    uc0 = image.uc[k0] if image is not None else 0
    # a servo standing at u_c(k0), reported twice (a disabled servo's position is confirmed by the next)
    evs = [("heartbeat", 5, s.t), ("servo_position", uc0, s.t), ("servo_position", uc0, s.t), ("operator", 5, 0, s.t),
           ("operator", 1, 0, s.t)]
    for act, v in actions:
        t = s.t
        if act == "good":
            evs.append(("sensor", s.frame(), t))
            s.advance()
        elif act == "lost":
            s.advance(1 + v % 3)
            evs.append(("sensor", s.frame(), s.t))
            s.advance()
        elif act == "repeat" and s.prev is not None:
            evs.append(("sensor", s.prev, t))
        elif act == "bad_crc":
            f = bytearray(s.frame())
            f[1 + v % 7] ^= 1 << (v % 8)
            evs.append(("sensor", bytes(f), t))
            s.advance()
        elif act == "counter15":
            evs.append(("sensor", s.frame(counter=15), t))
        elif act == "wrong_seq":
            s.counter = (s.counter + 4 + v % 10) % 15
            evs.append(("sensor", s.frame(), t))
            s.advance()
        elif act == "wrong_len":
            f = s.frame()
            evs.append(("sensor", f[: v % 8] if v % 2 else f + bytes(1 + v % 3), t))
        elif act == "enc_fault":
            evs.append(("sensor", s.frame(fault=1), t))
            s.advance()
        elif act == "k_jump":
            s.k = (s.k + 2 + v % 40) % (image.n if image is not None else 10000)
            evs.append(("sensor", s.frame(), t))
            s.advance()
        elif act == "k_glitch":
            # one in-sequence frame (valid CRC and counter) whose crank count jumps; the crank goes on
            n = image.n if image is not None else 10000
            evs.append(("sensor", s.frame(k=(s.k + 1 + v % (n - 1)) % n), t))
            s.advance()
        elif act == "y_jump":
            evs.append(("sensor", s.frame(y=(image.ref[s.k] if image else 0) + 25 + v % 200), t))
            s.advance()
        elif act == "y_extreme":
            evs.append(("sensor", s.frame(y=(1 << 21) - 1 if v % 2 else -(1 << 21)), t))
            s.advance()
        elif act == "k_range":
            evs.append(("sensor", s.frame(k=10000 + v % 6384), t))
            s.advance()
        elif act == "time_jump":
            s.t = wrap32(s.t + [30_000, 60_000, 400_000, 1 << 31, (1 << 32) - 7][v % 5])
            evs.append(("poll", s.t))
        elif act == "offset":
            s.offset = [0, 1, -3, 12, 60, -200][v % 6]
        elif act == "heartbeat":
            evs.append(("heartbeat", (0, 4, 5, 127)[v % 4], t))
        elif act == "operator":
            evs.append(("operator", v % 7, (v >> 3) % 6, t))
        elif act == "poll":
            evs.append(("poll", t))
        elif act == "servo_position":
            # where a following servo is (near u_c(k)), far from it (disagrees while enabled), out of range
            uc = image.uc[s.k % image.n] if image is not None else 0
            far = params.servo_pos_window_cu + 1 + v % 1000
            evs.append(("servo_position", [INT32_MAX - v % 3, uc + far if v & 32 else uc - far,
                                           uc + (v % 4001) - 2000, uc + (v % 4001) - 2000, uc0][v % 5], t))
        elif act == "servo_status":
            # an alarm (Fault or QuickStopActive) in about one status of five: it blocks arming until
            # the next status without one
            evs.append(("servo_status", v & 1, (v >> 1) % 9 == 0, (v >> 4) % 7, t, (v >> 8) & 1, (v >> 9) % 9 == 0))
        elif act == "safe_command":
            evs.append(("safe_command", 1 + v % 1000, t))
        elif act == "stage":
            segs = list(params.segments)
            j = v % len(segs)
            segs[j] = dataclasses.replace(segs[j], kp=v % (40 << 16), eps=1 + v % 50)
            if len(segs) > 1 and v % 3 == 0:
                segs[1] = dataclasses.replace(segs[1], from_count=1 + v % 9999)
            evs.append(("stage", dataclasses.replace(params, segments=tuple(segs),
                                                      fixed=dataclasses.replace(params.fixed, ki=v % (3 << 16)))))
        elif act == "set_mode":
            evs.append(("set_mode", v % 5))
        elif act == "missed":
            evs.append(("missed",))
        if v % 11 == 0:
            evs.append(("poll", s.t))
    return evs



def random_actions(seed: int, n: int, *, missed: bool = True) -> list[tuple[str, int]]:
    """n seeded actions for ``events_for``: three in four a good frame, the
    rest drawn from ACTIONS, and every 500 a fresh servo position (twice),
    FaultReset, Arm and Start so the controller keeps returning to RUNNING.
    ``missed=False`` leaves out the missed-frame action (fw_run has none)."""
    rng = random.Random(seed)
    pool = ACTIONS if missed else tuple(a for a in ACTIONS if a != "missed")
    acts: list[tuple[str, int]] = []
    for i in range(n):
        if i % 500 == 450:
            acts += [("servo_position", 2), ("servo_position", 2), ("operator", 3), ("operator", 5), ("operator", 1)]
        a = "good" if rng.random() < 0.75 else rng.choice(pool)
        acts.append((a, rng.randrange(2**31)))
    return acts


def sequence_params(params):
    """The parameters the long sequences run with: the loop closed on every
    tick, a small output limit (saturation), wide following-error and jump
    limits and a tolerant E2E window (so the run is not all FAULT), and the
    smoothing of config/controller.yaml on (engagement bleed, fade rate,
    correction filter, amplifier-lag lead), the approach to the soft limits
    of config/controller.yaml and a catch-up fast enough (256 cu per tick^2)
    to end between the sequence's faults."""
    return dataclasses.replace(params, pid_always=True, u_limit=3 << 16, ferr_limit=32767, jump_counts=100000,
                               e2e_max_errors=30, engage_bleed=9830, fade_limit=9437, corr_filter=11880,
                               ff_lead=1559757, stop_decel=235930, stop_margin_cu=38100, catch_accel=1 << 16,
                               catch_speed=99840)


# -- the vector runner's files (firmware/c/fw_run.c) ------------------------------

def write_events(path: str | Path, image, params, events, *, ring_records: int = 8, db=None) -> Path:
    """The event file of fw_run.c for these events ("missed" events are not
    supported by the runner and are refused)."""
    L = c_isr.lib()
    db = db or load_database()
    p = ports(db, params)
    sid, cid = p.check.__self__.data_id, p.protect.__self__.data_id
    blob = b"" if image is None else (bytes(image) if isinstance(image, (bytes, bytearray)) else image.to_bytes())
    pblob = bytes(c_isr.params_struct(L, params, sid, cid))
    out = bytearray(struct.pack("<4sii", b"FWEV", 1, len(pblob)) + pblob)
    out += struct.pack("<i", len(blob)) + blob + bytes(-len(blob) % 4)
    out += struct.pack("<ii", ring_records, len(events))
    for ev in events:
        kind = ev[0]
        if kind not in KINDS:
            raise ValueError(f"event kind {kind!r} is not supported by fw_run")
        now, a, ln, data = 0, [0] * 6, 0, b""
        if kind == "sensor":
            data, now = bytes(ev[1]), ev[2]
            ln = len(data)
        elif kind in ("heartbeat",):
            a[0], now = ev[1], ev[2]
        elif kind == "operator":
            a[0], a[1], now = ev[1], ev[2], ev[3]
        elif kind == "poll":
            now = ev[1]
        elif kind in ("servo_position", "safe_command"):
            a[0], now = ev[1], ev[2]
        elif kind == "set_mode":
            a[0] = ev[1]
        elif kind == "servo_status":
            a[0], a[1], a[2], now, a[3], a[4] = ev[1:7]
        elif kind == "fixed":
            a = [ev[1], *_lohi(ev[2]), *_lohi(ev[3]), ev[4]]
        elif kind in ("pid_start", "pid_step"):
            a[:len(ev) - 1] = ev[1:]
        out += struct.pack("<ii6ii", KINDS[kind], now, *a, ln) + data[:8].ljust(8, b"\0")
        if kind == "stage":
            out += bytes(c_isr.params_struct(L, ev[1], sid, cid))
    path = Path(path)
    path.write_bytes(bytes(out))
    return path


def read_outputs(path: str | Path, n_events: int) -> dict:
    """fw_run's output file: init result, per event (kind, result, tx, record,
    ticks), the state region, the calibration ticks."""
    raw = Path(path).read_bytes()
    magic, ver, init = struct.unpack_from("<4sii", raw, 0)
    if magic != b"FWOU" or ver != 1:
        raise ValueError(f"{path}: not a fw_run output file")
    off = 12
    rows = []
    for _ in range(n_events):
        kind, res = struct.unpack_from("<ii", raw, off)
        tx = raw[off + 8: off + 16]
        rec = struct.unpack_from("<20i", raw, off + 16)
        (ticks,) = struct.unpack_from("<I", raw, off + 96)
        rows.append((kind, res, tx, rec, ticks))
        off += 4 * OUT_WORDS
    (rsize,) = struct.unpack_from("<i", raw, off)
    region = raw[off + 4: off + 4 + rsize]
    off += 4 + rsize
    cal = struct.unpack_from("<3I", raw, off)
    return {"init": init, "rows": rows, "region": region, "calibration": cal}


def expected_rows(image, params, events, *, db=None, ring_records: int = 64):
    """What fw_run must write, from the Python controller: per event (kind,
    result, tx, record) with the runner's conventions (0 for None / no
    output, ValueError as result 0)."""
    db = db or load_database()
    isr = make_controller(image, params, ports(db, params), ring_records=ring_records)
    rows = []
    for ev in events:
        res, tx, rec = apply(isr, ev)
        if res == "ValueError":
            res = 0
        rows.append((KINDS[ev[0]], int(res or 0), tx.ljust(8, b"\0") if tx else bytes(8),
                     tuple(rec) if rec else (0,) * 20))
    return rows


def region_of(cisr) -> bytes:
    """The state fw_run dumps of a CIsr: every fw_layout("isr") field but
    the ring descriptor and the banks, concatenated in table order."""
    return b"".join(ctypes.string_at(cisr._base + off, size) for name, (off, size) in cisr._L.layouts["isr"].items()
                    if name not in ("ring", "banks"))
