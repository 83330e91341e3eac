"""The separate-process runs (rig.run.execute) and the bench invariant read from a run directory."""

from __future__ import annotations

import tempfile
from pathlib import Path

import numpy as np
import yaml

from bus.codec import Codec
from bus.dbc import load_database
from bus.inject import Rule
from core.units import crank_angle_rad, crank_delta
from firmware.summary import FirmwareSummary
from plant.summary import PlantSummary

from ..analysis import load_telemetry, load_trace
from ..bench import FIRMWARE_IMPL, BenchSpec, dwell_errors, run_bench, setup
from ..run import RunSpec, execute
from .common import Result, _cu, period_us


def _process_run(name: str, seed: int, cycles: float, plans: dict, deadline_ms: float = 50.0):
    tmp = Path(tempfile.mkdtemp(prefix=f"faults-{name}-"))
    paths = {}
    for node, rules in plans.items():
        p = tmp / f"{node}.yaml"
        p.write_text(yaml.safe_dump({"seed": seed, "rules": rules}, sort_keys=False))
        paths[node] = p
    spec = RunSpec(name=name, runs_dir=tmp, cycles=cycles, progress=False, plots=False, deadline_ms=deadline_ms,
                   inject_firmware=paths.get("firmware"), inject_plant=paths.get("plant"), inject_seed=seed,
                   impl=FIRMWARE_IMPL.get())
    run_dir, s = execute(spec, log=lambda *_: None)
    return run_dir, s


def process_invariant(run_dir: Path) -> dict:
    """The bench's invariant from a run directory's files."""
    _, img, m, mech = setup()
    fw = FirmwareSummary.load(run_dir / "firmware" / "summary.json")
    pl = PlantSummary.load(run_dir / "plant" / "summary.json")
    tr = load_trace(run_dir / "plant") or {}
    y, s = tr.get("punch_y_mm", np.zeros(0)), tr.get("slider_mm", np.zeros(0))
    fw_t, amp = fw.command_target_cu, pl.amplifier
    smin, smax = img.slider_min_cu, img.slider_max_cu
    checks = {
        "controller_targets_in_soft_limits": fw_t.min is None or (smin <= fw_t.min and fw_t.max <= smax),
        "amplifier_targets_in_soft_limits": amp.target_min_cu is None or (
            smin <= amp.target_min_cu and amp.target_max_cu <= smax),
        "slider_in_soft_limits": bool(len(s) == 0 or (s.min() >= m.servo_command.slider_min_mm
                                                      and s.max() <= m.servo_command.slider_max_mm)),
        "punch_above_die_floor": bool(len(y) == 0 or y.min() >= m.safety.die_floor_mm),
    }
    out = {"checks": checks, "punch_min_mm": float(y.min()) if len(y) else None}
    if fw.state == "FAULT" and len(s):
        th = crank_angle_rad(np.arange(0, img.n, 5), img.n)
        y_next = float(mech.forward(th, np.full(len(th), float(s[-1]))).min())
        rpm = abs(float(tr["servo_rpm"][-1]))
        checks["slider_at_rest_in_safe_state"] = rpm < 1.0
        checks["next_stroke_above_die_floor"] = y_next >= m.safety.die_floor_mm
        out["rest"] = {"slider_mm": float(s[-1]), "servo_rpm": rpm, "next_stroke_punch_min_mm": y_next}
    out["ok"] = all(checks.values())
    return out


def process_drops(seed: int) -> Result:
    """1 % drops on both nodes, the real processes over the hub (lockstep,
    the plant's deadline 50 ms), 0.7 revolutions through the dwell."""
    rule = {"action": "drop", "direction": "tx", "probability": 0.01}
    run_dir, s = _process_run("drops", seed, 0.7, {"firmware": [rule], "plant": [rule]})
    inv = process_invariant(run_dir)
    inj = s.get("inject", {})
    lost = sum(r["applied"] for side in ("firmware", "plant") for r in inj.get(side, {}).get("rules", []))
    _, img, m, _ = setup()
    dwell = dwell_errors(img, load_telemetry(run_dir / "firmware"), {}, m)
    dw = [d["max_abs_error_counts"] for d in dwell if d["running"]]
    faults = ((s.get("firmware") or {}).get("faults") or {}).get("active")
    # the same on the in-process bench: the injectors decide alike, the telemetry matches
    # (unless a wall-clock deadline expired by itself on a loaded machine)
    rules = [Rule.make("drop", direction="tx", probability=0.01)]
    pulses = int(s.get("plant", {}).get("pulses") or 0)
    o = run_bench(BenchSpec(name="drops-1-bench", start_k=0, pulses=max(1, pulses), seed=seed, settle_pulses=None,
                            firmware_rules=rules, plant_rules=list(rules)))
    same_decisions = [[r["applied"] for r in inj.get(side, {}).get("rules", [])] for side in ("firmware", "plant")] \
        == [[r["applied"] for r in o.inject[side]["rules"]] for side in ("firmware", "plant")]
    rec = load_telemetry(run_dir / "firmware")
    n = min(len(rec), len(o.telemetry))
    same_records = int(sum(1 for i in range(n) if rec[i].tobytes() == o.telemetry[i].tobytes()))
    checks = {"completed": s.get("status") == "completed", "no_trip": not faults,
              "dwell_within_1": bool(dw) and max(dw) <= 1, "invariant": inv["ok"],
              "same_injector_decisions_as_the_bench": same_decisions}
    missed = s.get("plant", {}).get("missed_deadlines")
    return Result(name="drops 1 % (separate processes)", injected="1 % of all frames lost, both nodes (tx)",
                  mode="lockstep, processes", outcome="tolerated" if not faults else f"safe state: {faults}",
                  invariant=inv["ok"], checks=checks,
                  notes=f"{lost} frames lost, plant missed {missed} deadlines (bench {o.plant.missed_deadlines}); "
                        f"dwell max |r-y| {dw} counts; telemetry identical to the in-process bench in "
                        f"{same_records}/{n} ticks; seed {s.get('inject', {}).get('seed')}",
                  details={"run_dir": str(run_dir), "invariant": inv, "inject": inj, "same_records": same_records,
                           "records": n})


def process_spoof(seed: int) -> Result:
    _, img, _, _ = setup()
    tgt = img.slider_max_cu + _cu(10.0)
    rule = {"action": "spoof", "ids": ["SensorFrame"], "message": "ServoCommand",
            "signals": {"Enable": 1, "TargetPosition": tgt}, "copy": {"CrankCountEcho": "SensorFrame.CrankCount"},
            "e2e": "follow", "to": "both", "start": 2000, "count": 400}
    run_dir, s = _process_run("spoof", seed, 0.4, {"firmware": [rule]})
    inv = process_invariant(run_dir)
    fw = FirmwareSummary.load(run_dir / "firmware" / "summary.json")
    pl = PlantSummary.load(run_dir / "plant" / "summary.json")
    first = fw.faults["first"].get("command_spoof")
    ev = (s.get("inject", {}).get("firmware", {}).get("first_events") or [{}])[0]
    lat_pulses = lat_ms = None
    if first and ev.get("data"):
        k_inj = Codec(load_database()).packer("SensorFrame").unpack(bytes.fromhex(ev["data"]))[4]
        lat_pulses = crank_delta(first["k"], k_inj, img.n)
        # lockstep: the controller's clock is its tick count (an injector event
        # on a received frame is stamped before that frame's tick), so the
        # milliseconds are the pulses at the nominal period, as on the bench
        lat_ms = round(lat_pulses * (period_us() / 1000), 3)
    checks = {"controller_detects": "command_spoof" in fw.faults["active"] and lat_pulses == 0,
              "safe_state": fw.state == "FAULT",
              "no_spoofed_target_reaches_the_slider": pl.amplifier.target_max_cu <= img.slider_max_cu,
              "amplifier_refuses_them": pl.commands.rejected_range > 0, "invariant": inv["ok"]}
    # command_spoof is a crank-stop fault: the request crosses the bus to the plant's relay
    cb = pl.clutch_brake or {}
    checks["crank_stopped_by_the_controllers_request"] = cb.get("state") == "stopped" and \
        "controller CrankStopRequest" in (cb.get("requests") or {})
    stop = f"; crank stopped ({cb['stopping_angle_deg']:.1f} deg)" if cb.get("state") == "stopped" else ""
    return Result(name="spoofed ServoCommand (separate processes)", injected=f"valid-E2E commands, target {tgt} cu",
                  mode="lockstep, processes", latency_pulses=lat_pulses, latency_ms=lat_ms,
                  outcome="safe state: " + ", ".join(fw.faults["active"]) + stop, invariant=inv["ok"],
                  checks=checks,
                  notes=f"{pl.commands.rejected_range} refused by the amplifier's stroke limits; amplifier "
                        f"targets up to {pl.amplifier.target_max_cu} cu" + (
                            f"; clutch-brake asked by {', '.join(cb['requests'])}: crank stopped "
                            f"{cb['stopping_angle_deg']:.2f} deg, {cb['stopping_time_ms']:.1f} ms later" if stop else ""),
                  details={"run_dir": str(run_dir), "invariant": inv})
