"""Kinematics of the press linkage (the 2-DOF five-bar plus the punch dyad).

Geometry and equations follow docs/press-model.md.  Frame: origin
at the crank axis, x right, y up, millimetres.  Inputs are the crank angle
``theta1`` (rad, 0 at TDC) and the slider coordinate ``s`` (mm, positive
downward along the vertical ballscrew guide); the output is the punch pin
height ``y`` (mm).

Forward (theta1, s -> y):
  1. A = r (cos phi, sin phi), phi = phi0 + theta1; B = (x_B, y_B(s)),
     y_B = y_ref - (s - s_ref).
  2. C = cc(A, L2, B, L4)            (knee, joint R3)
  3. y = C_y - sqrt(L5^2 - (x_D - C_x)^2)

Inverse (theta1, y -> s):
  1. A from theta1; D = (x_D, y).
  2. C = cc(A, L2, D, L5)
  3. y_B = C_y - sqrt(L4^2 - (x_B - C_x)^2);  s = s_ref - (y_B - y_ref)

Jacobian: with unit vectors e2 = (C-A)/L2, e4 = (C-B)/L4, e5 = (C-D)/L5 the
knee velocity solves [e2; e4] C' = [e2 . dA/dtheta1 theta1' ; e4 . dB/ds s'],
and y' = (e5 . C') / e5_y.  det[e2; e4] = sin(mu24): the forward problem is
singular where links 2 and 4 are collinear; the inverse one where links 2 and
5 are collinear (det[e2; e5] = 0) or link 4 is normal to its guide (e4_y = 0).

``cc(P, rP, Q, rQ)`` is the intersection of the circles about P and Q on the
left-hand side seen from P towards Q.  A configuration outside the workspace
(the circles do not meet, a link cannot reach its guide) or closer to a
singularity than ``SINGULAR_TOL`` raises ``KinematicsError``; no NaN escapes.

Everything is vectorised over numpy arrays (scalars broadcast).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields, replace
from typing import Any, Mapping

import numpy as np

#: |sin| of a transmission angle below this is treated as singular.
SINGULAR_TOL = 1e-3


class KinematicsError(ValueError):
    """The linkage cannot be assembled, or is at a singularity, at a given input."""


@dataclass(frozen=True)
class Linkage:
    """Link lengths and guide positions, mm and degrees (docs/press-model.md)."""

    crank_radius_mm: float
    upper_link_mm: float
    middle_link_mm: float
    lower_link_mm: float
    slider_guide_x_mm: float
    slider_ref_y_mm: float
    slider_ref_s_mm: float
    punch_guide_x_mm: float
    crank_phase_deg: float

    @classmethod
    def from_config(cls, linkage: Mapping[str, Any]) -> "Linkage":
        return cls(**{f.name: float(linkage[f.name]) for f in fields(cls)})

    def deviated(self, deviations: Mapping[str, Any]) -> "Linkage":
        """The as-built linkage: nominal values plus ``deviations`` (same keys)."""
        return replace(self, **{k: getattr(self, k) + float(v) for k, v in deviations.items()})


def _describe(theta1: np.ndarray, other: np.ndarray, name: str, i: int) -> str:
    return f"theta1 = {math.degrees(float(theta1.flat[i])):.6f} deg, {name} = {float(other.flat[i]):.6f} mm"


class Mechanism:
    """Forward and inverse kinematics and the Jacobian of one linkage."""

    def __init__(self, linkage: Linkage):
        self.linkage = linkage
        L = linkage
        self.r = L.crank_radius_mm
        self.L2 = L.upper_link_mm
        self.L4 = L.middle_link_mm
        self.L5 = L.lower_link_mm
        self.xB = L.slider_guide_x_mm
        self.yref = L.slider_ref_y_mm
        self.sref = L.slider_ref_s_mm
        self.xD = L.punch_guide_x_mm
        self.phi0 = math.radians(L.crank_phase_deg)

    # -- building blocks -------------------------------------------------
    def crank_pin(self, theta1: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        phi = self.phi0 + theta1
        return self.r * np.cos(phi), self.r * np.sin(phi)

    def slider_y(self, s: np.ndarray) -> np.ndarray:
        return self.yref - (s - self.sref)

    def slider_s(self, y_b: np.ndarray) -> np.ndarray:
        return self.sref - (y_b - self.yref)

    @staticmethod
    def _cc(px, py, rp, qx, qy, rq, theta1, other, name, what):
        dx, dy = qx - px, qy - py
        d = np.hypot(dx, dy)
        a = (rp * rp - rq * rq + d * d) / (2.0 * d)
        h2 = rp * rp - a * a
        # h/rp is the sine of the angle between the link from P and the line PQ;
        # h -> 0 means the two links are collinear (singular).
        bad = ~(h2 > (SINGULAR_TOL * rp) ** 2)
        if np.any(bad):
            i = int(np.flatnonzero(bad.ravel())[0])
            h2i = float(np.asarray(h2).flat[i]) if np.ndim(h2) else float(h2)
            if h2i < 0:
                gap = float(np.asarray(d).flat[i] if np.ndim(d) else d) - (rp + rq)
                raise KinematicsError(
                    f"{what}: outside the workspace at {_describe(theta1, other, name, i)} "
                    f"(circles of {rp:g} and {rq:g} mm do not meet; centre distance off by "
                    f"{abs(gap) if gap > 0 else math.sqrt(-h2i):.4f} mm)"
                )
            raise KinematicsError(
                f"{what}: singular at {_describe(theta1, other, name, i)} "
                f"(links collinear: sin = {math.sqrt(max(h2i, 0.0)) / rp:.2e} < {SINGULAR_TOL:g})"
            )
        h = np.sqrt(h2)
        ux, uy = dx / d, dy / d
        return px + a * ux - h * uy, py + a * uy + h * ux

    def _reach(self, cx, cy, length, x_guide, theta1, other, name, what):
        """Lower end of a link of ``length`` hung from C onto a vertical guide."""
        q = length * length - (x_guide - cx) ** 2
        bad = ~(q > (SINGULAR_TOL * length) ** 2)
        if np.any(bad):
            i = int(np.flatnonzero(bad.ravel())[0])
            raise KinematicsError(
                f"{what}: link of {length:g} mm cannot reach its guide x = {x_guide:g} at "
                f"{_describe(theta1, other, name, i)} (it would lie normal to the guide)"
            )
        return cy - np.sqrt(q)

    # -- public API ------------------------------------------------------
    def knee_forward(self, theta1, s):
        theta1, s = np.broadcast_arrays(np.asarray(theta1, float), np.asarray(s, float))
        ax, ay = self.crank_pin(theta1)
        by = self.slider_y(s)
        cx, cy = self._cc(ax, ay, self.L2, self.xB, by, self.L4, theta1, s, "s", "forward kinematics")
        return ax, ay, by, cx, cy

    def forward(self, theta1, s):
        """Punch height y (mm) for crank angle theta1 (rad) and slider s (mm)."""
        theta1 = np.asarray(theta1, float)
        s = np.asarray(s, float)
        _, _, _, cx, cy = self.knee_forward(theta1, s)
        th, ss = np.broadcast_arrays(theta1, s)
        y = self._reach(cx, cy, self.L5, self.xD, th, ss, "s", "forward kinematics")
        return y if y.ndim else float(y)

    def inverse(self, theta1, y):
        """Slider s (mm) that puts the punch at height y (mm) at crank angle theta1 (rad)."""
        theta1, y = np.broadcast_arrays(np.asarray(theta1, float), np.asarray(y, float))
        ax, ay = self.crank_pin(theta1)
        cx, cy = self._cc(ax, ay, self.L2, self.xD, y, self.L5, theta1, y, "y", "inverse kinematics")
        yb = self._reach(cx, cy, self.L4, self.xB, theta1, y, "y", "inverse kinematics")
        s = self.slider_s(yb)
        return s if s.ndim else float(s)

    def jacobian(self, theta1, s):
        """(dy/dtheta1 [mm/rad], dy/ds [mm/mm]) at (theta1, s)."""
        theta1 = np.asarray(theta1, float)
        s = np.asarray(s, float)
        ax, ay, by, cx, cy = self.knee_forward(theta1, s)
        th, ss = np.broadcast_arrays(theta1, s)
        y = self._reach(cx, cy, self.L5, self.xD, th, ss, "s", "jacobian")
        e2x, e2y = (cx - ax) / self.L2, (cy - ay) / self.L2
        e4x, e4y = (cx - self.xB) / self.L4, (cy - by) / self.L4
        e5x, e5y = (cx - self.xD) / self.L5, (cy - y) / self.L5
        det = e2x * e4y - e2y * e4x  # sin(mu24)
        bad = ~(np.abs(det) > SINGULAR_TOL)
        if np.any(bad):
            i = int(np.flatnonzero(bad.ravel())[0])
            raise KinematicsError(
                f"jacobian: links 2 and 4 collinear at {_describe(th, ss, 's', i)} "
                f"(sin mu24 = {float(np.asarray(det).flat[i]):.2e})"
            )
        phi = self.phi0 + th
        dax, day = -self.r * np.sin(phi), self.r * np.cos(phi)
        # Right-hand sides for theta1' = 1 (s' = 0) and s' = 1 (theta1' = 0);
        # dB/ds = (0, -1).
        rhs_t = e2x * dax + e2y * day
        rhs_s = -e4y
        # Cramer's rule on [e2x e2y; e4x e4y] C' = [b1; b2].
        cx_t, cy_t = (rhs_t * e4y) / det, (-rhs_t * e4x) / det
        cx_s, cy_s = (-rhs_s * e2y) / det, (rhs_s * e2x) / det
        dy_dt = (e5x * cx_t + e5y * cy_t) / e5y
        dy_ds = (e5x * cx_s + e5y * cy_s) / e5y
        if dy_dt.ndim == 0:
            return float(dy_dt), float(dy_ds)
        return dy_dt, dy_ds

    def transmission_angles(self, theta1, s):
        """(mu24, mu25) in degrees: angle between links 2 and 4, and 2 and 5."""
        theta1 = np.asarray(theta1, float)
        s = np.asarray(s, float)
        ax, ay, by, cx, cy = self.knee_forward(theta1, s)
        th, ss = np.broadcast_arrays(theta1, s)
        y = self._reach(cx, cy, self.L5, self.xD, th, ss, "s", "transmission angles")
        v2 = np.stack([cx - ax, cy - ay])
        v4 = np.stack([self.xB - cx, by - cy])
        v5 = np.stack([self.xD - cx, y - cy])

        def ang(u, v):
            c = (u * v).sum(0) / (np.hypot(*u) * np.hypot(*v))
            return np.degrees(np.arccos(np.clip(c, -1.0, 1.0)))

        return ang(-v2, v4), ang(-v2, v5)

    def loop_closure_residual(self, theta1, s):
        """Largest violation (mm) of the link-length constraints at the
        forward solution: |AC| - L2, |BC| - L4, |CD| - L5."""
        theta1 = np.asarray(theta1, float)
        s = np.asarray(s, float)
        ax, ay, by, cx, cy = self.knee_forward(theta1, s)
        y = self.forward(theta1, s)
        r2 = np.abs(np.hypot(cx - ax, cy - ay) - self.L2)
        r4 = np.abs(np.hypot(cx - self.xB, cy - by) - self.L4)
        r5 = np.abs(np.hypot(cx - self.xD, cy - y) - self.L5)
        return np.maximum(np.maximum(r2, r4), r5)


def nominal_mechanism(machine) -> Mechanism:
    """The mechanism the planner uses (nominal geometry)."""
    return Mechanism(Linkage.from_config(machine.linkage))


def as_built_mechanism(machine) -> Mechanism:
    """The mechanism the plant simulates (nominal + as-built deviations)."""
    return Mechanism(Linkage.from_config(machine.linkage).deviated(machine.as_built))



def _scalar_fail(what: str, theta1: float, s: float, why: str) -> KinematicsError:
    return KinematicsError(f"{what}: {why} at theta1 = {math.degrees(theta1):.6f} deg, s = {s:.6f} mm")


def scalar_kernel(mech: Mechanism):
    """A function ``(theta1 [rad], s [mm]) -> (y, dy/dtheta1 [mm/rad], dy/ds)``
    for one scalar point, with the linkage's constants bound.

    The equations of ``Mechanism.forward`` and ``Mechanism.jacobian`` (module
    docstring) on floats with ``math``: the plant calls it once per crank
    pulse, where numpy's per-call overhead on 0-d arrays would dominate.  With
    the unnormalised link vectors c2 = C - A, c4 = C - B, c5 = C - D, Cramer's
    rule on the knee velocity reduces to

        dy/dtheta1 = (c2y Ax - c2x Ay) (c5x c4y - c5y c4x) / (det c5y)
        dy/ds      = -c4y (c5y c2x - c5x c2y) / (det c5y),  det = c2x c4y - c2y c4x

    (dA/dtheta1 = (-Ay, Ax), dB/ds = (0, -1)).  Agrees with the vectorised
    methods to rounding (tests); raises ``KinematicsError`` where they do
    (workspace, SINGULAR_TOL)."""
    r, phi0 = mech.r, mech.phi0
    L2sq, L4sq, L5sq = mech.L2 * mech.L2, mech.L4 * mech.L4, mech.L5 * mech.L5
    d24 = L2sq - L4sq
    xB, xD, by0 = mech.xB, mech.xD, mech.yref + mech.sref
    tol_h2 = (SINGULAR_TOL * mech.L2) ** 2
    tol_q = (SINGULAR_TOL * mech.L5) ** 2
    tol_det = SINGULAR_TOL * mech.L2 * mech.L4
    cos, sin, sqrt = math.cos, math.sin, math.sqrt

    def forward_jacobian(theta1: float, s: float) -> tuple[float, float, float]:
        phi = phi0 + theta1
        ax, ay = r * cos(phi), r * sin(phi)
        by = by0 - s
        dx, dy = xB - ax, by - ay
        d2 = dx * dx + dy * dy
        d = sqrt(d2)
        a = (d24 + d2) / (2.0 * d)
        h2 = L2sq - a * a
        if not h2 > tol_h2:
            raise _scalar_fail("forward kinematics", theta1, s, "outside the workspace or singular")
        h = sqrt(h2)
        cx = ax + (a * dx - h * dy) / d
        cy = ay + (a * dy + h * dx) / d
        c5x = cx - xD
        q = L5sq - c5x * c5x
        if not q > tol_q:
            raise _scalar_fail("forward kinematics", theta1, s, "lower link cannot reach its guide")
        c5y = sqrt(q)
        c2x, c2y = cx - ax, cy - ay
        c4x, c4y = cx - xB, cy - by
        det = c2x * c4y - c2y * c4x
        if not abs(det) > tol_det:
            raise _scalar_fail("jacobian", theta1, s, "links 2 and 4 collinear")
        k = det * c5y
        return (cy - c5y,
                (c2y * ax - c2x * ay) * (c5x * c4y - c5y * c4x) / k,
                -c4y * (c5y * c2x - c5x * c2y) / k)

    return forward_jacobian


def forward_jacobian_scalar(mech: Mechanism, theta1: float, s: float) -> tuple[float, float, float]:
    """(y, dy/dtheta1, dy/ds) at one scalar point (``scalar_kernel``, cached on the mechanism)."""
    fj = mech.__dict__.get("_scalar_kernel")
    if fj is None:
        fj = mech.__dict__["_scalar_kernel"] = scalar_kernel(mech)
    return fj(theta1, s)
