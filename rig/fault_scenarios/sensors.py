"""Sensor faults: crank-encoder loss (simulated real time), linear-encoder jumps, a crank-count glitch."""

from __future__ import annotations

from typing import Callable

import can

from bus import e2e
from bus.codec import Codec
from bus.dbc import load_database
from bus.inject import Rule
from firmware.config import load_params
from firmware.supervisor import ARMED, CMD_RESET, CMD_START, FAULT, RUNNING, STATE_NAMES
from firmware.telemetry import F_LOOP

from ..bench import REALTIME, BenchSpec, run_bench
from .common import AT_DWELL, DWELL_END, Result, SETTLE, START_K, _dwell_text, _result, _used, period_us

#: crank-count glitch: the pulse of the one altered frame (before the working
#: window opens at pulse 744), the operator's FaultReset and Start after it
GLITCH_AT, RESET_AT, START_AT = 300, 400, 420
GLITCH_ADD = 500



def encoder_loss(seed: int) -> Result:
    """Crank-encoder loss (simulated real time: the controller's timeout runs
    on time): the SensorFrame silenced for good from inside the dwell."""
    prm = load_params()
    period_ms = period_us() / 1000
    t0 = AT_DWELL * (period_us() / 1e6)
    o = run_bench(BenchSpec(name="encoder-loss", mode=REALTIME, start_k=START_K, pulses=AT_DWELL + 3000, seed=seed,
                            plant_rules=[Rule.make("silence", direction="tx", ids=["SensorFrame"], start_s=t0,
                                                   duration_s=1e6)]))
    bound_ms = min(prm.timeout_pulses * period_ms, prm.timeout_max_us / 1000)
    rest = o.invariant.get("rest", {})
    checks = {"sensor_timeout": (o.first_fault or {}).get("name") == "sensor_timeout",
              "within_configured_bound": o.latency_ms is not None and o.latency_ms <= bound_ms + period_ms + 0.1,
              "slider_at_rest_in_soft_limits": bool(rest.get("at_rest")) and
              o.invariant["checks"]["slider_in_soft_limits"], "invariant": o.ok}
    return _result("crank-encoder loss", "SensorFrame silenced (real time) from the dwell on", o, checks,
                   notes=f"bound min({prm.timeout_pulses} periods, {prm.timeout_max_us // 1000} ms) = {bound_ms:g} ms; "
                         f"{o.firmware.safe_commands} safe-state commands; slider at rest at "
                         f"{rest.get('slider_mm', float('nan')):.2f} mm")


def linear_jump(counts: int) -> Callable[[int], Result]:
    def fn(seed: int) -> Result:
        thr = load_params().jump_counts
        rules = [Rule.make("offset", direction="tx", ids=["SensorFrame"], signal="LinearCount", add=counts,
                           start=AT_DWELL)]
        o = run_bench(BenchSpec(name=f"jump-{counts}", start_k=START_K, seed=seed, plant_rules=rules,
                                pulses=AT_DWELL + SETTLE if abs(counts) > thr else DWELL_END + 100))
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


def crank_glitch(seed: int) -> Result:
    """One SensorFrame whose CrankCount jumps by GLITCH_ADD, resealed (valid
    CRC, alive counter in sequence), then FaultReset and Start from the
    operator station.  The frame must not be used and latches
    SensorPlausibility at once; the crank is followed past it (the next frame
    is used, nothing re-referenced), so the reset re-arms, Start closes the
    loop and the dwell holds (docs/fault-scenarios.md, crank-count check)."""
    db = load_database()
    prot = e2e.protector_for(db, "OperatorCommand")
    op = Codec(db).packer("OperatorCommand")
    seen: dict = {}

    def operator(b, cmd: int) -> None:
        data = prot.seal(op.pack(0, 0, cmd, 0))
        b.pl_bus.send(can.Message(arbitration_id=op.frame_id, is_extended_id=False, data=data))

    def hook(b) -> None:
        p = b.plant.pulses_stepped
        if p == RESET_AT and "reset" not in seen:
            seen["before_reset"] = b.fw.sup.state
            operator(b, CMD_RESET)
            seen["reset"] = True
        elif p == RESET_AT + 1 and "after_reset" not in seen:
            seen["after_reset"] = b.fw.sup.state
            seen["flags_after_reset"] = b.fw.isr.faults.flags
        elif p == START_AT and "start" not in seen:
            operator(b, CMD_START)
            seen["start"] = True
        seen["resyncs"] = b.fw.isr.crank_resyncs

    rule = Rule.make("offset", ids=["SensorFrame"], signal="CrankCount", add=GLITCH_ADD, start=GLITCH_AT, count=1)
    o = run_bench(BenchSpec(name="crank-glitch", start_k=START_K, seed=seed, pulses=DWELL_END + 100,
                            settle_pulses=None, firmware_rules=[rule], hook=hook))
    used = _used(o)
    inj = o.injected_at[0] if o.injected_at else len(used)
    checks = {"applied_once": o.inject["firmware"]["rules"][0]["applied"] == 1,
              "detected_same_tick": (o.first_fault or {}).get("name") == "sensor_plausibility"
              and o.latency_pulses == 0,
              "glitch_frame_not_used": inj < len(used) and not bool(used[inj]),
              "next_frames_used": bool(used[inj + 1:RESET_AT].all()),
              "never_re_referenced": seen.get("resyncs") == 0,
              "fault_then_rearmed": seen.get("before_reset") == FAULT and seen.get("after_reset") == ARMED
              and seen.get("flags_after_reset") == 0,
              "running_again_no_fault": o.state == STATE_NAMES[RUNNING] and not o.faults,
              "dwell_within_1": _dwell_text(o) != "no full dwell" and all(
                  x["max_abs_error_counts"] is not None and x["max_abs_error_counts"] <= 1
                  for x in o.dwell if x["running"]),
              "invariant": o.ok}
    res = _result(f"crank-count glitch {GLITCH_ADD:+d}, FaultReset, Start",
                   f"one SensorFrame's CrankCount {GLITCH_ADD:+d} (CRC resealed, counter in sequence) at pulse "
                   f"{GLITCH_AT}; FaultReset at {RESET_AT}, Start at {START_AT}", o, checks,
                   notes=f"state before reset {STATE_NAMES[seen.get('before_reset', 0)]}, after "
                         f"{STATE_NAMES[seen.get('after_reset', 0)]}; {int(used[inj + 1:].sum())} of "
                         f"{len(used) - inj - 1} later frames used; re-referenced {seen.get('resyncs')} times; "
                         f"{_dwell_text(o)}")
    if checks["fault_then_rearmed"]:
        res.outcome = f"safe state: sensor_plausibility; FaultReset re-armed; {o.state} at the end"
    return res
