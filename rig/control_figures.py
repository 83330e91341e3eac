"""Servo-effort figures of a run: torque against the clamp and the plan, chatter.

From the plant's per-pulse truth trace (``servo_torque_nm``, crank count
``k``; the first 100 ms, the amplifier catching the slider at power-up, are
left out as in rig/analysis.py) and the image's working window:

* ``peak_torque_nm`` / ``_pct_rated``: max |T| over the run.
* ``clamp_pulses``: pulses with |T| >= CLAMP_FRACTION x the servo's maximum
  torque (the amplifier's speed loop saturates its torque command at the
  maximum; the current loop's lag leaves the actual torque just under it),
  and ``clamp_pulses_per_cycle``; ``above_90pct_max_pulses`` likewise.
* ``chatter_nm``: the rms of the tick-to-tick torque change
  T(p) - T(p-1) over consecutive pulses both inside the working window.
* ``plan_peak_torque_nm``: the planner's kineto-static prediction at the
  run's speed, per pulse of the table (``Plan.torque_pulse_nm``);
  ``peak_over_plan_pct_rated`` = (peak - plan) / rated x 100
  (the target is <= 50).
"""

from __future__ import annotations

import numpy as np

CLAMP_FRACTION = 0.98


def window_mask(k: np.ndarray, image) -> np.ndarray:
    a, b = image.window_start_k, image.window_end_k
    return (k >= a) & (k <= b) if a <= b else (k >= a) | (k <= b)


def torque_figures(trace: dict, image, machine, plan=None) -> dict:
    t = trace["t_s"]
    if not len(t):
        return {}
    after = t >= t[0] + 0.1
    tq = np.asarray(trace["servo_torque_nm"], float)
    k = np.asarray(trace["k"], np.int64)
    rated, tmax = machine.servo.rated_torque_nm, machine.servo.max_torque_nm
    n = machine.crank_encoder.pulses_per_rev
    a = np.abs(tq[after])
    win = window_mask(k, image) & after
    both = win[1:] & win[:-1]
    d = np.diff(tq)[both]
    cycles = max(after.sum() / n, 1e-9)
    out = {
        "peak_torque_nm": float(a.max()) if len(a) else 0.0,
        "peak_torque_pct_rated": float(a.max() / rated * 100.0) if len(a) else 0.0,
        "clamp_threshold_nm": CLAMP_FRACTION * tmax,
        "clamp_pulses": int((a >= CLAMP_FRACTION * tmax).sum()),
        "clamp_pulses_per_cycle": float((a >= CLAMP_FRACTION * tmax).sum() / cycles),
        "above_90pct_max_pulses": int((a >= 0.9 * tmax).sum()),
        "chatter_nm": float(np.sqrt(np.mean(d * d))) if len(d) else 0.0,
        "window_peak_torque_nm": float(np.abs(tq[win]).max()) if win.any() else 0.0,
    }
    if plan is not None:
        pp = float(np.abs(plan.torque_pulse_nm).max())
        out["plan_peak_torque_nm"] = pp
        out["peak_over_plan_pct_rated"] = (out["peak_torque_nm"] - pp) / rated * 100.0
    return out
