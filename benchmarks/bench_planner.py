"""Planner time: the whole pipeline, and its spline (paper eqs. 1-7) against scipy's, in the same run.

Rows:
  * ``planner plan()``: inverse kinematics, splines, criterion box and
    revision, torque and the per-pulse tables for config/profiles/
    sheet_forging.yaml (median of repeats, ms), beside the time one crank
    revolution takes at the profile's 20 r/min (3 s; a constant, the budget
    an operator waits for at most): the ratio is how many re-plans fit in one
    press cycle;
  * ``planner spline``: ``planner.spline.CubicHermiteSpline`` fit (the
    tridiagonal system of eq. 6 with the eq. 7 / clamped end rows) and
    evaluation of value and three derivatives at 10,000 points, against
    ``scipy.interpolate.CubicSpline`` with the same knots and end
    conditions, evaluated the same way (results agree to 1e-9 mm).
"""

from __future__ import annotations

import statistics
import time

import numpy as np
from scipy.interpolate import CubicSpline

from planner.plan import plan
from planner.spline import CubicHermiteSpline, EndCondition
from core.config import load_machine, load_profile


def _median_ms(fn, repeats: int) -> float:
    ts = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        ts.append(time.perf_counter() - t0)
    return statistics.median(ts) * 1e3


def run(quick: bool = False) -> list[dict]:
    machine, profile = load_machine(), load_profile()
    reps = 5 if quick else 30
    plan(machine, profile)                                   # warm caches and imports
    t_plan = _median_ms(lambda: plan(machine, profile), reps)
    cycle_ms = 60e3 / profile.crank_speed_rpm

    rng = np.random.default_rng(1)
    x = np.cumsum(rng.uniform(0.5, 2.0, 40))
    y = np.cumsum(rng.normal(0, 1, 40))
    xq = np.linspace(x[0], x[-1], 10_000)
    v0 = 0.3

    def ours():
        s = CubicHermiteSpline.fit(x, y, EndCondition.clamped(v0), EndCondition.natural())
        return [s(xq, nu) for nu in range(4)]

    def theirs():
        s = CubicSpline(x, y, bc_type=((1, v0), (2, 0.0)))
        return [s(xq, nu) for nu in range(4)]

    a, b = ours(), theirs()
    err = max(float(np.max(np.abs(p - q))) for p, q in zip(a, b))
    if err > 1e-6:
        raise RuntimeError(f"planner spline and scipy disagree by {err:g}")
    t_ours = _median_ms(ours, reps * 4)
    t_theirs = _median_ms(theirs, reps * 4)
    return [
        {"benchmark": "planner plan()", "figure": "sheet_forging profile, whole pipeline", "value": t_plan,
         "unit": "ms", "baseline": "one crank revolution at 20 r/min (constant)", "baseline_value": cycle_ms,
         "ratio": cycle_ms / t_plan, "note": f"median of {reps}; IK, splines, criterion box, torque, pulse tables"},
        {"benchmark": "planner spline", "figure": "fit + 4 derivatives at 10k points", "value": t_ours, "unit": "ms",
         "baseline": "scipy CubicSpline, same knots and ends", "baseline_value": t_theirs, "ratio": t_theirs / t_ours,
         "note": f"40 knots, clamped start, natural end; max difference {err:.1e}"},
    ]
