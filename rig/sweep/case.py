"""One sweep case: ``run_case(case) -> row``, a pure function of the case dict.

The case (rig/sweep/spec.py) carries the merged machine, profile and
controller contents, the crank speed, the fault plans and its seeds.
``run_case`` writes the contents into content-addressed files in a per-user
cache directory (``<tmp>/press-sweep-<uid>/<kind>-<sha256>.yaml``, written
atomically: worker processes share it), so the bench's plan cache
(rig/bench.py ``setup``, keyed by those paths) is a cache per (profile with
its rpm, machine) content hash; runs the in-process bench (rig/bench.py:
the real firmware and plant nodes, lockstep, deterministic) from the
machine's start pulse (crank count (start_crank_pulse - index_offset) mod N,
as `press run` starts) for ``cycles`` revolutions; and reduces the outcome to
one row:

    dwell_max_counts       max |r - y| of the controller (encoder counts) over the
                           counted dwells (after skip_cycles); *_per_cycle: every dwell
    truth_max_counts       the same for the true punch (counts of the linear encoder)
    peak_torque_nm/_pct    servo |torque| after the first 100 ms (the enable transient)
    torque_clamp_ms        time with |torque| >= 99 % of servo.max_torque_nm
    flywheel_drop_pct      (idle - min crank speed) / idle
    faults_latched (the controller's), state, amp_fault, crank_stopped, invariant_ok
    within                 the yield criterion: every counted dwell complete, RUNNING,
                           and its metric <= max_counts

An exception anywhere is caught: the row has status ``failed`` and the
error; ``wall_s`` is the case's own time inside the worker and ``cpu_s``
its processor time there (measurements, not results: not compared between
runs; on a shared machine wall_s - cpu_s is the time other jobs took).
"""

from __future__ import annotations

import functools
import hashlib
import math
import os
import socket
import tempfile
import time
from pathlib import Path

import numpy as np
import yaml

from bus.dbc import load_database
from bus.inject import plan_from_data
from rig.bench import BenchSpec, run_bench

#: columns that are measurements of the run, not results of the case
MEASURED = ("wall_s", "cpu_s", "worker")
#: the columns of each output (every row has them all, None where not computed)
OUTPUT_COLUMNS = {
    "dwell_max": ("dwell_max_counts", "dwell_max_per_cycle"),
    "truth_error": ("truth_max_counts", "truth_max_per_cycle"),
    "peak_torque": ("peak_torque_nm", "peak_torque_pct_rated"),
    "torque_clamp": ("torque_clamp_ms",),
    "flywheel_drop": ("flywheel_drop_pct",),
    "faults": ("faults_latched", "state", "amp_fault", "crank_stopped", "invariant_ok"),
}


@functools.lru_cache(maxsize=1)
def dbc():
    """The CAN database the fault plans are resolved with (loaded once per process)."""
    return load_database()


def cache_dir() -> Path:
    d = Path(tempfile.gettempdir()) / f"press-sweep-{os.getuid()}"
    d.mkdir(parents=True, exist_ok=True)
    return d


def materialise(kind: str, content: dict) -> Path:
    """The content as a YAML file named by its SHA-256 (written once, atomically)."""
    text = yaml.safe_dump(content, sort_keys=False)
    sha = hashlib.sha256(text.encode()).hexdigest()
    p = cache_dir() / f"{kind}-{sha[:32]}.yaml"
    if not p.exists():
        tmp = p.with_name(f"{p.name}.{os.getpid()}.tmp")
        tmp.write_text(text)
        os.replace(tmp, p)
    return p


def base_row(case: dict) -> dict:
    row = {"case": case["id"], "index": case["index"], "hash": case["hash"], "seed": case["seed"],
           "noise_seed": case["noise_seed"], "status": "running", "error": None}
    row.update(case["values"])
    for name in case["outputs"]:
        row.update(dict.fromkeys(OUTPUT_COLUMNS[name]))
    row["within"] = None
    return row


def run_case(case: dict) -> dict:
    t0, c0 = time.perf_counter(), time.process_time()
    row = base_row(case)
    try:
        row.update(_outputs(case, run_bench(bench_spec(case))))
        row["status"] = "ok"
    except Exception as exc:       # recorded; the sweep goes on
        msg = " ".join(f"{type(exc).__name__}: {exc}".split())
        row.update(status="failed", error=msg[:500], within=False)
    row["wall_s"] = time.perf_counter() - t0
    row["cpu_s"] = time.process_time() - c0
    row["worker"] = f"{socket.gethostname()}:{os.getpid()}"
    return row


def bench_spec(case: dict) -> BenchSpec:
    """The bench run of a case: its files materialised, its crank speed, fault rules and seeds."""
    m = case["machine"]
    n = m["crank_encoder"]["pulses_per_rev"]
    start_k = (m["simulation"]["start_crank_pulse"] - m["crank_encoder"]["index_offset_pulses"]) % n
    rules = {"firmware": [], "plant": []}
    for node, plan in (case["faults"] or {}).items():
        if node in rules:
            rules[node] = plan_from_data({"rules": plan["rules"]}, plan["path"], dbc()).rules
    spec = BenchSpec(
        name=case["id"], start_k=start_k, pulses=case["cycles"] * n, settle_pulses=None,
        firmware_rules=rules["firmware"], plant_rules=rules["plant"], seed=case["inject_seed"],
        noise_seed=case["noise_seed"],
        machine_path=str(materialise("machine", m)), profile_path=str(materialise("profile", case["profile"])),
        controller_path=str(materialise("controller", case["controller"])), rpm=case["rpm"],
    )
    return spec


def _outputs(case: dict, out) -> dict:
    m = case["machine"]
    want = set(case["outputs"])
    skip, cycles = case["skip_cycles"], case["cycles"]
    dw = out.dwell
    counted = dw[skip:]
    ctl = [d.get("max_abs_error_counts") for d in dw]
    tru = [d.get("truth_max_abs_error_counts") for d in dw]

    def worst(vals):
        vals = [v for v in vals if v is not None]
        return max(vals) if vals else None

    row: dict = {}
    dwell_max = worst(ctl[skip:])
    truth_max = worst(tru[skip:])
    if "dwell_max" in want:
        row["dwell_max_counts"] = dwell_max
        row["dwell_max_per_cycle"] = [int(v) if v is not None else None for v in ctl]
    if "truth_error" in want:
        row["truth_max_counts"] = truth_max
        row["truth_max_per_cycle"] = [float(v) if v is not None else None for v in tru]
    tr = out.trace
    t, tq = tr["t_s"], tr["servo_torque_nm"]
    if "peak_torque" in want:
        after = t >= t[0] + 0.1 if len(t) else t
        peak = float(np.abs(tq[after]).max()) if len(t) and after.any() else None
        row["peak_torque_nm"] = peak
        row["peak_torque_pct_rated"] = peak / m["servo"]["rated_torque_nm"] * 100.0 if peak is not None else None
    if "torque_clamp" in want:
        if len(t) > 1:
            dt = np.diff(t)
            on = np.abs(tq[:-1]) >= 0.99 * m["servo"]["max_torque_nm"]
            row["torque_clamp_ms"] = float(dt[on].sum() * 1e3)
        else:
            row["torque_clamp_ms"] = None
    if "flywheel_drop" in want:
        idle = case["rpm"] if case["rpm"] is not None else m["simulation"]["crank_speed_rpm"]
        row["flywheel_drop_pct"] = float((idle - tr["crank_rpm"].min()) / idle * 100.0) if len(t) else None
    if "faults" in want:
        row["faults_latched"] = ",".join(out.faults)
        row["state"] = out.state
        row["amp_fault"] = int(out.plant.amplifier.fault_code)
        row["crank_stopped"] = (out.invariant.get("clutch_brake") or {}).get("stopped_at_s") is not None
        row["invariant_ok"] = bool(out.ok)
    y = case["yield"]
    metric = dwell_max if y["metric"] == "dwell_max_counts" else truth_max
    row["within"] = bool(len(counted) == cycles - skip and all(d.get("running") for d in counted)
                         and metric is not None and math.isfinite(metric) and metric <= y["max_counts"])
    return row
