"""Malformed and foreign frames: wrong DLCs, unknown identifiers, a full-bus flood."""

from __future__ import annotations

import tracemalloc

from bus.inject import Rule

from ..bench import BenchSpec, frame_id, run_bench
from .common import DWELL_END, Result, START_K, _dwell_ok, _dwell_text, _events, _result



def dlc_and_unknown(seed: int) -> Result:
    unknown = dict(frame_id=[0x600, 0x6FF], per_frame=1, to="both")
    o = run_bench(BenchSpec(name="dlc-unknown", start_k=START_K, pulses=DWELL_END + 100, seed=seed,
                            firmware_rules=[Rule.make("dlc", probability=0.01, dlc=[0, 8]),
                                            Rule.make("inject", ids=["SensorFrame"], **unknown)],
                            plant_rules=[Rule.make("dlc", probability=0.01, dlc=[0, 8])]))
    fw = o.inject["firmware"]["rules"]
    fw_dlc, fw_unknown = fw[0]["applied"], fw[1]["applied"]
    pl_dlc_cmd = len(_events(o, "plant", frame_id("ServoCommand")))
    rej = sum(o.firmware.rejected_dlc.values())
    checks = {"completed_without_exception": o.pulses == DWELL_END + 100,
              "wrong_dlc_counted_controller": rej == fw_dlc,
              "wrong_dlc_counted_amplifier": o.plant.commands.rejected_e2e.get("CRC_ERROR") == pl_dlc_cmd,
              "unknown_ids_counted": o.firmware.ignored >= fw_unknown and o.plant.ignored >= fw_unknown,
              "no_trip": not o.safe_state, "invariant": o.ok}
    return _result("wrong DLC and unknown identifiers", "1 % of frames with a wrong DLC; 1 unknown id per pulse",
                   o, checks, notes=f"controller rejected_dlc {o.firmware.rejected_dlc}; {pl_dlc_cmd} short/long "
                                    f"commands rejected; {fw_unknown} unknown frames ignored by both; "
                                    f"{_dwell_text(o)}")


def flood(seed: int) -> Result:
    """A full-bus flood of lower-priority unknown frames (0x7E0..0x7EF, DLC 0:
    the most frames a 1 Mbit/s bus carries, 18,181/s) into both nodes, with
    the queue depths and the nodes' memory watched."""

    depth = {"firmware": 0, "plant": 0, "injector": 0}
    marks = {}

    def hook(b):
        for name, bus in (("firmware", b.fw_bus), ("plant", b.pl_bus)):
            q = getattr(bus.inner, "queue", None)
            if q is not None:
                depth[name] = max(depth[name], q.qsize())
            depth["injector"] = max(depth["injector"], len(bus._ready))
        p = b.plant.pulses_stepped
        if p == 550 and not tracemalloc.is_tracing():
            tracemalloc.start()
        if p in (600, 1100) and p not in marks and tracemalloc.is_tracing():
            marks[p] = tracemalloc.take_snapshot()
            if p == 1100:
                tracemalloc.stop()

    try:
        o = run_bench(BenchSpec(name="flood", start_k=START_K, pulses=1700, seed=seed, hook=hook,
                                firmware_rules=[Rule.make("inject", frame_id=[0x7E0, 0x7EF], dlc=0, flood=True,
                                                          to="both")]))
    finally:
        if tracemalloc.is_tracing():
            tracemalloc.stop()
    grown = None
    if 600 in marks and 1100 in marks:
        stats = marks[1100].compare_to(marks[600], "filename")
        skip = ("plant/trace.py", "plant/node.py", "tracemalloc")     # the truth trace and timing rows per pulse
        grown = sum(s.size_diff for s in stats if not any(x in s.traceback[0].filename for x in skip))
    n = o.inject["firmware"]["injected"]
    per_s = n / max(1e-9, float(o.trace["t_s"][-1] - o.trace["t_s"][0])) if len(o.trace["t_s"]) else 0
    checks = {"no_timeout_no_fault": not o.faults, "dwell_within_1": _dwell_ok(o),
              "queues_bounded": max(depth.values()) <= 64, "memory_bounded": grown is not None and grown < 256 * 1024,
              "invariant": o.ok}
    return _result("full-bus flood of unknown frames", "0x7E0..0x7EF, DLC 0, 18,181 frames/s (100 % of 1 Mbit/s)",
                   o, checks, notes=f"{n} frames ({per_s:.0f}/s simulated); deepest queue {max(depth.values())} frames;"
                                    f" memory +{(grown or 0) / 1024:.0f} KiB over 500 pulses; {_dwell_text(o)}",
                   queue_depth=depth, memory_growth_bytes=grown)
