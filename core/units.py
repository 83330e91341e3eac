"""Derived units, each defined once: slider command units, linear counts, crank counts, wrapped int32.

Outside the ISR's fixed-point hot path (firmware/fixed.py keeps its own Q
formats and wrap helpers for the integer-only code).  The machine facts
behind the factors are in docs/press-model.md.

==========================  ===================================================
function                    contract
==========================  ===================================================
``cu_per_mm(upr, lead)``    slider command units per mm: ``upr / lead_mm``
                            (units per motor revolution, ballscrew lead)
``mm_to_cu(mm, upr, lead)`` ``round(mm * upr / lead_mm)``, half to even
``cu_to_mm(cu, upr, lead)`` ``cu * lead_mm / upr`` (float)
``count_from_mm(y,z,res)``  linear-encoder count of punch height y (the plant's
                            encoder rule): ``floor((y - zero_mm) / res_mm + 0.5)``,
                            round half up, int
``counts_from_mm(y,z,res)`` the same rule over an array, int64
``mm_from_counts(c,z,res)`` ``zero_mm + c * res_mm``
``crank_angle_rad(k, n)``   crank count -> angle, ``2 pi k / n`` (k need not be
                            reduced)
``crank_angle_deg(k, n)``   ``k (360 / n)``
``crank_count(deg, n)``     angle in degrees -> nearest count, ``round(deg/360 n)``
                            (not reduced mod n)
``crank_delta(a, b, n)``    ``(a - b) mod n`` in ``0 .. n-1``: pulses from count b
                            forward to count a
``pulse_period_us(mrpm,n)`` nominal crank-pulse period at ``mrpm`` 1/1000 r/min,
                            integer µs, floor: ``60e9 // (mrpm n)``, >= 1
``wrap32(x)``               two's-complement int32 of an integer (mod 2**32)
``sat32(x)``                ``x`` clamped to int32 ``[-2**31, 2**31-1]``
``sat(x, lo, hi)``          ``x`` clamped to ``[lo, hi]`` (a signal's raw range)
==========================  ===================================================
"""

from __future__ import annotations

import math

import numpy as np

__all__ = ["INT32_MIN", "INT32_MAX", "cu_per_mm", "mm_to_cu", "cu_to_mm", "count_from_mm", "counts_from_mm", "mm_from_counts",
           "crank_angle_rad", "crank_angle_deg", "crank_count", "crank_delta", "pulse_period_us", "wrap32", "sat32", "sat"]

INT32_MIN, INT32_MAX = -(1 << 31), (1 << 31) - 1


def cu_per_mm(units_per_motor_rev: float, lead_mm: float) -> float:
    return units_per_motor_rev / lead_mm


def mm_to_cu(mm: float, units_per_motor_rev: float, lead_mm: float) -> int:
    return int(round(mm * units_per_motor_rev / lead_mm))


def cu_to_mm(cu: float, units_per_motor_rev: float, lead_mm: float) -> float:
    return cu * lead_mm / units_per_motor_rev


def count_from_mm(y_mm: float, zero_mm: float, resolution_mm: float) -> int:
    return math.floor((y_mm - zero_mm) / resolution_mm + 0.5)


def counts_from_mm(y_mm, zero_mm: float, resolution_mm: float) -> np.ndarray:
    return np.floor((np.asarray(y_mm, float) - zero_mm) / resolution_mm + 0.5).astype(np.int64)


def mm_from_counts(counts, zero_mm: float, resolution_mm: float):
    return zero_mm + counts * resolution_mm


def crank_angle_rad(k, n: int):
    return k * (2 * math.pi / n)


def crank_angle_deg(k, n: int):
    return k * (360.0 / n)


def crank_count(deg: float, n: int) -> int:
    return int(round(deg / 360.0 * n))


def crank_delta(a: int, b: int, n: int) -> int:
    return (a - b) % n


def pulse_period_us(crank_speed_mrpm: int, n: int) -> int:
    return max(1, (60_000_000 * 1000) // (crank_speed_mrpm * n))


def wrap32(x: int) -> int:
    x &= 0xFFFFFFFF
    return x - (1 << 32) if x & 0x80000000 else x


def sat32(x: int) -> int:
    return INT32_MIN if x < INT32_MIN else INT32_MAX if x > INT32_MAX else x


def sat(x, lo, hi):
    return lo if x < lo else hi if x > hi else x
