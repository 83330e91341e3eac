"""ISR execution time per crank pulse against a conventional Python baseline.

Ours: firmware.isr.Isr.on_sensor_frame on the real bus layer (bus.e2e
check, bus.codec unpack/pack, E2E protect), the fixed-point PID and one
telemetry record -- RUNNING, piecewise gains, the loop closed on every tick
(``pid.active: always``, the worst case; a third row gives the shipped
configuration, where the loop closes inside the working window only).

Baseline, measured in the same run on the same frames: the same job written
the conventional way -- cantools decode_message (scaled signals), the E2E
CRC8 SAE-J1850 with crccheck, simple-pid's floating-point PID (dt = 1 tick,
gains switched per segment, Ki zeroed for integral separation, output
limits), float correction with ds/dy, clamps, cantools encode_message,
crccheck for the command's CRC, and a tuple appended to a telemetry list.

The two are timed in alternating blocks (perf_counter_ns around each call)
so machine load hits both alike.  Figures: median and p99 per call, µs.
"""

from __future__ import annotations

import dataclasses
import time

import cantools
from crccheck.crc import Crc8SaeJ1850
from simple_pid import PID

from bus import e2e
from bus.codec import Codec
from bus.dbc import DEFAULT_DBC, load_database
from firmware.config import load_params
from firmware.isr import make_controller
from firmware.ports import sensor_ports
from firmware.supervisor import CMD_ARM, CMD_START
from firmware.synthetic import synthetic_image

START_K = 5700          # just before the working window: the loop closes inside


def _frames(db, codec, image, n):
    pack = codec.packer("SensorFrame").pack
    seal = e2e.protector_for(db, "SensorFrame").seal
    out = []
    for i in range(n):
        k = (START_K + i) % image.n
        out.append(seal(pack(0, 0, 0, 0, k, 0, image.ref[k] - 3 + (i % 3))))
    return out


class ConventionalIsr:
    """The baseline: cantools + crccheck + simple-pid, floats."""

    def __init__(self, dbc_path, image, params, always):
        db = cantools.database.load_file(str(dbc_path))
        self.sensor = db.get_message_by_name("SensorFrame")
        self.command = db.get_message_by_name("ServoCommand")
        self.sid = (257).to_bytes(2, "little")
        self.cid = (514).to_bytes(2, "little")
        self.ref = [float(v) for v in image.ref]
        self.uc = [float(v) for v in image.uc]
        self.g = [v / 65536.0 for v in image.gain]
        self.lo, self.hi = float(image.slider_min_cu), float(image.slider_max_cu)
        self.win = (0, image.n) if always else (image.window_start_k, image.window_end_k)
        s = 2.0 ** params.output_shift
        self.segs = [(seg.from_count, seg.kp, seg.ki, seg.kd, seg.eps) for seg in params.segments]
        self.scale = 1.0 / s
        lim = params.u_limit / 65536.0
        self.pid = PID(2.0, 1.0, 0.5, setpoint=0.0, sample_time=None, output_limits=(-lim, lim))
        self.rate = float(params.slider_rate_cu)
        self.up = float(image.uc[START_K])
        self.alive = 0
        self.log = []

    def on_sensor_frame(self, data):
        ok = Crc8SaeJ1850.calc(self.sid + bytes(data[1:])) == data[0]
        sig = self.sensor.decode(bytes(data))
        k = sig["CrankCount"]
        y = sig["LinearCount"] / 0.02
        target = self.up
        if ok:
            r = self.ref[k]
            e = r - y
            corr = 0.0
            if self.win[0] <= k <= self.win[1]:
                seg = self.segs[0] if k < self.segs[1][0] else self.segs[1]
                kp, ki, kd, eps = seg[1] / 65536.0, seg[2] / 65536.0, seg[3] / 65536.0, seg[4]
                self.pid.tunings = (kp, ki if abs(e) <= eps else 0.0, kd)
                self.pid.setpoint = r
                u = self.pid(y, dt=1.0)
                corr = u * self.scale * self.g[k]
            target = min(max(self.uc[k] + corr, self.up - self.rate), self.up + self.rate)
            target = min(max(target, self.lo), self.hi)
        self.up = target
        out = bytearray(self.command.encode({
            "CommandCRC": 0, "CommandAlive": self.alive, "Enable": 1, "QuickStop": 0,
            "CrankCountEcho": k, "TargetPosition": int(round(target))}, scaling=False))   # raw servo units
        out[0] = Crc8SaeJ1850.calc(self.cid + bytes(out[1:]))
        self.alive = 0 if self.alive >= 14 else self.alive + 1
        self.log.append((k, y, target))
        return bytes(out)


def _time_calls(fn, frames, t0_us, out):
    pc = time.perf_counter_ns
    for i, f in enumerate(frames):
        a = pc()
        fn(f, t0_us + 300 * i)
        out.append(pc() - a)


def _pct(v, q):
    v = sorted(v)
    return v[min(len(v) - 1, int(q * len(v)))] / 1000.0


def _measure(params, n, blocks, always):
    db = load_database()
    codec = Codec(db)
    image = synthetic_image()
    params = dataclasses.replace(params, pid_always=always)
    isr = make_controller(image, params, sensor_ports(db, codec, max_delta_counter=params.e2e_max_delta),
                          ring_records=1 << 16)
    isr.on_servo_position(image.uc[START_K], 0)
    isr.on_servo_position(image.uc[START_K], 0)     # twice: a disabled servo's position is confirmed by the next
    isr.sup.on_servo_heartbeat(5, 0)
    isr.sup.on_operator(CMD_ARM, 0, 0)
    isr.sup.on_operator(CMD_START, 0, 0)
    base = ConventionalIsr(DEFAULT_DBC, image, params, always)
    frames = _frames(db, codec, image, n)
    per = n // blocks
    ours, theirs = [], []
    for b in range(blocks):
        chunk = frames[b * per:(b + 1) * per]
        _time_calls(isr.on_sensor_frame, chunk, b * per * 300, ours)
        _time_calls(lambda f, t: base.on_sensor_frame(f), chunk, 0, theirs)
        isr.sup.on_servo_heartbeat(5, (b + 1) * per * 300)
    if isr.sup.state != 2:
        raise RuntimeError(f"the benchmark ISR left RUNNING (faults {isr.faults.names()})")
    return ours, theirs


def run(quick: bool = False) -> list[dict]:
    n = 4000 if quick else 40000
    blocks = 4 if quick else 10
    params = load_params()
    ours, theirs = _measure(params, n, blocks, True)
    win_ours, win_theirs = _measure(params, n, blocks, False)
    m_ours, m_base = _pct(ours, 0.5), _pct(theirs, 0.5)
    p_ours, p_base = _pct(ours, 0.99), _pct(theirs, 0.99)
    w_ours, w_base = _pct(win_ours, 0.5), _pct(win_theirs, 0.5)
    base = "cantools+crccheck+simple-pid"
    note = (f"{n} calls per row in {blocks} alternating blocks; loop closed every tick: median "
            f"{m_ours:.1f} us vs {m_base:.1f} us = {m_base / m_ours:.1f}x (targets: <= 20 us, >= 5x)")
    return [
        dict(benchmark="firmware ISR", figure="median, loop closed", value=m_ours, unit="us",
             baseline=base, baseline_value=m_base, ratio=m_base / m_ours, note=note),
        dict(benchmark="firmware ISR", figure="p99, loop closed", value=p_ours, unit="us",
             baseline=base, baseline_value=p_base, ratio=p_base / p_ours, note=""),
        dict(benchmark="firmware ISR", figure="median, window only", value=w_ours, unit="us",
             baseline=base, baseline_value=w_base, ratio=w_base / w_ours, note=""),
    ]


if __name__ == "__main__":  # pragma: no cover
    for row in run():
        print(row)
