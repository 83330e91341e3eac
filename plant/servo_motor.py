"""Servo motor: the current loop's torque lag and the rotor's motion, integrated exactly.

The amplifier (plant/amplifier.py) hands a torque command u each sample; the
current loop makes the motor torque T follow it as a first-order lag with
time constant tau_i.  With u and the load torque T_L held over a step of
length dt (zero-order hold: the amplifier is digital, the load changes slowly
against dt) the linear system

    T' = (u - T) / tau_i,   J w' = T - T_L,   x' = w

has the exact solution, with a = e^(-dt/tau_i), d = T0 - u,

    T(dt)  = u + d a
    w(dt)  = w0 + (u dt + d tau_i (1 - a) - T_L dt) / J
    x(dt)  = x0 + w0 dt + (u dt^2/2 + d tau_i (dt - tau_i (1 - a)) - T_L dt^2/2) / J

so the step size is set by the amplifier's sampling, not by stability or
accuracy of an integrator (``Coefficients`` precomputes a and the two
integrals of e^(-t/tau_i) for the fixed sample period; the final partial step
to a crank pulse computes its own).
"""

from __future__ import annotations

import math
from dataclasses import dataclass


@dataclass(frozen=True)
class Coefficients:
    """Exact-discretisation coefficients of the torque lag for one step length."""

    dt: float
    a: float          # e^(-dt/tau)
    b1: float         # integral of e^(-t/tau) over the step
    b2: float         # double integral
    half_dt2: float

    @classmethod
    def for_step(cls, dt: float, tau: float) -> "Coefficients":
        a = math.exp(-dt / tau)
        b1 = tau * (1.0 - a)
        return cls(dt, a, b1, tau * (dt - b1), 0.5 * dt * dt)


def advance(x: float, w: float, T: float, u: float, load: float, inertia: float, c: Coefficients):
    """(x, w, T) after one step of ``c.dt`` (module doc)."""
    d = T - u
    dt = c.dt
    w1 = w + (u * dt + d * c.b1 - load * dt) / inertia
    x1 = x + w * dt + (u * c.half_dt2 + d * c.b2 - load * c.half_dt2) / inertia
    return x1, w1, u + d * c.a
