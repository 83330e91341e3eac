"""The C port of the ISR (firmware/c/): host call time, and its budget on a 168 MHz Cortex-M4.

Host: ``CIsr.on_sensor_frame`` (the C ISR through ctypes, as
``press firmware --impl c`` runs it) against the Python ISR
(``firmware.isr``) on the same frames, RUNNING with the loop closed on every
tick, timed in alternating blocks (perf_counter_ns around each call) so
machine load hits both alike.  The C figure includes the ctypes call and the
copy of the command payload.

Target: the golden scenario on the Cortex-M4 build under
``qemu-system-arm -M mps2-an386 -icount shift=6`` (firmware/pil.py:
instructions per ISR call from SysTick, calibrated in the same run),
converted to time at 168 MHz ASSUMING one instruction per cycle, beside the
crank-pulse period at 20 and 60 r/min (the baseline; ratio = how many ISR
calls fit in one period).  Needs arm-none-eabi-gcc and qemu-system-arm
(``make pil`` installs them); without them the target rows say so.
"""

from __future__ import annotations

import dataclasses
import time

from bus.codec import Codec
from bus.dbc import load_database
from core.config import DEFAULT_MACHINE, load_machine
from firmware import c_isr, pil
from firmware.config import load_params
from firmware.isr import make_controller
from firmware.ports import sensor_ports
from firmware.supervisor import CMD_ARM, CMD_START, RUNNING
from firmware.synthetic import synthetic_image

from .bench_isr import START_K, _frames, _pct


def _controller(make, db, codec, image, params):
    isr = make(image, params, sensor_ports(db, codec, max_delta_counter=params.e2e_max_delta), ring_records=1 << 16)
    isr.on_servo_position(image.uc[START_K], 0)
    isr.on_servo_position(image.uc[START_K], 0)     # twice: a disabled servo's position is confirmed by the next
    isr.sup.on_servo_heartbeat(5, 0)
    isr.sup.on_operator(CMD_ARM, 0, 0)
    isr.sup.on_operator(CMD_START, 0, 0)
    return isr


def _host(n: int, blocks: int) -> tuple[list[int], list[int]]:
    db = load_database()
    codec = Codec(db)
    image = synthetic_image()
    params = dataclasses.replace(load_params(), pid_always=True)
    c = _controller(c_isr.make_controller, db, codec, image, params)
    py = _controller(make_controller, db, codec, image, params)
    frames = _frames(db, codec, image, n)
    per = n // blocks
    ours, theirs = [], []
    pc = time.perf_counter_ns
    for b in range(blocks):
        t0 = b * per * 300
        for isr, out in ((c, ours), (py, theirs)):
            on = isr.on_sensor_frame
            for i, f in enumerate(frames[b * per:(b + 1) * per]):
                a = pc()
                on(f, t0 + 300 * i)
                out.append(pc() - a)
            isr.sup.on_servo_heartbeat(5, (b + 1) * per * 300)
    for isr in (c, py):
        if isr.sup.state != RUNNING:
            raise RuntimeError(f"the benchmark ISR left RUNNING (faults {isr.faults.names()})")
    if bytes(c.tx) != bytes(py.tx) or c.faults.flags != py.faults.flags:
        raise RuntimeError("the C and the Python ISR answered the benchmark frames differently")
    return ours, theirs


def _target(ppr: int) -> list[dict]:
    missing = pil.missing_tools()
    if missing:
        return [dict(benchmark="C ISR Cortex-M4", figure="worst case at 168 MHz", value=None, unit="us",
                     baseline="period", baseline_value=None, ratio=None,
                     note=f"not measured: {', '.join(missing)} missing (make pil installs them)")]
    t = pil.measure_target()
    rows = []
    for what in ("max", "median"):
        b = pil.budget(t[what], rpms=(20, 60), pulses_per_rev=ppr)
        for rpm in (20, 60):
            period = b[f"period_us_{rpm}rpm"]
            rows.append(dict(
                benchmark="C ISR Cortex-M4", figure=f"{'worst case' if what == 'max' else 'median'} at 168 MHz",
                value=b["us_at_168MHz"], unit="us", baseline=f"period at {rpm} r/min", baseline_value=period,
                ratio=period / b["us_at_168MHz"],
                note="" if rpm != 20 else (f"{t[what]:.0f} instructions per ISR call ({t['calls']} calls of the golden scenario on "
                      f"qemu mps2-an386 -icount, {'bit-exact' if t['bit_exact'] else 'NOT bit-exact'}), "
                      f"1 instruction/cycle assumed; {100 * b['share_20rpm']:.2f} % of the period at 20 r/min, "
                      f"{100 * b['share_60rpm']:.2f} % at 60 r/min (target <= {pil.BUDGET_INSNS} instructions)")))
    return rows


def run(quick: bool = False) -> list[dict]:
    n = 4000 if quick else 40000
    blocks = 4 if quick else 10
    ours, theirs = _host(n, blocks)
    m, mb = _pct(ours, 0.5), _pct(theirs, 0.5)
    p, pb = _pct(ours, 0.99), _pct(theirs, 0.99)
    rows = [
        dict(benchmark="C ISR host (ctypes)", figure="median, loop closed", value=m, unit="us",
             baseline="Python ISR (firmware.isr)", baseline_value=mb, ratio=mb / m,
             note=f"{n} calls each in {blocks} alternating blocks, same frames, outputs compared"),
        dict(benchmark="C ISR host (ctypes)", figure="p99, loop closed", value=p, unit="us",
             baseline="Python ISR (firmware.isr)", baseline_value=pb, ratio=pb / p, note=""),
    ]
    return rows + _target(load_machine(DEFAULT_MACHINE).crank_encoder.pulses_per_rev)


if __name__ == "__main__":  # pragma: no cover
    for row in run():
        print(row)
