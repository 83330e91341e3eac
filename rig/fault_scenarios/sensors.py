"""Sensor faults: crank-encoder loss (simulated real time), linear-encoder jumps."""

from __future__ import annotations

from typing import Callable

from bus.inject import Rule
from firmware.config import load_params
from firmware.telemetry import F_LOOP

from ..bench import REALTIME, BenchSpec, run_bench
from .common import AT_DWELL, DWELL_END, Result, SETTLE, START_K, _dwell_text, _result, _used, period_us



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
