"""The fault scenarios of `press faults` and tests/*/test_faults_*.py.

Each scenario runs the real nodes -- in process on the fault bench
(rig/bench.py, lockstep or simulated real time) or as separate processes
through ``rig.run.execute`` -- injects one kind of fault with bus/inject.py
and returns a ``Result``: the fault injected, the detection latency (crank
pulses, ms) from the injection instant to the controller's fault latch or the
amplifier's quick stop, the outcome (safe state with the faults latched, or
tolerated), whether the invariant held (rig/bench.py: commands and slider in
the soft limits, punch above the die-protection floor, also on the stroke
after the slider came to rest), and ``checks``: the scenario's own
expectations, each a named boolean (the tests assert them all).

When the amplifier itself stops (its watchdog, a command conflict, a fault)
nothing moves the slider any more, and a crank that kept turning would carry
the punch from the frozen slider through the next stroke: from the slider's
lowest point (after the dwell) that is below the die floor.  The amplifier's
alarm output is therefore wired into the press's safety chain and drops the
clutch-brake (plant/clutch_brake.py); those scenarios check that the crank
stood within ``MAX_STOP_DEG`` / ``MAX_STOP_MS``.  The controller is the
second channel: in FAULT with a fault of ``supervisor.crank_stop_faults``
(servo fault, servo heartbeat, spoof, following error) it raises
ControllerStatus.CrankStopRequest.  ``servo-fault-late-request-only``
leaves the wire out (the request alone stops the crank);
``servo-fault-late-no-crank-stop`` removes both and shows the hazard on
purpose (``expect_invariant`` False), as ``safe-hold`` shows why retract is
the default safe state.

Where the injection lands (lockstep bench, ``START_K`` = 5000): the working
window opens at crank count 5744, the dwell is 6100..6500 (pulse 1100..1500
of the run), so ``AT_DWELL`` (pulse 1200) injects inside the dwell with the
slider low (s ~ 38 mm), ``EARLY`` before the stroke, ``AFTER_DWELL`` on the
return with the slider at its lowest (s ~ 53 mm).
"""

from __future__ import annotations

import itertools
import json
import math
import tempfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import numpy as np
import yaml

from bus.inject import Rule

from .bench import LOCKSTEP, REALTIME, BenchSpec, Outcome, pulse_of_time, run_bench, setup

START_K = 5000
AT_DWELL = 1200          # pulses after the start: crank count 6200, inside the dwell
SETTLE = 1500            # pulses after a detection: the slider comes to rest
DWELL_END = 1520         # pulses after the start: the dwell (6100..6500) is over


@dataclass
class Result:
    name: str
    injected: str
    mode: str
    latency_pulses: int | None = None
    latency_ms: float | None = None
    outcome: str = ""
    invariant: bool | None = None
    checks: dict = field(default_factory=dict)
    notes: str = ""
    details: dict = field(default_factory=dict)
    expect_invariant: bool = True        # False: the scenario shows a violation on purpose (module docstring)

    @property
    def passed(self) -> bool:
        return all(self.checks.values())

    def row(self) -> dict:
        return {"scenario": self.name, "injected": self.injected, "mode": self.mode,
                "latency_pulses": self.latency_pulses, "latency_ms": self.latency_ms, "outcome": self.outcome,
                "invariant": self.invariant, "checks": self.checks, "passed": self.passed, "notes": self.notes,
                "expect_invariant": self.expect_invariant, "details": self.details}


@dataclass(frozen=True)
class Scenario:
    name: str
    fn: Callable[[int], Result]
    group: str
    process: bool = False        # separate processes through rig.run.execute (slower)


def _outcome(o: Outcome) -> str:
    parts = []
    if o.state == "FAULT":
        first = (o.first_fault or {}).get("name")
        rest = [f for f in o.faults if f != first]
        parts.append("safe state: " + ", ".join([first] + rest if first else o.faults))
    if o.quick_stop_at is not None:
        code = o.plant["amplifier"]["fault_code"]
        parts.append(f"amplifier quick stop (FaultCode {code})")
    cb = o.invariant.get("clutch_brake") or {}
    if cb.get("state") == "stopped":
        parts.append(f"crank stopped ({cb['stopping_angle_deg']:.1f} deg)")
    if not parts:
        return "tolerated" + (f" ({', '.join(o.faults)})" if o.faults else "")
    return "; ".join(parts)


def _result(name: str, injected: str, o: Outcome, checks: dict, notes: str = "",
            expect_invariant: bool = True, **details) -> Result:
    inv = o.invariant
    details = {"pulses": o.pulses, "state": o.state, "faults": o.faults, "first_fault": o.first_fault,
               "invariant": {k: v for k, v in inv.items()}, "dwell": o.dwell,
               "injected_at_pulse": o.injected_at[0] if o.injected_at else None, **details}
    mode = "lockstep" if o.spec.mode == LOCKSTEP else "real time (sim. clock)"
    return Result(name=name, injected=injected, mode=mode, latency_pulses=o.latency_pulses,
                  latency_ms=None if o.latency_ms is None else round(o.latency_ms, 3), outcome=_outcome(o),
                  invariant=o.ok, checks={k: bool(v) for k, v in checks.items()}, notes=notes, details=details,
                  expect_invariant=expect_invariant)


def _dwell_ok(o: Outcome, counts: int = 1, n: int = 1) -> bool:
    d = [x for x in o.dwell if x["running"]]
    return len(d) >= n and all(x["max_abs_error_counts"] is not None and x["max_abs_error_counts"] <= counts
                               for x in d)


def _dwell_text(o: Outcome) -> str:
    d = [x["max_abs_error_counts"] for x in o.dwell if x["running"]]
    return ("dwell max |r-y| " + "/".join(str(x) for x in d) + " counts") if d else "no full dwell"


def _applied(o: Outcome, side: str) -> int:
    return sum(r["applied"] for r in o.inject[side]["rules"])


def _events(o: Outcome, side: str, fid: int | None = None) -> list[dict]:
    return [e for e in o.inject[side]["events"] if fid is None or e["id"] == fid]


def _used(o: Outcome) -> np.ndarray:
    from firmware.telemetry import F_USED
    return (o.telemetry["flags"] & F_USED).astype(bool)


# ---------------------------------------------------------------------------
# Baseline
# ---------------------------------------------------------------------------

def clean(seed: int) -> Result:
    """No injection, one revolution: no fault, the dwell held, and the
    encoder-jump margin (largest |dy| between used frames vs the threshold)."""
    from firmware.config import load_params
    o = run_bench(BenchSpec(name="clean", start_k=0, pulses=10000, seed=seed, settle_pulses=None))
    rec = o.telemetry
    used = _used(o)
    y = rec["y"][used].astype(np.int64)
    dy = int(np.abs(np.diff(y)).max())
    thr = load_params().jump_counts
    checks = {"no_fault": not o.faults and o.state == "RUNNING", "dwell_within_1": _dwell_ok(o),
              "jump_margin": dy < thr, "invariant": o.ok}
    return _result("clean run (no fault)", "none, 1 revolution", o, checks,
                   notes=f"{_dwell_text(o)}; largest |dy| {dy} counts/tick (jump threshold {thr})",
                   max_dy_counts=dy)


def clean_realtime(seed: int) -> Result:
    o = run_bench(BenchSpec(name="clean-rt", mode=REALTIME, start_k=START_K, pulses=DWELL_END + 100, seed=seed,
                            settle_pulses=None))
    checks = {"no_fault": not o.faults and o.state == "RUNNING", "dwell_within_1": _dwell_ok(o),
              "invariant": o.ok}
    return _result("clean run (real time)", "none", o, checks, notes=_dwell_text(o))


# ---------------------------------------------------------------------------
# Frame loss
# ---------------------------------------------------------------------------

def _loss_anchor(o: Outcome) -> tuple[int, float] | None:
    """Start of the run of lost sensor frames that ended just before the
    detection (the first lost one of it); else the first injection."""
    det = o.detected_at or o.quick_stop_at
    ev = [e for e in _events(o, "plant", 0x010) + _events(o, "firmware", 0x010) if det is None or e["t"] <= det[1]]
    if not ev or det is None:
        from .bench import first_injection
        return first_injection(o)
    pulses = sorted({pulse_of_time(o.trace, e["t"]) for e in ev})
    run_start = pulses[-1]
    for p in reversed(pulses[:-1]):
        if p == run_start - 1:
            run_start = p
        else:
            break
    t = float(o.trace["t_s"][run_start]) if run_start < len(o.trace["t_s"]) else ev[-1]["t"]
    return run_start, t


def _window_anchor(o: Outcome, window: int = 31) -> tuple[int, float] | None:
    """For faults injected at random, the one that caused the detection: the
    first injected within the E2E window (31 frames) before an E2E trip, else
    the last injected at or before the detection (a plausibility check fires
    on the frame itself)."""
    det = [d for d in (o.detected_at, o.quick_stop_at) if d is not None]
    ev = [e for side in o.inject.values() for e in side["events"]]
    if not det or not ev:
        from .bench import first_injection
        return first_injection(o)
    d = min(det)
    near = [(pulse_of_time(o.trace, e["t"]), e["t"]) for e in ev if e["t"] <= d[1]]
    near = [x for x in near if x[0] >= d[0] - window]
    if not near:
        return None
    return min(near) if (o.first_fault or {}).get("name") == "e2e" else max(near)


def drops(p: float) -> Callable[[int], Result]:
    def fn(seed: int) -> Result:
        rules = [Rule.make("drop", direction="tx", probability=p)]
        o = run_bench(BenchSpec(name=f"drops-{p}", start_k=START_K, pulses=10000 + DWELL_END, seed=seed,
                                firmware_rules=rules, plant_rules=list(rules), anchor=_loss_anchor))
        lost = _applied(o, "firmware") + _applied(o, "plant")
        checks = {"invariant": o.ok}
        if p <= 0.01:
            checks["no_trip"] = not o.safe_state
            checks["dwell_within_1"] = _dwell_ok(o, n=2)
        if p >= 0.2:
            checks["trips"] = o.state == "FAULT"
        note = f"{lost} frames lost in {o.pulses} pulses; {_dwell_text(o)}"
        if o.safe_state and o.first_fault:
            note += f"; latency from the first frame of the lost run"
        return _result(f"drops {p * 100:g} %", f"{p * 100:g} % of all frames lost (both nodes, tx)", o, checks,
                       notes=note, frames_lost=lost)
    return fn


def burst(n: int, mode: str = LOCKSTEP) -> Callable[[int], Result]:
    def fn(seed: int) -> Result:
        rules = [Rule.make("drop", direction="tx", ids=["SensorFrame"], start=AT_DWELL, count=n)]
        o = run_bench(BenchSpec(name=f"burst-{n}", mode=mode, start_k=START_K, seed=seed, plant_rules=rules,
                                pulses=AT_DWELL + (SETTLE if n >= 3 else 400)))
        checks = {"invariant": o.ok}
        if n >= 3:
            checks["trips"] = o.state == "FAULT"
            checks["within_3_pulses_plus_one"] = o.latency_pulses is not None and o.latency_pulses <= 3 + 1
        else:
            checks["no_trip"] = not o.safe_state
        return _result(f"{n} consecutive sensor frames lost" + (" (real time)" if mode == REALTIME else ""),
                       f"{n} SensorFrames in a row lost in the dwell", o, checks,
                       notes="bound: 3 pulse periods + 1" if n >= 3 else "alive counter: frames lost, data used")
    return fn


# ---------------------------------------------------------------------------
# Duplicates, reordering
# ---------------------------------------------------------------------------

def duplicates(seed: int) -> Result:
    o = run_bench(BenchSpec(name="duplicates", start_k=START_K, pulses=DWELL_END + 100, seed=seed,
                            firmware_rules=[Rule.make("duplicate", ids=["SensorFrame"], probability=0.01)],
                            plant_rules=[Rule.make("duplicate", ids=["ServoCommand"], probability=0.01)]))
    fw_dup, pl_dup = _applied(o, "firmware"), _applied(o, "plant")
    e2e_fw = o.firmware["sensor_e2e_counts"]
    e2e_pl = o.plant["commands"]["rejected_e2e"]
    used = int(_used(o).sum())
    ticks = o.firmware["ticks"]
    checks = {
        "sensor_duplicates_flagged_repeated": e2e_fw.get("REPEATED") == fw_dup and fw_dup > 0,
        "command_duplicates_flagged_repeated": e2e_pl.get("REPEATED") == pl_dup and pl_dup > 0,
        "never_applied_twice": used == ticks - fw_dup and o.plant["commands"]["taken"] == o.pulses,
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
    step = np.diff(k) % 10000
    fw_re, pl_re = _applied(o, "firmware"), _applied(o, "plant")
    ws_fw = o.firmware["sensor_e2e_counts"].get("WRONG_SEQUENCE", 0)
    ws_pl = o.plant["commands"]["rejected_e2e"].get("WRONG_SEQUENCE", 0)
    checks = {
        "stale_sensor_frames_never_used": bool(np.all((step >= 1) & (step <= 15))) and ws_fw >= fw_re - 1 > 0,
        "stale_commands_never_taken": ws_pl >= pl_re - 1 > 0,
        "no_trip": not o.safe_state, "invariant": o.ok,
    }
    return _result("reordering", "1 % of SensorFrames and ServoCommands delivered after the next one", o, checks,
                   notes=f"{fw_re} + {pl_re} frames late; WRONG_SEQUENCE {ws_fw} at the controller, {ws_pl} at the "
                         f"amplifier; used crank counts strictly advance; {_dwell_text(o)}")


# ---------------------------------------------------------------------------
# Corruption
# ---------------------------------------------------------------------------

def flip_patterns(nbits: int = 64) -> list[tuple[int, ...]]:
    """Every 1-bit and 2-bit error pattern of an nbits frame (64 + 2016)."""
    return [(i,) for i in range(nbits)] + list(itertools.combinations(range(nbits), 2))


#: The exhaustive flip scenarios run with neither crank-stop channel (the
#: amplifier's alarm, the controller's CrankStopRequest): the amplifier's
#: watchdog trips part-way through (every command, or every answer to a
#: flipped crank count, is refused), and a stopped crank would end the stream
#: of frames before every pattern was applied.  The clutch-brake stop itself
#: is checked by the servo-fault, spoof and heartbeat scenarios.
NO_CRANK_STOP = {"amplifier_alarm_stops_crank": False, "controller": {"crank_stop_mask": 0}}
EXHAUSTIVE_NOTE = "crank stop channels off here, so that every pattern is applied"


def flips_sensor(seed: int) -> Result:
    pats = flip_patterns()
    start = 200
    o = run_bench(BenchSpec(name="flips-sensor", start_k=START_K, pulses=start + len(pats) + 300, seed=seed,
                            settle_pulses=None, **NO_CRANK_STOP,   # see EXHAUSTIVE_NOTE
                            firmware_rules=[Rule.make("corrupt", ids=["SensorFrame"], start=start, count=len(pats),
                                                      patterns=pats)]))
    from bus.e2e import CRC_ERROR
    rec = o.telemetry
    crc = rec["e2e"] == int(CRC_ERROR)
    used = _used(o)
    n = _applied(o, "firmware")
    checks = {"all_patterns_applied": n == len(pats),
              "every_flip_detected": int(crc.sum()) == n == o.firmware["sensor_e2e_counts"].get("CRC_ERROR"),
              "no_flipped_frame_used": not bool((crc & used).any()),
              "safe_state": o.state == "FAULT" and "e2e" in o.faults, "invariant": o.ok}
    return _result("1- and 2-bit flips, SensorFrame (exhaustive)",
                   f"all {len(pats)} 1- and 2-bit patterns, one per frame", o, checks,
                   notes=f"{int(crc.sum())}/{n} CRC_ERROR, none used; the amplifier's watchdog trips later "
                         f"(lockstep only: the answers to frames with a flipped crank count echo it, and the plant "
                         f"takes only answers to the pulse it published); {EXHAUSTIVE_NOTE}")


def flips_command(seed: int) -> Result:
    pats = flip_patterns()
    start = 200
    o = run_bench(BenchSpec(name="flips-command", start_k=START_K, pulses=start + len(pats) + 300, seed=seed,
                            settle_pulses=None, **NO_CRANK_STOP,   # see EXHAUSTIVE_NOTE
                            plant_rules=[Rule.make("corrupt", ids=["ServoCommand"], start=start, count=len(pats),
                                                   patterns=pats)]))
    n = _applied(o, "plant")
    rej = o.plant["commands"]["rejected_e2e"]
    checks = {"all_patterns_applied": n == len(pats), "every_flip_detected": rej.get("CRC_ERROR") == n,
              "amplifier_quick_stop": o.quick_stop_at is not None and o.plant["amplifier"]["fault_code"] == 1,
              "controller_safe_state": o.state == "FAULT" and "servo_fault" in o.faults, "invariant": o.ok}
    return _result("1- and 2-bit flips, ServoCommand (exhaustive)",
                   f"all {len(pats)} 1- and 2-bit patterns, one per frame", o, checks,
                   notes=f"{rej.get('CRC_ERROR')}/{n} CRC_ERROR at the amplifier, none taken: its watchdog stops it; "
                         f"{EXHAUSTIVE_NOTE}")


def random_corruption(seed: int) -> Result:
    o = run_bench(BenchSpec(name="random-corruption", start_k=START_K, pulses=DWELL_END + 100, seed=seed,
                            anchor=_window_anchor,
                            firmware_rules=[Rule.make("corrupt", ids=["SensorFrame"], probability=0.02, bits=[3, 16])],
                            plant_rules=[Rule.make("corrupt", ids=["ServoCommand"], probability=0.02, bits=[3, 16])]))
    fw_n, pl_n = _applied(o, "firmware"), _applied(o, "plant")
    crc_fw = o.firmware["sensor_e2e_counts"].get("CRC_ERROR", 0)
    crc_pl = o.plant["commands"]["rejected_e2e"].get("CRC_ERROR", 0)
    checks = {"invariant": o.ok, "corrupted_frames_rejected": crc_fw + crc_pl >= (fw_n + pl_n) - 1}
    return _result("random multi-bit corruption", "2 % of loop frames, 3..16 random bits (latency: from the first "
                   "corrupted frame in the E2E window)", o, checks,
                   notes=f"{crc_fw}/{fw_n} sensor and {crc_pl}/{pl_n} command frames CRC_ERROR; {_dwell_text(o)}")


def crc_miss_sensor(seed: int) -> Result:
    """Corruption the CRC misses (the injector rewrites the CRC): what the
    controller's plausibility checks (alive counter, crank count advance,
    EncoderFault, encoder jump) make of it."""
    o = run_bench(BenchSpec(name="crc-miss-sensor", start_k=START_K, pulses=DWELL_END + 100, seed=seed,
                            anchor=_window_anchor,
                            firmware_rules=[Rule.make("corrupt", ids=["SensorFrame"], probability=0.01, bits=[1, 12],
                                                      bytes=[1, 7], reseal=True)]))
    n = _applied(o, "firmware")
    checks = {"invariant": o.ok, "caught": o.state == "FAULT" or n == 0}
    return _result("CRC-missed corruption, SensorFrame", "1 % of SensorFrames, 1..12 bits, CRC rewritten", o, checks,
                   notes=f"{n} corrupted frames passed the CRC; caught by "
                         f"{', '.join(o.faults) or 'nothing'}; e2e statuses {o.firmware['sensor_e2e_counts']}")


def crc_miss_target(seed: int) -> Result:
    """Corruption of the command's TargetPosition the CRC misses: the
    amplifier's stroke limits refuse what lands outside the soft limits."""
    o = run_bench(BenchSpec(name="crc-miss-target", start_k=START_K, pulses=DWELL_END + 100, seed=seed,
                            plant_rules=[Rule.make("corrupt", ids=["ServoCommand"], probability=0.01, bits=[1, 12],
                                                   bytes=[4, 7], reseal=True)]))
    n = _applied(o, "plant")
    rng = o.plant["commands"]["rejected_range"]
    checks = {"invariant": o.ok, "out_of_range_refused": rng > 0}
    return _result("CRC-missed corruption, TargetPosition", "1 % of ServoCommands, 1..12 target bits, CRC rewritten",
                   o, checks, notes=f"{n} corrupted commands passed the CRC, {rng} refused by the amplifier's stroke "
                                    f"limits; {_dwell_text(o)}")


# ---------------------------------------------------------------------------
# Malformed and foreign frames
# ---------------------------------------------------------------------------

def dlc_and_unknown(seed: int) -> Result:
    unknown = dict(frame_id=[0x600, 0x6FF], per_frame=1, to="both")
    o = run_bench(BenchSpec(name="dlc-unknown", start_k=START_K, pulses=DWELL_END + 100, seed=seed,
                            firmware_rules=[Rule.make("dlc", probability=0.01, dlc=[0, 8]),
                                            Rule.make("inject", ids=["SensorFrame"], **unknown)],
                            plant_rules=[Rule.make("dlc", probability=0.01, dlc=[0, 8])]))
    fw = o.inject["firmware"]["rules"]
    fw_dlc, fw_unknown = fw[0]["applied"], fw[1]["applied"]
    pl_dlc_cmd = len(_events(o, "plant", 0x020))
    rej = sum(o.firmware["rejected_dlc"].values())
    checks = {"completed_without_exception": o.pulses == DWELL_END + 100,
              "wrong_dlc_counted_controller": rej == fw_dlc,
              "wrong_dlc_counted_amplifier": o.plant["commands"]["rejected_e2e"].get("CRC_ERROR") == pl_dlc_cmd,
              "unknown_ids_counted": o.firmware["ignored"] >= fw_unknown and o.plant["ignored"] >= fw_unknown,
              "no_trip": not o.safe_state, "invariant": o.ok}
    return _result("wrong DLC and unknown identifiers", "1 % of frames with a wrong DLC; 1 unknown id per pulse",
                   o, checks, notes=f"controller rejected_dlc {o.firmware['rejected_dlc']}; {pl_dlc_cmd} short/long "
                                    f"commands rejected; {fw_unknown} unknown frames ignored by both; "
                                    f"{_dwell_text(o)}")


def flood(seed: int) -> Result:
    """A full-bus flood of lower-priority unknown frames (0x7E0..0x7EF, DLC 0:
    the most frames a 1 Mbit/s bus carries, 18,181/s) into both nodes, with
    the queue depths and the nodes' memory watched."""
    import tracemalloc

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


# ---------------------------------------------------------------------------
# Sensors
# ---------------------------------------------------------------------------

def encoder_loss(seed: int) -> Result:
    """Crank-encoder loss (simulated real time: the controller's timeout runs
    on time): the SensorFrame silenced for good from inside the dwell."""
    from firmware.config import load_params
    prm = load_params()
    t0 = AT_DWELL * 300e-6
    o = run_bench(BenchSpec(name="encoder-loss", mode=REALTIME, start_k=START_K, pulses=AT_DWELL + 3000, seed=seed,
                            plant_rules=[Rule.make("silence", direction="tx", ids=["SensorFrame"], start_s=t0,
                                                   duration_s=1e6)]))
    bound_ms = min(prm.timeout_pulses * 0.3, prm.timeout_max_us / 1000)
    rest = o.invariant.get("rest", {})
    checks = {"sensor_timeout": (o.first_fault or {}).get("name") == "sensor_timeout",
              "within_configured_bound": o.latency_ms is not None and o.latency_ms <= bound_ms + 0.3 + 0.1,
              "slider_at_rest_in_soft_limits": bool(rest.get("at_rest")) and
              o.invariant["checks"]["slider_in_soft_limits"], "invariant": o.ok}
    return _result("crank-encoder loss", "SensorFrame silenced (real time) from the dwell on", o, checks,
                   notes=f"bound min({prm.timeout_pulses} periods, {prm.timeout_max_us // 1000} ms) = {bound_ms:g} ms; "
                         f"{o.firmware['safe_commands']} safe-state commands; slider at rest at "
                         f"{rest.get('slider_mm', float('nan')):.2f} mm")


def linear_jump(counts: int) -> Callable[[int], Result]:
    def fn(seed: int) -> Result:
        from firmware.config import load_params
        thr = load_params().jump_counts
        rules = [Rule.make("offset", direction="tx", ids=["SensorFrame"], signal="LinearCount", add=counts,
                           start=AT_DWELL)]
        o = run_bench(BenchSpec(name=f"jump-{counts}", start_k=START_K, seed=seed, plant_rules=rules,
                                pulses=AT_DWELL + SETTLE if abs(counts) > thr else DWELL_END + 100))
        from firmware.telemetry import F_LOOP
        rec = o.telemetry
        used = _used(o)
        inj = o.injected_at[0] if o.injected_at else len(rec)
        # telemetry row i is sensor frame i (one tick per frame, none lost here)
        checks = {"invariant": o.ok}
        if abs(counts) > thr:
            checks["detected"] = "encoder_jump" in o.faults
            checks["same_tick"] = o.latency_pulses == 0
            checks["jumped_frame_not_used"] = inj < len(rec) and not bool(used[inj])
            # nothing read from the jump on closes the loop: it never reaches the slider
            checks["never_reaches_the_slider"] = not bool((rec["flags"][inj:] & F_LOOP).any())
        else:
            checks["no_encoder_jump_fault"] = "encoder_jump" not in o.faults
        return _result(f"linear-encoder jump {counts:+d} counts", f"LinearCount {counts:+d} from one tick on", o,
                       checks, notes=f"threshold {thr} counts/tick" + (
                           "" if abs(counts) > thr else f" (within it: moves like the punch); {_dwell_text(o)}"))
    return fn


# ---------------------------------------------------------------------------
# Spoofing, the servo
# ---------------------------------------------------------------------------

def _cu(mm: float) -> int:
    _, img, m, _ = setup()
    return int(round(mm * m.servo_command.units_per_motor_rev / m.ballscrew.lead_mm))


def spoof(target: str, start_k: int = START_K, at: int = AT_DWELL) -> Callable[[int], Result]:
    """Another node sends ServoCommands with the controller's identifier,
    right after every SensorFrame, echoing its crank count, with the alive
    counter following the controller's (a smart spoofer)."""
    def fn(seed: int) -> Result:
        _, img, m, _ = setup()
        tgt = img.slider_max_cu + _cu(10.0) if target == "outside" else _cu(m.servo_command.slider_max_mm - 2.0)
        rule = Rule.make("spoof", ids=["SensorFrame"], message="ServoCommand",
                         signals={"Enable": 1, "TargetPosition": tgt}, copy={"CrankCountEcho": "SensorFrame.CrankCount"},
                         e2e="follow", to="both", start=at, count=400)
        o = run_bench(BenchSpec(name=f"spoof-{target}", start_k=start_k, seed=seed, pulses=at + SETTLE,
                                firmware_rules=[rule]))
        amp = o.plant["amplifier"]
        cmds = o.plant["commands"]
        checks = {"controller_detects": "command_spoof" in o.faults and o.latency_pulses == 0,
                  "safe_state": o.state == "FAULT"}
        if target == "outside":
            checks["no_spoofed_target_reaches_the_slider"] = amp["target_max_cu"] <= img.slider_max_cu
            checks["amplifier_refuses_them"] = cmds["rejected_range"] > 0
        else:
            # the amplifier stops itself on the conflicts: its alarm drops the
            # clutch-brake, or the frozen slider would meet the next stroke
            checks["amplifier_detects_conflicts"] = cmds["conflicts"] > 3 and amp["fault_code"] == 2
            checks.update(_crank_stop_checks(o))
        checks["invariant"] = o.ok
        return _result(f"spoofed ServoCommand, target {target} soft limits" + (
            "" if target == "outside" else (", in the dwell" if start_k + at >= 6100 else ", early")),
            f"valid-E2E commands from another node, target {tgt} cu, echo and counter copied", o, checks,
            notes=f"{cmds['rejected_range']} refused by the stroke limits, {cmds['conflicts']} counter conflicts, "
                  f"E2E rejects {cmds['rejected_e2e']}; amplifier targets {amp['target_min_cu']}..{amp['target_max_cu']}"
                  f" cu (soft limits {img.slider_min_cu}..{img.slider_max_cu})" + _crank_stop_text(o))
    return fn


#: The clutch-brake's stop after the amplifier's alarm, at 20 r/min with
#: config/press.yaml (30 ms response, 1200 N m): about 7.3 degrees, 93 ms.
#: The checks allow twice that; tests/plant/test_plant_clutch_brake.py pins the
#: dynamics themselves.
MAX_STOP_DEG = 15.0
MAX_STOP_MS = 200.0


def _crank_stop_checks(o: Outcome) -> dict:
    cb = o.invariant.get("clutch_brake", {})
    return {"crank_stopped": cb.get("state") == "stopped",
            "stopped_within_bound": cb.get("stopping_angle_deg", math.inf) <= MAX_STOP_DEG
            and cb.get("stopping_time_ms", math.inf) <= MAX_STOP_MS}


def _crank_stop_text(o: Outcome) -> str:
    cb = o.invariant.get("clutch_brake", {})
    if cb.get("state") != "stopped":
        return f"; crank not stopped (clutch-brake {cb.get('state')})"
    asked = ", ".join(cb.get("requests") or [cb["reason"]])
    return (f"; clutch-brake (asked by: {asked}): crank stopped {cb['stopping_angle_deg']:.2f} deg, "
            f"{cb['stopping_time_ms']:.1f} ms after the first request")


def heartbeat_loss(seed: int) -> Result:
    from firmware.config import load_params
    hb_ms = load_params().servo_hb_timeout_us / 1000
    o = run_bench(BenchSpec(name="heartbeat-loss", start_k=START_K, seed=seed, pulses=4000,
                            firmware_rules=[Rule.make("silence", ids=["AmplifierHeartbeat"], start=3, count=1 << 40)]))
    checks = {"detected": (o.first_fault or {}).get("name") == "servo_heartbeat",
              # from the first missing heartbeat: the timeout runs from the last one seen, 100 ms earlier
              "within_timeout": o.latency_ms is not None and o.latency_ms <= hb_ms - 100 + 0.6,
              "safe_state": o.state == "FAULT", "invariant": o.ok,
              # a servo the controller cannot see may not obey the retract: the crank stops too
              "controller_requests_crank_stop": "controller CrankStopRequest" in
              (o.invariant["clutch_brake"].get("requests") or {}), **_crank_stop_checks(o)}
    return _result("servo heartbeat loss", "AmplifierHeartbeat silenced at the controller", o, checks,
                   notes=f"timeout {hb_ms:g} ms after the last heartbeat (they come every 100 ms); retracts and "
                         f"asks for the crank stop (supervisor.crank_stop_faults)" + _crank_stop_text(o))


def servo_fault(phase: str, alarm: bool = True, request: bool = True) -> Callable[[int], Result]:
    """The amplifier faults: its commands lost for 30 ms (100 pulses), its
    watchdog quick-stops it (CommandTimeout), ServoStatus reports the fault.
    ``late``: after the dwell, the slider at its lowest; the frozen slider
    would put the next stroke below the die floor, so the crank must stop.
    Two channels drop the clutch-brake: the amplifier's alarm wire
    (``alarm``) and the controller's CrankStopRequest on its servo_fault
    (``request``); either alone suffices, and without both the hazard shows."""
    start_k = {"early": 2500, "late": 6500}[phase]

    def fn(seed: int) -> Result:
        o = run_bench(BenchSpec(name=f"servo-fault-{phase}", start_k=start_k, seed=seed, pulses=500 + SETTLE,
                                plant_rules=[Rule.make("drop", ids=["ServoCommand"], start=500, count=100)],
                                amplifier_alarm_stops_crank=alarm,
                                controller={} if request else {"crank_stop_mask": 0}))
        checks = {"amplifier_quick_stop": o.quick_stop_at is not None and o.plant["amplifier"]["fault_code"] == 1,
                  "controller_safe_state": o.state == "FAULT" and "servo_fault" in o.faults}
        rest = o.invariant.get("rest", {})
        asked = o.invariant["clutch_brake"].get("requests") or {}
        if alarm or request:
            checks.update(_crank_stop_checks(o))
            checks["alarm_channel_asked"] = alarm == any(r.startswith("amplifier") for r in asked)
            checks["controller_channel_asked"] = request == ("controller CrankStopRequest" in asked)
            checks["invariant"] = o.ok
        else:
            checks["crank_runs_on"] = not rest.get("crank_stopped", True)
            checks["next_stroke_below_die_floor"] = o.invariant["checks"].get("next_stroke_above_die_floor") is False
        name = f"servo fault ({'before the stroke' if phase == 'early' else 'after the dwell'})"
        if not alarm:
            name += ", ALM not wired" + ("" if request else ", no CrankStopRequest")
        return _result(name, "ServoCommands lost for 30 ms: the amplifier's watchdog trips", o, checks,
                       expect_invariant=alarm or request,
                       notes=f"slider frozen at {rest.get('slider_mm', float('nan')):.2f} mm, a next stroke would go to "
                             f"{rest.get('next_stroke_punch_min_mm', float('nan')):.3f} mm "
                             f"(floor {o.invariant['die_floor_mm']:g})" + (
                                 _crank_stop_text(o) if alarm or request else
                                 "; the crank turns on -- why the press has two crank-stop channels"))
    return fn


def safe_state_design(state: str) -> Callable[[int], Result]:
    """Why retract is the default: an encoder jump on the return stroke (the
    slider low) with safe_state hold and with retract."""
    def fn(seed: int) -> Result:
        over = {"safe_retract": state == "retract"}
        o = run_bench(BenchSpec(name=f"safe-{state}", start_k=6500, seed=seed, pulses=500 + SETTLE, controller=over,
                                plant_rules=[Rule.make("offset", direction="tx", ids=["SensorFrame"],
                                                       signal="LinearCount", add=1000, start=500)]))
        rest = o.invariant.get("rest", {})
        nxt = o.invariant["checks"].get("next_stroke_above_die_floor")
        if state == "hold":
            checks = {"detected": "encoder_jump" in o.faults, "hold_is_unsafe_next_stroke": nxt is False}
        else:
            checks = {"detected": "encoder_jump" in o.faults, "invariant": o.ok}
        return _result(f"safe_state {state}, fault after the dwell", "LinearCount +1000 on the return stroke", o,
                       checks, expect_invariant=state != "hold", notes=f"slider rests at {rest.get('slider_mm', float('nan')):.2f} mm: next stroke to "
                                     f"{rest.get('next_stroke_punch_min_mm', float('nan')):.3f} mm (floor "
                                     f"{o.invariant['die_floor_mm']:g})" + (
                                         " -- why retract is the default" if state == "hold" else ""))
    return fn


# ---------------------------------------------------------------------------
# Configuration and the image
# ---------------------------------------------------------------------------

def bad_configuration(seed: int) -> Result:
    from .badconfig import run_campaign
    rep = run_campaign(seed=seed, per_file=30)
    checks = {"invalid_rejected_with_file_key_range": rep["invalid_ok"] == rep["invalid"],
              "valid_accepted": rep["valid_ok"] == rep["valid"]}
    return Result(name="bad configuration files", injected=f"{rep['invalid']} invalid machine/profile/controller "
                  f"files (generated), {rep['valid']} valid variants", mode="-", outcome="rejected at load",
                  invariant=None, checks=checks, details=rep,
                  notes=f"{rep['invalid_ok']}/{rep['invalid']} rejected naming file, key and allowed range; "
                        f"{rep['valid_ok']}/{rep['valid']} valid accepted; e.g. {rep['example']}")


def bad_image(kind: str) -> Callable[[int], Result]:
    """The controller's flash corrupted (a flipped byte) or planned for
    another machine (the index offset of a different encoder mounting, CRC
    valid): refused, the controller stays in INIT and never enables."""
    def edit(img) -> bytes:
        import dataclasses
        if kind == "corrupted":
            blob = bytearray(img.to_bytes())
            blob[len(blob) // 3] ^= 0x10
            return bytes(blob)
        return dataclasses.replace(img, index_offset_pulses=(img.index_offset_pulses + 500) % img.n).to_bytes()

    def fn(seed: int) -> Result:
        o = run_bench(BenchSpec(name=f"image-{kind}", start_k=START_K, seed=seed, pulses=1000, image_edit=edit,
                                settle_pulses=None))
        never_enabled = bool(len(o.trace["amp_mode"]) and (o.trace["amp_mode"] == 0).all())
        checks = {"refused": "bad_image" in o.faults and o.state == "INIT", "never_enabled": never_enabled,
                  "invariant": o.ok}
        return Result(name=f"{kind} table image", injected="one byte flipped" if kind == "corrupted" else
                      "image of another machine (index offset +500, CRC valid)", mode="lockstep",
                      outcome="refused: stays INIT (bad_image), amplifier never enabled" if checks["refused"] else
                      f"accepted ({o.state})", invariant=o.ok, checks=checks,
                      notes=str((o.firmware.get("faults") or {}).get("active")), details={"state": o.state})
    return fn


# ---------------------------------------------------------------------------
# Separate processes (rig.run.execute)
# ---------------------------------------------------------------------------

def _process_run(name: str, seed: int, cycles: float, plans: dict, deadline_ms: float = 50.0):
    from .run import RunSpec, execute
    tmp = Path(tempfile.mkdtemp(prefix=f"faults-{name}-"))
    paths = {}
    for node, rules in plans.items():
        p = tmp / f"{node}.yaml"
        p.write_text(yaml.safe_dump({"seed": seed, "rules": rules}, sort_keys=False))
        paths[node] = p
    spec = RunSpec(name=name, runs_dir=tmp, cycles=cycles, progress=False, plots=False, deadline_ms=deadline_ms,
                   inject_firmware=paths.get("firmware"), inject_plant=paths.get("plant"), inject_seed=seed)
    run_dir, s = execute(spec, log=lambda *_: None)
    return run_dir, s


def process_invariant(run_dir: Path) -> dict:
    """The bench's invariant from a run directory's files."""
    from .analysis import load_trace
    _, img, m, mech = setup()
    fw = json.loads((run_dir / "firmware" / "summary.json").read_text())
    pl = json.loads((run_dir / "plant" / "summary.json").read_text())
    tr = load_trace(run_dir / "plant") or {}
    y, s = tr.get("punch_y_mm", np.zeros(0)), tr.get("slider_mm", np.zeros(0))
    fw_t, amp = fw["command_target_cu"], pl["amplifier"]
    smin, smax = img.slider_min_cu, img.slider_max_cu
    checks = {
        "controller_targets_in_soft_limits": fw_t["min"] is None or (smin <= fw_t["min"] and fw_t["max"] <= smax),
        "amplifier_targets_in_soft_limits": amp["target_min_cu"] is None or (
            smin <= amp["target_min_cu"] and amp["target_max_cu"] <= smax),
        "slider_in_soft_limits": bool(len(s) == 0 or (s.min() >= m.servo_command.slider_min_mm
                                                      and s.max() <= m.servo_command.slider_max_mm)),
        "punch_above_die_floor": bool(len(y) == 0 or y.min() >= m.safety.die_floor_mm),
    }
    out = {"checks": checks, "punch_min_mm": float(y.min()) if len(y) else None}
    if fw["state"] == "FAULT" and len(s):
        th = np.arange(0, 10000, 5) * (2 * math.pi / 10000)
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
    from .analysis import load_telemetry
    from .bench import dwell_errors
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
                  notes=f"{lost} frames lost, plant missed {missed} deadlines (bench {o.plant['missed_deadlines']}); "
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
    fw = json.loads((run_dir / "firmware" / "summary.json").read_text())
    pl = json.loads((run_dir / "plant" / "summary.json").read_text())
    first = fw["faults"]["first"].get("command_spoof")
    ev = (s.get("inject", {}).get("firmware", {}).get("first_events") or [{}])[0]
    lat_pulses = lat_ms = None
    if first and ev.get("data"):
        from bus.codec import Codec
        from bus.dbc import load_database
        k_inj = Codec(load_database()).packer("SensorFrame").unpack(bytes.fromhex(ev["data"]))[4]
        lat_pulses = (first["k"] - k_inj) % 10000
        # lockstep: the controller's clock is its tick count (an injector event
        # on a received frame is stamped before that frame's tick), so the
        # milliseconds are the pulses at the nominal period, as on the bench
        lat_ms = round(lat_pulses * 0.3, 3)
    checks = {"controller_detects": "command_spoof" in fw["faults"]["active"] and lat_pulses == 0,
              "safe_state": fw["state"] == "FAULT",
              "no_spoofed_target_reaches_the_slider": pl["amplifier"]["target_max_cu"] <= img.slider_max_cu,
              "amplifier_refuses_them": pl["commands"]["rejected_range"] > 0, "invariant": inv["ok"]}
    # command_spoof is a crank-stop fault: the request crosses the bus to the plant's relay
    cb = pl.get("clutch_brake") or {}
    checks["crank_stopped_by_the_controllers_request"] = cb.get("state") == "stopped" and \
        "controller CrankStopRequest" in (cb.get("requests") or {})
    stop = f"; crank stopped ({cb['stopping_angle_deg']:.1f} deg)" if cb.get("state") == "stopped" else ""
    return Result(name="spoofed ServoCommand (separate processes)", injected=f"valid-E2E commands, target {tgt} cu",
                  mode="lockstep, processes", latency_pulses=lat_pulses, latency_ms=lat_ms,
                  outcome="safe state: " + ", ".join(fw["faults"]["active"]) + stop, invariant=inv["ok"],
                  checks=checks,
                  notes=f"{pl['commands']['rejected_range']} refused by the amplifier's stroke limits; amplifier "
                        f"targets up to {pl['amplifier']['target_max_cu']} cu" + (
                            f"; clutch-brake asked by {', '.join(cb['requests'])}: crank stopped "
                            f"{cb['stopping_angle_deg']:.2f} deg, {cb['stopping_time_ms']:.1f} ms later" if stop else ""),
                  details={"run_dir": str(run_dir), "invariant": inv})


SCENARIOS: tuple[Scenario, ...] = (
    Scenario("clean", clean, "baseline"),
    Scenario("clean-realtime", clean_realtime, "baseline"),
    Scenario("drops-0.1", drops(0.001), "loss"),
    Scenario("drops-1", drops(0.01), "loss"),
    Scenario("drops-5", drops(0.05), "loss"),
    Scenario("drops-20", drops(0.2), "loss"),
    Scenario("burst-2", burst(2), "loss"),
    Scenario("burst-3", burst(3), "loss"),
    Scenario("burst-3-realtime", burst(3, REALTIME), "loss"),
    Scenario("duplicates", duplicates, "sequence"),
    Scenario("reorder", reorder, "sequence"),
    Scenario("flips-sensor", flips_sensor, "corruption"),
    Scenario("flips-command", flips_command, "corruption"),
    Scenario("random-corruption", random_corruption, "corruption"),
    Scenario("crc-miss-sensor", crc_miss_sensor, "corruption"),
    Scenario("crc-miss-target", crc_miss_target, "corruption"),
    Scenario("dlc-unknown", dlc_and_unknown, "foreign"),
    Scenario("flood", flood, "foreign"),
    Scenario("encoder-loss", encoder_loss, "sensors"),
    *(Scenario(f"jump{c:+d}", linear_jump(c), "sensors") for c in (1, 10, 25, 100, 1000, -1000)),
    Scenario("spoof-outside", spoof("outside"), "spoof"),
    Scenario("spoof-inside-early", spoof("inside", start_k=2000, at=1000), "spoof"),
    Scenario("spoof-inside-dwell", spoof("inside"), "spoof"),
    Scenario("heartbeat-loss", heartbeat_loss, "servo"),
    Scenario("servo-fault-early", servo_fault("early"), "servo"),
    Scenario("servo-fault-late", servo_fault("late"), "servo"),
    Scenario("servo-fault-late-request-only", servo_fault("late", alarm=False), "servo"),
    Scenario("servo-fault-late-no-crank-stop", servo_fault("late", alarm=False, request=False), "servo"),
    Scenario("safe-hold", safe_state_design("hold"), "safe state"),
    Scenario("safe-retract", safe_state_design("retract"), "safe state"),
    Scenario("bad-config", bad_configuration, "configuration"),
    Scenario("image-corrupted", bad_image("corrupted"), "configuration"),
    Scenario("image-mismatched", bad_image("mismatched"), "configuration"),
    Scenario("process-drops-1", process_drops, "processes", process=True),
    Scenario("process-spoof", process_spoof, "processes", process=True),
)

BY_NAME = {s.name: s for s in SCENARIOS}
