"""No injection: the clean runs the other scenarios are read against."""

from __future__ import annotations

import numpy as np

from firmware.config import load_params

from ..bench import REALTIME, BenchSpec, run_bench
from .common import DWELL_END, Result, START_K, _dwell_ok, _dwell_text, _result, _used, revolution



def clean(seed: int) -> Result:
    """No injection, one revolution: no fault, the dwell held, and the
    encoder-jump margin (largest |dy| between used frames vs the threshold)."""
    o = run_bench(BenchSpec(name="clean", start_k=0, pulses=revolution(), seed=seed, settle_pulses=None))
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
