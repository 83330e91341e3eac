"""Frame and linkage loads: what the punch force does to the crank and the slider.

The punch carries the forming force F (N, upward, plant/forming.py) and the
ram's weight m_r g (downward); the net upward force on the punch pin is
F_y = F - m_r g.  Through the linkage (plant/mechanism.py, y = f(theta1, s))
virtual work gives the generalised forces on the two inputs:

    crank:  Q_theta = F_y dy/dtheta1   (N m; dy/dtheta1 in m/rad)
    slider: Q_s     = F_y dy/ds        (N, in +s; dy/ds about -0.30 through the dwell)

The frame's stiffness k_f lives with the blank it is in series with
(plant/forming.py).  The crank drive sees the load torque T_L = -Q_theta; the slider sees
F_s = m_s g + Q_s (its own weight acts along the vertical guide, +s).  The
Jacobian is the rigid linkage's: the frame's deflection (F / k_f at the
punch, tenths of a millimetre against link lengths of 175..690 mm) does not
change the transmission ratios measurably.  The inertia forces of the ram
and the links are neglected: the ram's acceleration near BDC is below
0.2 m/s^2 (< 60 N against kilonewtons of weight and forming force).
"""

from __future__ import annotations

from dataclasses import dataclass

G = 9.80665


@dataclass(frozen=True)
class FrameParams:
    ram_weight_n: float
    slider_weight_n: float

    @classmethod
    def from_machine(cls, machine) -> "FrameParams":
        return cls(machine.frame.ram_mass_kg * G, machine.ballscrew.slider_mass_kg * G)


def crank_load_torque(params: FrameParams, forming_n: float, dy_dtheta_mm: float) -> float:
    """T_L (N m) resisting the crank's rotation."""
    return -(forming_n - params.ram_weight_n) * dy_dtheta_mm * 1e-3


def slider_force(params: FrameParams, forming_n: float, dy_ds: float) -> float:
    """F_s (N) on the slider, positive in +s (down the guide)."""
    return params.slider_weight_n + (forming_n - params.ram_weight_n) * dy_ds
