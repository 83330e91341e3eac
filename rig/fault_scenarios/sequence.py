"""Duplicated and reordered frames: the E2E alive counter flags them, none is applied twice or stale."""

from __future__ import annotations

import numpy as np

from bus.inject import Rule

from ..bench import BenchSpec, run_bench
from .common import DWELL_END, Result, START_K, _applied, _dwell_ok, _dwell_text, _result, _used, revolution



def duplicates(seed: int) -> Result:
    o = run_bench(BenchSpec(name="duplicates", start_k=START_K, pulses=DWELL_END + 100, seed=seed,
                            firmware_rules=[Rule.make("duplicate", ids=["SensorFrame"], probability=0.01)],
                            plant_rules=[Rule.make("duplicate", ids=["ServoCommand"], probability=0.01)]))
    fw_dup, pl_dup = _applied(o, "firmware"), _applied(o, "plant")
    e2e_fw = o.firmware.sensor_e2e_counts
    e2e_pl = o.plant.commands.rejected_e2e
    used = int(_used(o).sum())
    ticks = o.firmware.ticks
    checks = {
        "sensor_duplicates_flagged_repeated": e2e_fw.get("REPEATED") == fw_dup and fw_dup > 0,
        "command_duplicates_flagged_repeated": e2e_pl.get("REPEATED") == pl_dup and pl_dup > 0,
        "never_applied_twice": used == ticks - fw_dup and o.plant.commands.taken == o.pulses,
        "no_trip": not o.safe_state, "dwell_within_1": _dwell_ok(o), "invariant": o.ok,
    }
    return _result("duplicates", "1 % of SensorFrames and ServoCommands twice", o, checks,
                   notes=f"{fw_dup} + {pl_dup} duplicates, all REPEATED; {used} frames used of {ticks} received; "
                         f"{_dwell_text(o)}")


def reorder(seed: int) -> Result:
    o = run_bench(BenchSpec(name="reorder", start_k=START_K, pulses=DWELL_END + 100, seed=seed,
                            firmware_rules=[Rule.make("reorder", ids=["SensorFrame"], probability=0.01)],
                            plant_rules=[Rule.make("reorder", ids=["ServoCommand"], probability=0.01)]))
    rec = o.telemetry
    used = _used(o)
    k = rec["k"][used].astype(np.int64)
    step = np.diff(k) % revolution()
    fw_re, pl_re = _applied(o, "firmware"), _applied(o, "plant")
    ws_fw = o.firmware.sensor_e2e_counts.get("WRONG_SEQUENCE", 0)
    ws_pl = o.plant.commands.rejected_e2e.get("WRONG_SEQUENCE", 0)
    checks = {
        "stale_sensor_frames_never_used": bool(np.all((step >= 1) & (step <= 15))) and ws_fw >= fw_re - 1 > 0,
        "stale_commands_never_taken": ws_pl >= pl_re - 1 > 0,
        "no_trip": not o.safe_state, "invariant": o.ok,
    }
    return _result("reordering", "1 % of SensorFrames and ServoCommands delivered after the next one", o, checks,
                   notes=f"{fw_re} + {pl_re} frames late; WRONG_SEQUENCE {ws_fw} at the controller, {ws_pl} at the "
                         f"amplifier; used crank counts strictly advance; {_dwell_text(o)}")
