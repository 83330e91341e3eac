"""The desired punch trajectory y(theta1) from the profile's via points (§2.2-2.4).

Steps:
  1. Split the via points into sections at the dwell boundaries (Table 1:
     points 1-4, the dwell 4-5, points 5-8).
  2. Fit each non-dwell section with the paper's cubic spline (eqs. 1-7),
     crank angle in degrees as the abscissa.  Velocities and accelerations
     given in mm/s and mm/s^2 become mm/deg and mm/deg^2 at the profile's
     crank speed (constant crank speed: d/dt = 6 rpm d/dtheta, theta in deg).
  3. A dwell is a straight (constant) segment: no interpolation (§2.3).
Evaluation returns the position and its derivatives with respect to the
crank angle in degrees.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .spline import CubicHermiteSpline, EndCondition


@dataclass(frozen=True)
class Section:
    start_deg: float
    end_deg: float
    dwell: bool
    spline: CubicHermiteSpline | None
    position_mm: float = 0.0  # dwell position


class PunchPath:
    """Piecewise punch trajectory over one crank revolution [0, 360] deg."""

    def __init__(self, profile):
        self.profile = profile
        deg_per_s = 6.0 * profile.crank_speed_rpm
        vias = profile.via_points
        dwell_pairs = {(d.from_point, d.to_point) for d in profile.dwells}
        cuts = sorted({1, len(vias)} | {p for pair in dwell_pairs for p in pair})
        sections: list[Section] = []
        for a, b in zip(cuts[:-1], cuts[1:]):
            pa, pb = vias[a - 1], vias[b - 1]
            if (a, b) in dwell_pairs:
                sections.append(Section(pa.angle_deg, pb.angle_deg, True, None, pa.position_mm))
                continue
            pts = vias[a - 1 : b]
            x = np.array([p.angle_deg for p in pts])
            y = np.array([p.position_mm for p in pts])
            start = self._end_condition(pa, deg_per_s)
            end = self._end_condition(pb, deg_per_s)
            sections.append(Section(pa.angle_deg, pb.angle_deg, False, CubicHermiteSpline.fit(x, y, start, end)))
        self.sections = tuple(sections)
        self._edges = np.array([s.start_deg for s in sections] + [sections[-1].end_deg])

    @staticmethod
    def _end_condition(point, deg_per_s: float) -> EndCondition:
        if point.velocity_mm_s is not None:
            return EndCondition.clamped(point.velocity_mm_s / deg_per_s)
        if point.acceleration_mm_s2 is not None:
            return EndCondition("acceleration", point.acceleration_mm_s2 / deg_per_s**2)
        return EndCondition.natural()

    def __call__(self, theta_deg, nu: int = 0) -> np.ndarray:
        """Punch position (mm) or its nu-th derivative (mm/deg^nu) at theta (deg, 0..360)."""
        th = np.asarray(theta_deg, float)
        out = np.zeros_like(th)
        idx = np.clip(np.searchsorted(self._edges, th, side="right") - 1, 0, len(self.sections) - 1)
        for j, sec in enumerate(self.sections):
            m = idx == j
            if not np.any(m):
                continue
            if sec.dwell:
                out[m] = sec.position_mm if nu == 0 else 0.0
            else:
                out[m] = sec.spline(th[m], nu)
        return out if out.ndim else float(out)

    def dwell_ranges(self) -> list[tuple[float, float, float]]:
        return [(s.start_deg, s.end_deg, s.position_mm) for s in self.sections if s.dwell]
