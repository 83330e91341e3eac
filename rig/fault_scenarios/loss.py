"""Frame loss: random drops on both nodes, bursts of lost SensorFrames, and the anchors latency is measured from."""

from __future__ import annotations

from typing import Callable

from bus.inject import Rule

from ..bench import LOCKSTEP, REALTIME, BenchSpec, run_bench
from .common import (AT_DWELL, DWELL_END, Result, SETTLE, START_K, _applied, _dwell_ok, _dwell_text, _loss_anchor,
                     _result, revolution)



def drops(p: float) -> Callable[[int], Result]:
    def fn(seed: int) -> Result:
        rules = [Rule.make("drop", direction="tx", probability=p)]
        o = run_bench(BenchSpec(name=f"drops-{p}", start_k=START_K, pulses=revolution() + DWELL_END, seed=seed,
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
            note += "; latency from the first frame of the lost run"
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
