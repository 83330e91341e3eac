"""Kineto-static estimate of the servomotor torque (§3, Fig. 7).

    T = J_total * alpha + T_load
    J_total = J_rotor + J_screw + m_slider * (lead / 2 pi)^2   (reflected to the motor)
    T_load  = F_screw * lead / 2 pi, divided by the screw efficiency when the
              motor drives the load and multiplied by it when the load drives
              the motor
    F_screw = -F_punch * dy/ds - m_slider * g
              (virtual work through the Jacobian at a held crank: the force the
              screw must put on the slider, +s downward, to balance an upward
              forming force F_punch on the punch and the slider's weight)
The forming force rises linearly from the workpiece's top surface (onset) to
the peak at the dwell depth and stays there below it, while the punch goes
down and through the dwell; once the punch rises from its lowest point the
blank unloads elastically (plant/forming.py: within F / k of a few
hundredths of a millimetre), so the estimate takes the force as gone
(``unloaded``): the inertia of the slider reversing at the dwell end is then
not offset by a forming load that is no longer there.  Not modelled: the
weight and inertia of the links and the punch carried by the slider, friction
in the guides; they are second order beside the forming load.
"""

from __future__ import annotations

import math

import numpy as np

G = 9.81


def reflected_inertia(machine) -> float:
    lead_m = machine.ballscrew.lead_mm * 1e-3
    return (
        machine.servo.rotor_inertia_kgm2
        + machine.ballscrew.screw_inertia_kgm2
        + machine.ballscrew.slider_mass_kg * (lead_m / (2 * math.pi)) ** 2
    )


def forming_force_n(y_mm: np.ndarray, onset_mm: float, depth_mm: float, peak_kn: float,
                    unloaded: np.ndarray | None = None) -> np.ndarray:
    """Upward force (N) of the workpiece on the punch at punch height y;
    0 where ``unloaded`` (the punch rising after its lowest point)."""
    span = onset_mm - depth_mm
    frac = np.clip((onset_mm - np.asarray(y_mm, float)) / span, 0.0, 1.0) if span > 0 else 0.0
    f = peak_kn * 1e3 * frac
    return f if unloaded is None else np.where(unloaded, 0.0, f)


def rising_after_lowest(y_mm: np.ndarray, tol_mm: float = 1e-3) -> np.ndarray:
    """True at the points of one cycle (from TDC) after the last one within
    ``tol_mm`` of the lowest punch height: the punch on its way up."""
    y = np.asarray(y_mm, float)
    last = int(np.flatnonzero(y <= y.min() + tol_mm)[-1])
    out = np.zeros(len(y), bool)
    out[last + 1:] = True
    return out


def servo_torque(machine, alpha: np.ndarray, omega: np.ndarray, dy_ds: np.ndarray, f_punch_n: np.ndarray):
    """(total, inertial, load) torque in N*m at the motor shaft."""
    lead_m = machine.ballscrew.lead_mm * 1e-3
    eta = machine.ballscrew.efficiency
    f_screw = -np.asarray(f_punch_n) * np.asarray(dy_ds) - machine.ballscrew.slider_mass_kg * G
    t_ideal = f_screw * lead_m / (2 * math.pi)
    motoring = t_ideal * np.asarray(omega) >= 0
    t_load = np.where(motoring, t_ideal / eta, t_ideal * eta)
    t_inertia = reflected_inertia(machine) * np.asarray(alpha)
    return t_inertia + t_load, t_inertia, t_load
