"""Crank drive: induction motor, belt, flywheel and gearing, lumped at the crank.

The constant-speed motor (CSM) turns the flywheel through the belt and the
crank through the gearing; the belt and the gears are taken as rigid, so the
whole drive is one inertia at the crank (docs/press-model.md, "Constant-speed motor
and flywheel").

Steps (run once per crank pulse by plant/press.py, in this order):
  1. Motor torque, linear in slip below breakdown:
        T_m = k_m (w_sync - N w),   k_m = T_rated / (w_sync0 - w_rated)
     with N = belt_ratio * gear_ratio motor revolutions per crank revolution,
     T_rated = P_rated / w_rated and the rated slip from motor_rated_speed_rpm.
  2. Crank equation with the drive efficiency eta, the no-load losses as a
     viscous torque c w (c = P_idle / w_nominal^2) and the load torque T_L
     that the linkage reflects to the crank (plant/frame.py):
        J w' = eta N T_m - c w - T_L = A - B w - T_L,
        A = eta N k_m w_sync,  B = eta N^2 k_m + c.
  3. For T_L held over one pulse the solution is exact:
        w(t) = w_eq + (w0 - w_eq) e^(-t/tau),  w_eq = (A - T_L) / B,  tau = J / B
        theta(t) = w_eq t + (w0 - w_eq) tau (1 - e^(-t/tau)).
  4. The time to the next pulse boundary (1/pulses_per_rev of a revolution)
     solves theta(t) = dtheta by Newton's method on step 3 from t = dtheta/w0
     (theta' = w > 0 and the speed changes by < 1e-4 over a pulse, so the
     start is within 1e-5 relative and two iterations reach rounding).

The inverter: ``--rpm`` sets the idle crank speed.  The supply frequency is
chosen so that the idle equilibrium (T_L = 0) is that speed; the slip slope
k_m stays as rated (a V/f inverter keeps the slip speed per torque).  At the
default 20 rpm the motor then turns 1440 r/min at idle plus the idle slip.
"""

from __future__ import annotations

import math
from dataclasses import dataclass


class CrankStalled(RuntimeError):
    """The crank's speed fell to zero: the load exceeds the drive (not a press of this class)."""


@dataclass(frozen=True)
class CrankDriveParams:
    inertia_kgm2: float         # J, everything reflected to the crank
    ratio: float                # N, motor revolutions per crank revolution
    slip_gain_nms: float        # k_m, N m per rad/s of slip at the motor
    efficiency: float           # eta, belt and gears
    loss_nms: float             # c, N m per rad/s at the crank
    rated_torque_motor_nm: float
    rated_slip_rad_s: float     # at the motor
    flywheel_ratio: float       # flywheel revolutions per crank revolution (gear_ratio)

    @classmethod
    def from_machine(cls, machine, nominal_crank_rad_s: float | None = None) -> "CrankDriveParams":
        cd = machine.crank_drive
        n = cd.belt_ratio * cd.gear_ratio
        w_sync0 = 2.0 * math.pi * (120.0 * cd.supply_hz / cd.motor_poles) / 60.0
        w_rated = 2.0 * math.pi * cd.motor_rated_speed_rpm / 60.0
        t_rated = cd.motor_rated_power_kw * 1e3 / w_rated
        slip = w_sync0 - w_rated
        inertia = cd.flywheel_inertia_kgm2 * cd.gear_ratio**2 + cd.motor_rotor_inertia_kgm2 * n**2 + cd.crank_inertia_kgm2
        w_nom = nominal_crank_rad_s if nominal_crank_rad_s is not None else w_rated / n
        loss = cd.idle_loss_kw * 1e3 / (w_nom * w_nom)
        return cls(inertia, n, t_rated / slip, cd.drive_efficiency, loss, t_rated, slip, cd.gear_ratio)

    @property
    def damping_nms(self) -> float:
        """B: the crank torque lost per rad/s of speed drop (slip slope + losses)."""
        return self.efficiency * self.ratio**2 * self.slip_gain_nms + self.loss_nms

    @property
    def time_constant_s(self) -> float:
        return self.inertia_kgm2 / self.damping_nms


class CrankDrive:
    """The drive's speed state; the crank angle is kept by the caller on the
    integer pulse grid (plant/press.py), so no angle accumulates here."""

    def __init__(self, params: CrankDriveParams, idle_speed_rad_s: float):
        if not idle_speed_rad_s > 0.0:
            raise ValueError(f"idle crank speed must be positive, got {idle_speed_rad_s} rad/s")
        self.p = params
        self.B = params.damping_nms
        self.A = self.B * idle_speed_rad_s                     # idle equilibrium = idle_speed
        self.sync_speed_motor_rad_s = self.A / (params.efficiency * params.ratio * params.slip_gain_nms)
        self.tau = params.time_constant_s
        self.omega = idle_speed_rad_s                          # crank, rad/s
        self.load_torque_nm = 0.0

    # -- physics ---------------------------------------------------------
    def equilibrium(self, load_torque_nm: float) -> float:
        return (self.A - load_torque_nm) / self.B

    def advance_angle(self, dtheta: float, load_torque_nm: float) -> float:
        """Advance by ``dtheta`` rad under a constant ``load_torque_nm``;
        return the time taken (s) and update the speed (steps 3-4)."""
        w0 = self.omega
        if not w0 > 0.0:
            raise CrankStalled(f"crank speed {w0} rad/s")
        weq = (self.A - load_torque_nm) / self.B
        tau = self.tau
        dw = w0 - weq
        t = dtheta / w0
        for _ in range(2):
            e = math.exp(-t / tau)
            f = weq * t + dw * tau * (1.0 - e) - dtheta
            t -= f / (weq + dw * e)
        w = weq + dw * math.exp(-t / tau)
        if not (t > 0.0 and w > 0.0):
            raise CrankStalled(f"crank cannot reach the next pulse (w0 {w0:.4g} rad/s, load {load_torque_nm:.4g} N m)")
        self.omega = w
        self.load_torque_nm = load_torque_nm
        return t

    # -- clutch closed again (plant/clutch_brake.py, ``engage``) -----------------
    def lock_up(self, crank_side_kgm2: float) -> float:
        """The clutch closes on a standing crank side (J_b at rest) while the
        flywheel side (J - J_b, motor and flywheel) turns at the drive's idle
        equilibrium A/B: an instantaneous lock-up that keeps the angular
        momentum, w = A/B (J - J_b) / J (the slip energy goes into the
        clutch lining).  Sets and returns the crank speed (rad/s)."""
        j = self.p.inertia_kgm2
        jb = min(max(crank_side_kgm2, 0.0), j)
        self.omega = (self.A / self.B) * (j - jb) / j
        self.load_torque_nm = 0.0
        return self.omega

    # -- clutch open: the crank side against the brake (plant/clutch_brake.py) --
    def advance_angle_braked(self, dtheta: float, load_torque_nm: float, inertia_kgm2: float,
                             brake_torque_nm: float, loss_nms: float) -> tuple[float, float | None]:
        """Advance the braked crank side by ``dtheta`` rad, or until it stands.

        J_b w' = -T_b - c w - T_L (T_L held over the step), exact:
            c > 0:  w(t) = w_eq + (w0 - w_eq) e^(-t/tau), w_eq = -(T_b + T_L) / c, tau = J_b / c
            c = 0:  w(t) = w0 - a t,  a = (T_b + T_L) / J_b
        Returns ``(t, None)`` when the next pulse edge is reached after t s,
        or ``(t_stop, fraction)`` when the crank stands after t_stop s having
        turned ``fraction`` of ``dtheta``; the speed is updated (0 when it
        stands).  A load torque that overcomes the brake (w_eq >= 0) is
        outside the brake's sizing: the crank then runs on, and the step is
        solved the same way."""
        w0 = self.omega
        T = brake_torque_nm + load_torque_nm
        self.load_torque_nm = load_torque_nm
        if not inertia_kgm2 > 0.0:          # nothing to stop: it stands at once
            self.omega = 0.0
            return 0.0, 0.0
        if loss_nms > 0.0:
            weq = -T / loss_nms
            tau = inertia_kgm2 / loss_nms
            dw = w0 - weq

            def theta(t):
                return weq * t + dw * tau * (1.0 - math.exp(-t / tau))

            def speed(t):
                return weq + dw * math.exp(-t / tau)

            t_stop = tau * math.log(dw / -weq) if weq < 0.0 else math.inf
        else:
            a = T / inertia_kgm2

            def theta(t):
                return w0 * t - 0.5 * a * t * t

            def speed(t):
                return w0 - a * t

            t_stop = w0 / a if a > 0.0 else math.inf
        if t_stop < math.inf:
            turned = theta(t_stop)
            if turned < dtheta:
                self.omega = 0.0
                return t_stop, max(0.0, turned / dtheta)
        # theta(t) is increasing and concave up to t_stop: Newton from the
        # left (t = dtheta / w0 underestimates) converges monotonically
        t = dtheta / w0
        for _ in range(60):
            f = theta(t) - dtheta
            step = f / speed(t)
            t -= step
            if abs(step) <= 1e-15 * t:
                break
        self.omega = speed(t)
        return t, None
