"""The slider (servomotor) trajectory: inverse kinematics and the §3 optimisation.

Steps:
  1. Inside the working window [w0, w1] (160..200 deg by default) the slider
     follows the inverse kinematics of the planned punch path exactly:
     s(theta) = IK(theta, y(theta))  (§2.3 step 1, §3).
  2. Outside the window the slider moves "uniformly or nearly so" (§3,
     Fig. 5): from the window's exit state (w1: s, s', s'') a short
     transition to a constant return velocity, a uniform stretch, and a
     transition into the window's entry state (w0 + 360), so position,
     velocity and acceleration are continuous at both window edges.  (A
     single polynomial over the 320 deg would honour the edge velocities
     only by swinging the slider far outside its travel.)  The punch path outside the window changes (Fig. 6);
     inside it is untouched.
  3. Discretise at the profile's grid (250 segments, 251 points, 1.44 deg).
Derivatives are with respect to the crank angle in degrees; ``timing``
turns them into time at the profile's crank speed.
"""

from __future__ import annotations

import math

import numpy as np

from plant.mechanism import Mechanism

from .punch import PunchPath

RAD = math.pi / 180.0


def ik_slope(mech: Mechanism, theta_deg, y, dy_dtheta_deg):
    """ds/dtheta (mm/deg) along a punch path with slope dy/dtheta (mm/deg)."""
    th = np.asarray(theta_deg, float) * RAD
    s = mech.inverse(th, y)
    dy_dt, dy_ds = mech.jacobian(th, s)  # mm/rad, mm/mm
    return (np.asarray(dy_dtheta_deg) - dy_dt * RAD) / dy_ds


class _ReturnBlend:
    """Near-uniform return motion outside the window (§3, Fig. 5).

    On [x0, x1] (length L): a transition of length T from the window's exit
    state (p0, v0, a0) to a cruise velocity vc with zero acceleration, a
    uniform stretch at vc, and a transition of length T into the window's
    entry state (p1, v1, a1).  Each transition is a quartic in position (a
    cubic Hermite in velocity), so position, velocity and acceleration are
    continuous everywhere; vc is the one value that closes the cycle.
    """

    def __init__(self, x0, x1, p0, v0, a0, p1, v1, a1, T):
        L = x1 - x0
        if not 0 < 2 * T < L:
            raise ValueError(f"return blend of {T:g} deg does not fit in the {L:g} deg outside the window")
        self.x0, self.x1, self.T = x0, x1, T

        def quartic(p, v, a, t, vc):
            # p + v t + a t^2/2 + c3 t^3 + c4 t^4 with velocity vc and zero
            # acceleration at signed distance t.
            m = np.array([[3 * t**2, 4 * t**3], [6 * t, 12 * t**2]])
            c3, c4 = np.linalg.solve(m, [vc - v - a * t, -a])
            return np.array([p, v, a / 2.0, c3, c4])

        def end_position(coef, t):
            return float(np.polyval(coef[::-1], t))

        # Positions where the transitions meet the uniform stretch are affine in vc.
        pa = [end_position(quartic(p0, v0, a0, T, vc), T) for vc in (0.0, 1.0)]
        pc = [end_position(quartic(p1, v1, a1, -T, vc), -T) for vc in (0.0, 1.0)]
        alpha_a, beta_a = pa[0], pa[1] - pa[0]
        alpha_c, beta_c = pc[0], pc[1] - pc[0]
        vc = (alpha_c - alpha_a) / (beta_a + (L - 2 * T) - beta_c)
        self.vc = vc
        self.ca = quartic(p0, v0, a0, T, vc)
        self.cc = quartic(p1, v1, a1, -T, vc)
        self.pa = end_position(self.ca, T)

    def __call__(self, x, nu: int = 0):
        x = np.asarray(x, float)
        ta = x - self.x0
        tc = x - self.x1
        out = np.empty_like(x)
        a = ta <= self.T
        c = tc >= -self.T
        b = ~(a | c)

        def ev(coef, t):
            k = coef
            for _ in range(nu):
                k = np.polyder(k[::-1])[::-1] if len(k) > 1 else np.zeros(1)
            return np.polyval(k[::-1], t)

        out[a] = ev(self.ca, ta[a])
        out[c] = ev(self.cc, tc[c])
        if nu == 0:
            out[b] = self.pa + self.vc * (ta[b] - self.T)
        elif nu == 1:
            out[b] = self.vc
        else:
            out[b] = 0.0
        return out


class SliderTrajectory:
    """s(theta) over one cycle: exact IK inside the window, a quintic outside."""

    def __init__(self, mech: Mechanism, punch: PunchPath, window_deg: tuple[float, float], blend_deg: float):
        self.mech = mech
        self.punch = punch
        self.w0, self.w1 = window_deg
        h = 1e-3
        ends = []
        for th in (self.w1, self.w0):
            p = self._ik(np.array([th]))[0]
            v = self._ik_slope(np.array([th]))[0]
            a = (self._ik_slope(np.array([th + h]))[0] - self._ik_slope(np.array([th - h]))[0]) / (2 * h)
            ends.append((p, v, a))
        (p1, v1, a1), (p0, v0, a0) = ends
        self.blend = _ReturnBlend(self.w1, self.w0 + 360.0, p1, v1, a1, p0, v0, a0, blend_deg)

    def _ik(self, th):
        return self.mech.inverse(th * RAD, self.punch(th))

    def _ik_slope(self, th):
        return ik_slope(self.mech, th, self.punch(th), self.punch(th, 1))

    def inside(self, theta_deg) -> np.ndarray:
        th = np.mod(np.asarray(theta_deg, float), 360.0)
        return (th >= self.w0) & (th <= self.w1)

    def __call__(self, theta_deg) -> np.ndarray:
        th = np.mod(np.asarray(theta_deg, float), 360.0)
        out = np.empty_like(th)
        m = (th >= self.w0) & (th <= self.w1)
        out[m] = self._ik(th[m])
        outside = th[~m]
        outside = np.where(outside < self.w0, outside + 360.0, outside)
        out[~m] = self.blend(outside)
        return out

    def ik_everywhere(self, theta_deg) -> np.ndarray:
        """The unoptimised servo trajectory (Fig. 4): IK over the whole cycle."""
        th = np.asarray(theta_deg, float)
        return self._ik(th)


def timing(s: np.ndarray, dt: float, lead_mm: float):
    """Motor-shaft velocity, acceleration and jerk of a periodic point sequence.

    s: slider positions (mm) at equal time steps dt (s), one full cycle
    (periodic, the last point is not repeated).  Finite differences, with the
    paper's reading that the acceleration of point i is set by points
    i-1, i, i+1 (§3, Fig. 9):
        v_i = (s_{i+1} - s_{i-1}) / 2dt
        a_i = (s_{i+1} - 2 s_i + s_{i-1}) / dt^2
        j_i = (a_i - a_{i-1}) / dt          (backward, so j_i sees s_i)
    Returned in rad/s, rad/s^2, rad/s^3 of the motor (2 pi / lead per mm).
    """
    k = 2.0 * math.pi / lead_mm
    sp, sm = np.roll(s, -1), np.roll(s, 1)
    v = (sp - sm) / (2 * dt) * k
    a = (sp - 2 * s + sm) / dt**2 * k
    j = (a - np.roll(a, 1)) / dt
    return v, a, j
