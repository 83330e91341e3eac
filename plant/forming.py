"""Forming load: sheet forging, elastic-plastic, in series with the frame.

The blank's top surface is at y_top (paper Table 3 point 3, -783.1 mm).  Below
it the punch forges the blank: the force follows a flow curve of the plastic
penetration p,

    Y(p) = F_peak (p / p_full)^n,    p_full = y_top - full_depth (0.9 mm),

(contact area and work hardening growing together), and unloads elastically
with the stiffness k_e of blank and die set.  The frame and linkage (stiffness
k_f, plant/frame.py) are in series: under a force F the punch stands F / k_f
above where the rigid linkage would put it.  With the rigid punch height
y_rigid (the kinematics of theta1 and s) the rigid penetration is
P = y_top - y_rigid, and with k_s = 1 / (1/k_e + 1/k_f)

    F = k_s (P - p)                              (elastic, 0 <= F <= Y(p))

Steps at each amplifier sample (``Workpiece.force``; a return mapping):
  1. Trial F = k_s (P - p).  F <= 0: no contact, F = 0.
  2. F <= Y(p): elastic (loading below the flow curve, or unloading).
  3. Otherwise the blank flows: solve k_s (P - q) = Y(q) for the new plastic
     penetration q > p by Newton's method from q = p.  The function is
     concave and decreasing, so the first iterate lies at or beyond the root
     and the second converges back towards it from above (two iterations;
     the increments per sample are well below a micrometre).  F = k_s (P - q).
A new blank is laid in each cycle (``new_blank``, at TDC).
"""

from __future__ import annotations

import math
from dataclasses import dataclass


@dataclass(frozen=True)
class WorkpieceParams:
    y_top_mm: float
    p_full_mm: float
    peak_force_n: float
    exponent: float
    series_stiffness_n_per_mm: float     # k_s
    frame_stiffness_n_per_mm: float      # k_f (inf: rigid frame)

    @classmethod
    def from_machine(cls, machine, frame_stiffness_n_per_mm: float | None = None) -> "WorkpieceParams":
        wp = machine.workpiece
        kf = machine.frame.stiffness_kn_per_mm * 1e3 if frame_stiffness_n_per_mm is None else frame_stiffness_n_per_mm
        ke = wp.elastic_stiffness_kn_per_mm * 1e3
        ks = 1.0 / (1.0 / ke + 1.0 / kf)
        return cls(wp.top_surface_mm, wp.top_surface_mm - wp.full_depth_mm, wp.peak_force_kn * 1e3,
                   wp.hardening_exponent, ks, kf)

    def flow(self, p: float) -> float:
        """Y(p), N."""
        return self.peak_force_n * (p / self.p_full_mm) ** self.exponent if p > 0.0 else 0.0


class Workpiece:
    """The blank's plastic state."""

    def __init__(self, params: WorkpieceParams):
        self.p = params
        self.plastic_mm = 0.0
        self.yield_n = 0.0          # Y(plastic_mm)

    def new_blank(self) -> None:
        self.plastic_mm = 0.0
        self.yield_n = 0.0

    def force(self, y_rigid: float, commit: bool = True) -> float:
        """Punch force (N, upward on the punch) at the rigid punch height
        ``y_rigid`` (mm); ``commit`` False evaluates without flowing the blank
        (the partial step to a crank pulse)."""
        pp = self.p
        ks = pp.series_stiffness_n_per_mm
        P = pp.y_top_mm - y_rigid
        q = self.plastic_mm
        f = ks * (P - q)
        if f <= 0.0:
            return 0.0
        if f <= self.yield_n:
            return f
        n, fp, pf = pp.exponent, pp.peak_force_n, pp.p_full_mm
        for _ in range(2):
            y = fp * (q / pf) ** n if q > 0.0 else 0.0
            dy = n * y / q if q > 0.0 else 0.0
            q += (ks * (P - q) - y) / (ks + dy)
        f = ks * (P - q)
        if commit:
            self.plastic_mm = q
            self.yield_n = fp * (q / pf) ** n
        return f
