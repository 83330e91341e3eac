"""Ballscrew, nut backlash and slider: the drive train from the motor shaft to s.

Motor angle x (rad) and slider s (mm, positive down the vertical guide): the
screw side of the nut sits at x r (r = lead / 2 pi) and the slider at
s = x r + g with the play g in [-b/2, +b/2] (b = ``ballscrew.backlash_mm``).
The slider carries the external force F (N, positive in +s): its weight plus
the share of the punch force the linkage puts on it (plant/frame.py).

Steps of one sample (``ScrewSlider.step``):
  1. Contact (the slider rests on a flank, g = +-b/2): slider and screw move
     together, inertia J = J_rotor + J_screw + m r^2.  The load torque is
     T_L = -F r + ((1 - eta) |F| r + F_g r) sat(w / w_eps): the force
     back-drives or loads the screw; the thread friction (efficiency eta)
     and the guide's Coulomb friction F_g oppose the motion, regularised
     below w_eps = 1 rad/s so standstill is smooth.
     Integrated exactly with the current lag (plant/servo_motor.py).
  2. The flank can only push: the contact force from the screw on the slider
     is N = m a - F + F_g sat(w / w_eps) (a the common acceleration of the
     step).  On the +b/2
     flank (slider low, e.g. hanging on the screw under its weight) N <= 0;
     on the -b/2 flank N >= 0.  The wrong sign means the slider lifts off:
     flight.
  3. Flight: the slider moves under F and the guide friction, the motor
     without it: at rest it stays while |F| <= F_g (the dead band: a free
     slider waits in the play for the other flank), moving it decelerates
     by F_g / m against its motion (exact for constant forces, stopping
     within the step if the friction stops it); when g reaches the other
     flank, the two meet in a plastic impact (common speed from the
     momentum of both).
  4. Brake (servo disabled): a holding torque of up to ``brake_torque_nm``
     keeps the shaft at rest; a larger torque slips it against that torque.
With b = 0 the slider never leaves the screw.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from . import servo_motor
from .servo_motor import Coefficients

G = 9.80665
#: Thread-friction regularisation speed (rad/s at the motor).
W_EPS = 1.0


@dataclass(frozen=True)
class ScrewParams:
    r_m: float                 # m of slider per rad of motor
    r_mm: float                # mm per rad
    motor_inertia: float       # rotor + screw, kg m^2
    slider_mass: float         # kg
    contact_inertia: float     # with the slider reflected
    efficiency: float
    half_backlash_mm: float
    brake_torque: float
    current_lag_s: float
    guide_friction_n: float

    @classmethod
    def from_machine(cls, machine) -> "ScrewParams":
        bs, sv = machine.ballscrew, machine.servo
        r_m = bs.lead_mm * 1e-3 / (2.0 * math.pi)
        jm = sv.rotor_inertia_kgm2 + bs.screw_inertia_kgm2
        return cls(
            r_m=r_m,
            r_mm=r_m * 1e3,
            motor_inertia=jm,
            slider_mass=bs.slider_mass_kg,
            contact_inertia=jm + bs.slider_mass_kg * r_m * r_m,
            efficiency=bs.efficiency,
            half_backlash_mm=0.5 * bs.backlash_mm,
            brake_torque=machine.amplifier.brake_torque_nm,
            current_lag_s=machine.amplifier.current_lag_ms * 1e-3,
            guide_friction_n=bs.guide_friction_n,
        )


class ScrewSlider:
    """Mechanical state of motor, screw and slider."""

    def __init__(self, params: ScrewParams, slider_mm: float, sample_s: float, side: int = 1):
        self.p = params
        self.coef = Coefficients.for_step(sample_s, params.current_lag_s)
        self.side = side if params.half_backlash_mm > 0.0 else 1   # +1 / -1 flank, 0 in flight
        self.s = slider_mm
        self.x = (slider_mm - self.side * params.half_backlash_mm) / params.r_mm
        self.w = 0.0
        self.T = 0.0
        self.vs = 0.0              # slider speed in flight, mm/s
        self.locked = True         # brake holding the shaft
        self.m_rh = params.slider_mass * params.r_m / sample_s

    # -- helpers -----------------------------------------------------------
    def _load(self, f_ext: float, w: float) -> float:
        p = self.p
        fr = f_ext * p.r_m
        sat = w / W_EPS
        if sat > 1.0:
            sat = 1.0
        elif sat < -1.0:
            sat = -1.0
        return -fr + ((1.0 - p.efficiency) * abs(fr) + p.guide_friction_n * p.r_m) * sat

    def _motor(self, u, f_ext, brake, c, commit):
        """Motor/screw part of a step; returns (x, w, T, inertia) and, when
        committing, updates the brake lock."""
        p = self.p
        x, w, T = self.x, self.w, self.T
        if self.side:
            inertia = p.contact_inertia
            load = self._load(f_ext, w)
        else:
            inertia = p.motor_inertia
            load = 0.0
        if brake:
            if self.locked or w == 0.0:
                net = T - load
                if -p.brake_torque <= net <= p.brake_torque:
                    d = T - u
                    return x, 0.0, u + d * c.a, inertia
                load += math.copysign(p.brake_torque, net)
                if commit:
                    self.locked = False
            else:
                load += math.copysign(p.brake_torque, w)
            x1, w1, T1 = servo_motor.advance(x, w, T, u, load, inertia, c)
            if w != 0.0 and w1 * w <= 0.0:          # the brake stopped it within the step
                w1 = 0.0
                if commit:
                    self.locked = True
            return x1, w1, T1, inertia
        if commit:
            self.locked = False
        x1, w1, T1 = servo_motor.advance(x, w, T, u, load, inertia, c)
        return x1, w1, T1, inertia

    # -- one sample ----------------------------------------------------------
    def step(self, u: float, f_ext: float, brake: bool) -> None:
        """Advance one sample period under torque command ``u`` (N m) and the
        slider force ``f_ext`` (N, +s) (steps 1-4)."""
        p = self.p
        c = self.coef
        w0 = self.w
        x1, w1, T1, _ = self._motor(u, f_ext, brake, c, True)
        self.x, self.w, self.T = x1, w1, T1
        hb = p.half_backlash_mm
        side = self.side
        if side:
            if hb > 0.0:
                sat = w0 / W_EPS
                sat = 1.0 if sat > 1.0 else (-1.0 if sat < -1.0 else sat)
                n = self.m_rh * (w1 - w0) - f_ext + p.guide_friction_n * sat
                if (side > 0 and n > 0.0) or (side < 0 and n < 0.0):
                    self.side = 0
                    self.vs = w1 * p.r_mm
            self.s = x1 * p.r_mm + side * hb
            return
        # flight
        s1, vs1 = self._fly(f_ext, c.dt, c.half_dt2)
        g = s1 - x1 * p.r_mm
        if g >= hb or g <= -hb:
            side = 1 if g > 0.0 else -1
            m_r = p.slider_mass * p.r_m
            w = (p.motor_inertia * w1 + m_r * vs1 * 1e-3) / p.contact_inertia
            self.w = w
            self.side = side
            self.s = x1 * p.r_mm + side * hb
            self.vs = 0.0
        else:
            self.s, self.vs = s1, vs1

    def _fly(self, f_ext: float, dt: float, half_dt2: float) -> tuple[float, float]:
        """(s, v) of the free slider after dt under f_ext and the guide friction (step 3)."""
        p = self.p
        v, s, fg = self.vs, self.s, p.guide_friction_n
        if v == 0.0:
            if -fg <= f_ext <= fg:
                return s, 0.0
            a = (f_ext - math.copysign(fg, f_ext)) / p.slider_mass * 1e3      # mm/s^2
            return s + a * half_dt2, a * dt
        a = (f_ext - math.copysign(fg, v)) / p.slider_mass * 1e3
        v1 = v + a * dt
        if v1 * v < 0.0 and -fg <= f_ext <= fg:        # the friction stops it within the step
            ts = -v / a
            return s + v * ts + 0.5 * a * ts * ts, 0.0
        return s + v * dt + a * half_dt2, v1

    def peek(self, u: float, f_ext: float, brake: bool, dt: float) -> tuple[float, float, float, float]:
        """(x, w, T, s) ``dt`` (< one sample) ahead, without changing the
        state: the final partial step to a crank pulse."""
        p = self.p
        c = Coefficients.for_step(dt, p.current_lag_s)
        x1, w1, T1, _ = self._motor(u, f_ext, brake, c, False)
        hb = p.half_backlash_mm
        if self.side:
            return x1, w1, T1, x1 * p.r_mm + self.side * hb
        s1, _ = self._fly(f_ext, dt, c.half_dt2)
        g = min(max(s1 - x1 * p.r_mm, -hb), hb)
        return x1, w1, T1, x1 * p.r_mm + g

    @property
    def gap_mm(self) -> float:
        return self.s - self.x * self.p.r_mm
